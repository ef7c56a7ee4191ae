//! V010: augmentation tags are known and declared by the manifest, and every frame carries its
//! route's tag.

use std::collections::BTreeMap;

use super::need;
use crate::augment::Augmentation;
use crate::validate::{Check, Context, Outcome};

pub struct AugmentationTagsValid;

impl Check for AugmentationTagsValid {
    fn code(&self) -> &'static str {
        "V010"
    }
    fn name(&self) -> &'static str {
        "augmentation-tags"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frame_tags = need!(context.frame_tags, "frames table augmentation column");
        let route_tags = need!(context.route_tags, "routes table augmentation column");
        let manifest = need!(context.manifest, "manifest");
        let known = |tag: &str| Augmentation::parse(tag).is_some() && manifest.augmentations.iter().any(|a| a == tag);
        let mut offenders = Vec::new();
        let mut by_route: BTreeMap<i32, &str> = BTreeMap::new();
        for (route_id, tag) in route_tags {
            if !known(tag) {
                offenders.push(format!("routes.parquet route {route_id}: unknown augmentation `{tag}`"));
            }
            by_route.insert(*route_id, tag);
        }
        for (frame_id, route_id, tag) in frame_tags {
            if !known(tag) {
                offenders
                    .push(format!("frames table frame_id {frame_id} (route {route_id}): unknown augmentation `{tag}`"));
            } else if by_route.get(route_id).is_some_and(|t| t != tag) {
                offenders.push(format!(
                    "frames table frame_id {frame_id}: augmentation `{tag}` but route {route_id} is `{}`",
                    by_route[route_id]
                ));
            }
        }
        let mut used: Vec<&str> = by_route.values().copied().collect();
        used.sort();
        used.dedup();
        crate::validate::conclude(offenders, format!("tags valid ({})", used.join(", ")), "bad augmentation tag(s)")
    }
}
