//! V006: class ids are in range and consistent with the centroids: each frame's class is its
//! nearest centroid, its next class is the next different class along its route, and the
//! classes table counts its frames.

use std::collections::BTreeMap;

use super::need;
use crate::dataset::classes::Classes;
use crate::dataset::labels::label_route;
use crate::validate::{frame_label, Check, Context, Outcome};

/// Slack on "nearest centroid" for positions equidistant from two centroids, metres.
const TIE_TOLERANCE_M: f64 = 1e-6;

pub struct ClassesConsistent;

impl Check for ClassesConsistent {
    fn code(&self) -> &'static str {
        "V006"
    }
    fn name(&self) -> &'static str {
        "classes"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let classes = need!(context.classes, "classes table");
        let routes = need!(context.routes, "routes table");
        let manifest = need!(context.manifest, "manifest");
        let mut offenders = Vec::new();
        let n = classes.len();
        if n as u64 != manifest.counts.classes {
            offenders.push(format!("classes.parquet: {n} classes, manifest says {}", manifest.counts.classes));
        }
        for (i, c) in classes.iter().enumerate() {
            if c.class_id != i as i32 {
                offenders
                    .push(format!("classes.parquet row {i}: class_id {} (ids must be 0..{n} in order)", c.class_id));
            }
        }
        let centroids = Classes { centroids: classes.iter().map(|c| c.centroid).collect() };
        let mut counts = vec![0i64; n];
        for f in frames {
            let in_range = |id: i32| id >= 0 && (id as usize) < n;
            if !in_range(f.class_id) || !in_range(f.next_class_id) {
                offenders.push(format!(
                    "{}: class_id {} / next_class_id {} outside 0..{n}",
                    frame_label(f),
                    f.class_id,
                    f.next_class_id
                ));
                continue;
            }
            counts[f.class_id as usize] += 1;
            let nearest = centroids.nearest(f.position);
            let d_assigned = f.position.distance_to(centroids.centroids[f.class_id as usize]);
            let d_nearest = f.position.distance_to(centroids.centroids[nearest]);
            if d_assigned > d_nearest + TIE_TOLERANCE_M {
                offenders.push(format!(
                    "{}: class_id {} is {d_assigned:.1} m away but class {nearest} is nearer ({d_nearest:.1} m)",
                    frame_label(f),
                    f.class_id
                ));
            }
        }
        for (i, c) in classes.iter().enumerate() {
            if counts.get(i).is_some_and(|k| *k != c.frame_count) {
                offenders.push(format!(
                    "classes.parquet class {i}: frame_count {} but {} frames have it",
                    c.frame_count, counts[i]
                ));
            }
        }
        if offenders.is_empty() {
            // Next classes, recomputed along each route in frame order.
            let ends: BTreeMap<i32, _> = routes.iter().map(|r| (r.route_id, r.end)).collect();
            let mut by_route: BTreeMap<i32, Vec<_>> = BTreeMap::new();
            for f in frames {
                by_route.entry(f.route_id).or_default().push(f);
            }
            for (route_id, mut members) in by_route {
                members.sort_by_key(|f| f.frame_index);
                let Some(end) = ends.get(&route_id) else { continue };
                let positions: Vec<_> = members.iter().map(|f| f.position).collect();
                let headings: Vec<f64> = members.iter().map(|f| f.heading_deg).collect();
                for (f, want) in members.iter().zip(label_route(&positions, &headings, *end, &centroids)) {
                    if f.next_class_id != want.next_class_id {
                        offenders.push(format!(
                            "{}: next_class_id {} but the route next enters class {}",
                            frame_label(f),
                            f.next_class_id,
                            want.next_class_id
                        ));
                    }
                }
            }
        }
        crate::validate::conclude(
            offenders,
            format!("{} frames consistent with {n} centroids", frames.len()),
            "class inconsistenc(ies)",
        )
    }
}
