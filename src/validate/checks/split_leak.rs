//! V008: no route is in two splits: a route's frames share its split, and all copies of a base
//! route (its augmented versions) share one split.

use std::collections::BTreeMap;

use super::need;
use crate::dataset::Split;
use crate::validate::{frame_label, Check, Context, Outcome};

pub struct NoRouteInTwoSplits;

impl Check for NoRouteInTwoSplits {
    fn code(&self) -> &'static str {
        "V008"
    }
    fn name(&self) -> &'static str {
        "split-leak"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let routes = need!(context.routes, "routes table");
        let mut offenders = Vec::new();
        let mut route_split: BTreeMap<i32, Split> = BTreeMap::new();
        let mut base_split: BTreeMap<i32, (Split, i32)> = BTreeMap::new();
        for r in routes {
            if let Some(previous) = route_split.insert(r.route_id, r.split) {
                if previous != r.split {
                    offenders.push(format!(
                        "routes.parquet: route {} listed in both {} and {}",
                        r.route_id,
                        previous.as_str(),
                        r.split.as_str()
                    ));
                }
            }
            match base_split.get(&r.base_route_id) {
                Some((split, other)) if *split != r.split => offenders.push(format!(
                    "routes.parquet: route {} ({}) and route {other} ({}) are copies of base route {}",
                    r.route_id,
                    r.split.as_str(),
                    split.as_str(),
                    r.base_route_id
                )),
                Some(_) => {}
                None => {
                    base_split.insert(r.base_route_id, (r.split, r.route_id));
                }
            }
        }
        let mut frame_splits: BTreeMap<i32, BTreeMap<&'static str, usize>> = BTreeMap::new();
        for f in frames {
            *frame_splits.entry(f.route_id).or_default().entry(f.split.as_str()).or_default() += 1;
            if let Some(split) = route_split.get(&f.route_id) {
                if *split != f.split {
                    offenders.push(format!(
                        "{}: split {} but its route is {}",
                        frame_label(f),
                        f.split.as_str(),
                        split.as_str()
                    ));
                }
            }
        }
        for (route_id, splits) in frame_splits {
            if splits.len() > 1 {
                let parts: Vec<String> = splits.iter().map(|(s, n)| format!("{n} {s}")).collect();
                offenders.insert(0, format!("route {route_id}: frames in two splits ({})", parts.join(", ")));
            }
        }
        crate::validate::conclude(offenders, format!("{} routes each in one split", routes.len()), "split leak(s)")
    }
}
