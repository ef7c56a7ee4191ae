//! Writing an ingested flight: relabelling every frame against the classes, streaming the
//! frames tables, and the manifest of a new dataset of flights.

use std::collections::BTreeMap;

use super::{IngestOptions, IngestedRoute};
use crate::augment::Augmentation;
use crate::camera::Camera;
use crate::dataset::classes::Classes;
use crate::dataset::labels::label_route;
use crate::dataset::manifest::{sha256_file, Counts, ImageInfo, Manifest, SourceMap, ToolInfo};
use crate::dataset::split::SplitRule;
use crate::dataset::{DatasetError, FrameRecord, RouteRecord};
use crate::geo::{MapPoint, Orthophoto};
use crate::route::Preset;

/// Re-labels every frame of every route against `classes` (as the builder labels rendered
/// routes: positions and headings in frame order, towards the route's end).
pub(super) fn relabel(frames: &mut [FrameRecord], routes: &[RouteRecord], classes: &Classes) {
    let ends: BTreeMap<i32, MapPoint> = routes.iter().map(|r| (r.route_id, r.end)).collect();
    let mut by_route: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
    for (i, f) in frames.iter().enumerate() {
        by_route.entry(f.route_id).or_default().push(i);
    }
    for (route_id, mut members) in by_route {
        members.sort_by_key(|&i| frames[i].frame_index);
        let positions: Vec<MapPoint> = members.iter().map(|&i| frames[i].position).collect();
        let headings: Vec<f64> = members.iter().map(|&i| frames[i].heading_deg).collect();
        let end = ends.get(&route_id).copied().unwrap_or(positions[positions.len() - 1]);
        for (&i, label) in members.iter().zip(label_route(&positions, &headings, end, classes)) {
            let f = &mut frames[i];
            f.class_id = label.class_id;
            f.next_class_id = label.next_class_id;
            f.angle_deg = label.angle_deg;
            f.angle_sin = label.angle_sin;
            f.angle_cos = label.angle_cos;
            f.dx_next_m = label.dx_next_m;
            f.dy_next_m = label.dy_next_m;
        }
    }
}

pub(super) fn new_manifest(
    options: &IngestOptions,
    map: &Orthophoto,
    camera: Camera,
    classes: usize,
    ingested: IngestedRoute,
) -> Result<Manifest, DatasetError> {
    let (map_sha256, map_bytes) = sha256_file(&options.map)?;
    // A dataset of flights only: the preset records the camera and class count; its route
    // geometry fields describe no rendered route.
    let preset =
        Preset { name: "flight".into(), base_routes: 0, classes, camera, augmented_copies: 0, ..Preset::paper() };
    Ok(Manifest {
        schema_version: crate::dataset::schema::SCHEMA_VERSION.to_string(),
        tool: ToolInfo::current(),
        source_map: SourceMap::describe(&options.map, map, map_sha256, map_bytes),
        spacing_m: preset.spacing_m(),
        preset,
        seed: options.seed,
        split: SplitRule::Paper,
        image: ImageInfo { width_px: camera.width_px, height_px: camera.height_px, format: "png".into() },
        augmentations: Augmentation::ALL.iter().map(|a| a.as_str().to_string()).collect(),
        counts: Counts { routes: 0, frames: 0, classes: 0, train_frames: 0, test_frames: 0 },
        files: BTreeMap::new(),
        ingested: vec![ingested],
        release_of: None,
    })
}
