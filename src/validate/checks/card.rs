//! V012: the dataset card (`README.md`) has the header its manifest implies, so the splits,
//! files, counts and licence a hub shows are the dataset's; and every frame sits in the frames
//! file of its own split, so a split the card names holds that split only.

use crate::dataset::card;
use crate::validate::{Check, Context, Outcome};

pub struct CardMatchesManifest;

impl Check for CardMatchesManifest {
    fn code(&self) -> &'static str {
        "V012"
    }
    fn name(&self) -> &'static str {
        "card"
    }
    fn run(&self, context: &Context) -> Outcome {
        let Ok(manifest) = &context.manifest else {
            return Outcome::Skip("manifest unreadable".into());
        };
        let mut offenders = card::differences(&context.dir, manifest);
        offenders.extend(context.misplaced_frames.iter().cloned());
        crate::validate::conclude(
            offenders,
            format!(
                "README.md header matches the manifest; every frame is in its split's file ({})",
                card::split_summary(manifest)
            ),
            "card problem(s)",
        )
    }
}
