//! V007: every route's frames are contiguous (frame_index 0..n-1 in frame_id order), match the
//! routes table, and are spaced plausibly: rendered routes within the manifest's spacing range,
//! ingested flights (whose speed varies) within four times their own median spacing plus 5 m,
//! which catches GNSS jumps and frames of another flight.

use std::collections::{BTreeMap, BTreeSet};

use super::need;
use crate::validate::{frame_label, Check, Context, Outcome};

pub struct RouteContinuity;

impl Check for RouteContinuity {
    fn code(&self) -> &'static str {
        "V007"
    }
    fn name(&self) -> &'static str {
        "route-continuity"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let routes = need!(context.routes, "routes table");
        let manifest = need!(context.manifest, "manifest");
        let spacing = manifest.spacing_m;
        let (min_gap, max_gap) = (0.9 * spacing.min - 0.5, 1.1 * spacing.max + 0.5);
        let mut offenders = Vec::new();

        let mut seen_ids = BTreeSet::new();
        for f in frames {
            if !seen_ids.insert(f.frame_id) {
                offenders.push(format!("{}: frame_id used twice", frame_label(f)));
            }
        }
        let mut by_route: BTreeMap<i32, Vec<_>> = BTreeMap::new();
        for f in frames {
            by_route.entry(f.route_id).or_default().push(f);
        }
        let mut known = BTreeSet::new();
        let flights: BTreeSet<i32> =
            routes.iter().filter(|r| r.source == crate::dataset::Source::Flight).map(|r| r.route_id).collect();
        for r in routes {
            if !known.insert(r.route_id) {
                offenders.push(format!("routes.parquet: route_id {} appears twice", r.route_id));
            }
            let members = by_route.get(&r.route_id).map(Vec::as_slice).unwrap_or(&[]);
            if members.len() != r.frame_count.max(0) as usize {
                offenders.push(format!(
                    "route {}: {} frames, routes table says {}",
                    r.route_id,
                    members.len(),
                    r.frame_count
                ));
            }
            if let Some(first) = members.iter().map(|f| f.frame_id).min() {
                if first != r.first_frame_id {
                    offenders.push(format!(
                        "route {}: first frame_id {first}, routes table says {}",
                        r.route_id, r.first_frame_id
                    ));
                }
            }
        }
        for (route_id, members) in &mut by_route {
            if !known.contains(route_id) {
                offenders.push(format!("route {route_id}: {} frames but no row in routes.parquet", members.len()));
                continue;
            }
            members.sort_by_key(|f| f.frame_id);
            let (lo, hi) = if flights.contains(route_id) {
                let mut gaps: Vec<f64> = members.windows(2).map(|w| w[0].position.distance_to(w[1].position)).collect();
                gaps.sort_by(f64::total_cmp);
                let median = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0);
                (0.0, 4.0 * median + 5.0)
            } else {
                (min_gap, max_gap)
            };
            for (i, f) in members.iter().enumerate() {
                if f.frame_index != i as i32 {
                    offenders.push(format!("{}: frame_index {} where {i} was due", frame_label(f), f.frame_index));
                    break;
                }
                if i > 0 {
                    let gap = members[i - 1].position.distance_to(f.position);
                    if !(gap >= lo && gap <= hi) {
                        offenders.push(format!(
                            "{}: {gap:.1} m from the previous frame, outside {lo:.1}-{hi:.1} m",
                            frame_label(f)
                        ));
                    }
                }
            }
        }
        crate::validate::conclude(
            offenders,
            format!("{} routes contiguous and plausibly spaced", routes.len()),
            "continuity problem(s)",
        )
    }
}
