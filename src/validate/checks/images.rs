//! V003: every image decodes as an RGB PNG of the manifest's frame size.

use super::need;
use crate::validate::{frame_label, Check, Context, Outcome};

pub struct ImagesDecode;

impl Check for ImagesDecode {
    fn code(&self) -> &'static str {
        "V003"
    }
    fn name(&self) -> &'static str {
        "images"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let images = need!(context.images, "frames table");
        let manifest = need!(context.manifest, "manifest");
        let want = (manifest.image.width_px, manifest.image.height_px);
        let offenders: Vec<String> = frames
            .iter()
            .zip(images)
            .filter_map(|(f, image)| match &image.result {
                Err(e) => Some(format!("{}: {e}", frame_label(f))),
                Ok(size) if *size != want => {
                    Some(format!("{}: {}x{} px, expected {}x{}", frame_label(f), size.0, size.1, want.0, want.1))
                }
                Ok(_) => None,
            })
            .collect();
        crate::validate::conclude(
            offenders,
            format!("{} images decode as {}x{} RGB PNG", images.len(), want.0, want.1),
            "image(s) do not decode at the frame size",
        )
    }
}
