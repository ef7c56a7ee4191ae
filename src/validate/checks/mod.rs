//! The checks, one file each, in code order.

mod angle_labels;
mod augmentation_tags;
mod card;
mod classes;
mod duplicate_images;
mod images;
mod manifest;
pub mod pictures;
mod positions;
mod route_continuity;
mod schema;
mod split_leak;

use super::Check;

/// Every check, in code order.
pub fn all() -> Vec<Box<dyn Check>> {
    vec![
        Box::new(manifest::ManifestMatchesFiles),
        Box::new(schema::SchemaConformance),
        Box::new(images::ImagesDecode),
        Box::new(positions::PositionsOnMap),
        Box::new(angle_labels::AngleLabelsUnit),
        Box::new(classes::ClassesConsistent),
        Box::new(route_continuity::RouteContinuity),
        Box::new(split_leak::NoRouteInTwoSplits),
        Box::new(duplicate_images::NoDuplicateImagesAcrossSplits),
        Box::new(augmentation_tags::AugmentationTagsValid),
        Box::new(pictures::PicturesMatchPoses),
        Box::new(card::CardMatchesManifest),
    ]
}

/// Unwraps a loaded table or returns a `Skip` naming what could not be read.
macro_rules! need {
    ($loaded:expr, $what:expr) => {
        match &$loaded {
            Ok(value) => value,
            Err(e) => return crate::validate::Outcome::Skip(format!("{} unreadable: {e}", $what)),
        }
    };
}
pub(crate) use need;
