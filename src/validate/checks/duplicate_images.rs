//! V009: no picture appears in both splits (compared on decoded pixels, so a re-encoded copy
//! is caught too).

use std::collections::BTreeMap;

use super::need;
use crate::dataset::Split;
use crate::validate::{frame_label, Check, Context, Outcome};

pub struct NoDuplicateImagesAcrossSplits;

impl Check for NoDuplicateImagesAcrossSplits {
    fn code(&self) -> &'static str {
        "V009"
    }
    fn name(&self) -> &'static str {
        "duplicate-images"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let images = need!(context.images, "frames table");
        let mut first_train: BTreeMap<[u8; 16], usize> = BTreeMap::new();
        for (i, (f, image)) in frames.iter().zip(images).enumerate() {
            if f.split == Split::Train && image.result.is_ok() {
                first_train.entry(image.pixel_hash).or_insert(i);
            }
        }
        let offenders: Vec<String> = frames
            .iter()
            .zip(images)
            .filter(|(f, image)| f.split == Split::Test && image.result.is_ok())
            .filter_map(|(f, image)| {
                first_train.get(&image.pixel_hash).map(|&j| {
                    format!("{} (test) shows the same picture as {} (train)", frame_label(f), frame_label(&frames[j]))
                })
            })
            .collect();
        crate::validate::conclude(
            offenders,
            format!("no picture shared by train and test among {}", frames.len()),
            "test image(s) also in train",
        )
    }
}
