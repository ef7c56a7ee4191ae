//! Train/test splits, assigned per base route so a route's augmented copies never leak across
//! the split, and `uavnav split`: rewriting the split of an existing dataset without
//! re-rendering a frame.

use std::collections::BTreeMap;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::manifest::Manifest;
use super::{tables, DatasetError, Split, ROUTES_FILE};
use crate::geo::MapPoint;
use crate::route::Polyline;
use crate::seeding::{stream, Purpose};

/// How base routes are split into train and test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "kebab-case", deny_unknown_fields)]
pub enum SplitRule {
    /// The paper's rule: base route index % 5 == 0 is test.
    Paper,
    /// A seeded random share of the base routes is test.
    Random { test_fraction: f64, seed: u64 },
    /// Spatial hold-out: the base routes whose midpoints lie furthest along a seeded random
    /// direction are test, so test routes cover ground the training routes mostly do not.
    Spatial { test_fraction: f64, seed: u64 },
}

impl SplitRule {
    /// Checks the rule's parameters.
    ///
    /// # Errors
    /// A test fraction outside (0, 1).
    pub fn validate(&self) -> Result<(), DatasetError> {
        match self {
            SplitRule::Paper => Ok(()),
            SplitRule::Random { test_fraction, .. } | SplitRule::Spatial { test_fraction, .. } => {
                if test_fraction.is_finite() && *test_fraction > 0.0 && *test_fraction < 1.0 {
                    Ok(())
                } else {
                    Err(DatasetError::SplitRule(format!("test fraction {test_fraction} must be in (0, 1)")))
                }
            }
        }
    }

    /// Split of every base route, given each one's midpoint.
    pub fn assign(&self, sites: &BTreeMap<i32, MapPoint>) -> BTreeMap<i32, Split> {
        let ids: Vec<i32> = sites.keys().copied().collect();
        let test_count = |fraction: f64| {
            let n = ids.len();
            if n < 2 {
                0
            } else {
                ((n as f64 * fraction).round() as usize).clamp(1, n - 1)
            }
        };
        let test: Vec<i32> = match self {
            SplitRule::Paper => ids.iter().copied().filter(|id| id % 5 == 0).collect(),
            SplitRule::Random { test_fraction, seed } => {
                let mut shuffled = ids.clone();
                shuffled.shuffle(&mut stream(*seed, Purpose::Split, 0));
                shuffled.truncate(test_count(*test_fraction));
                shuffled
            }
            SplitRule::Spatial { test_fraction, seed } => {
                let direction = stream(*seed, Purpose::Split, 1).random_range(0.0..360.0f64).to_radians();
                let mut scored: Vec<(f64, i32)> =
                    sites.iter().map(|(id, p)| (p.x_m * direction.cos() + p.y_m * direction.sin(), *id)).collect();
                scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                scored.into_iter().take(test_count(*test_fraction)).map(|(_, id)| id).collect()
            }
        };
        ids.iter().map(|id| (*id, if test.contains(id) { Split::Test } else { Split::Train })).collect()
    }
}

/// Midpoint (by arc length) of a route plan.
pub fn plan_midpoint(plan: &[MapPoint]) -> MapPoint {
    let line = Polyline::new(plan.to_vec());
    line.at(line.length_m() / 2.0).0
}

/// What a re-split changed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResplitSummary {
    pub routes: usize,
    pub train_frames: u64,
    pub test_frames: u64,
    pub moved_routes: usize,
}

/// Rewrites the split of an existing dataset under a new rule: the routes and frames tables,
/// the manifest and the card are rewritten into a new directory that then replaces the old
/// one, so an interruption leaves the old dataset as it was. A 1.0.0 dataset (one frames
/// file) comes out in the current layout, one frames file per split.
///
/// # Errors
/// Unreadable dataset, invalid rule, I/O failure.
pub fn resplit_dataset(dataset: &Path, rule: &SplitRule) -> Result<ResplitSummary, DatasetError> {
    rule.validate()?;
    let mut manifest = Manifest::read(dataset)?;
    let mut routes = tables::read_routes(&dataset.join(ROUTES_FILE))?;
    let mut sites = BTreeMap::new();
    for route in &routes {
        sites.entry(route.base_route_id).or_insert_with(|| plan_midpoint(&route.plan));
    }
    let assignment = rule.assign(&sites);
    let mut route_split = BTreeMap::new();
    let mut moved_routes = 0;
    for route in &mut routes {
        let split = assignment.get(&route.base_route_id).copied().unwrap_or(Split::Train);
        if split != route.split {
            moved_routes += 1;
        }
        route.split = split;
        route_split.insert(route.route_id, split);
    }

    let staging = super::staging::Staging::create(dataset)?;
    tables::write_routes(&staging.path().join(ROUTES_FILE), &routes)?;
    let mut writers = tables::SplitWriters::new(staging.path());
    let (mut train_frames, mut test_frames) = (0u64, 0u64);
    let parts = super::frame_parts(dataset)?;
    for item in tables::frame_batches(&parts, None) {
        let (frames_in, batch) = item?;
        let route_ids = tables::Columns::new(frames_in, &batch).i32("route_id")?;
        let mut splits = Vec::with_capacity(batch.num_rows());
        for route_id in route_ids.values() {
            let split = route_split.get(route_id).copied().ok_or_else(|| DatasetError::Invalid {
                path: frames_in.to_path_buf(),
                reason: format!("frame of route {route_id}, which the routes table does not have"),
            })?;
            match split {
                Split::Train => train_frames += 1,
                Split::Test => test_frames += 1,
            }
            splits.push(split);
        }
        let batch = tables::replace_string_column(&batch, "split", splits.iter().map(|s| s.as_str()))
            .map_err(|e| DatasetError::Parquet { path: frames_in.to_path_buf(), reason: e.to_string() })?;
        writers.write(&batch, &splits)?;
    }
    let known = writers.close()?;
    let frame_files: Vec<&std::ffi::OsStr> = parts.iter().filter_map(|p| p.file_name()).collect();
    for name in manifest.files.keys() {
        if name != ROUTES_FILE && !frame_files.iter().any(|f| *f == name.as_str()) {
            let (from, to) = (dataset.join(name), staging.path().join(name));
            std::fs::copy(&from, &to).map_err(DatasetError::io(&from))?;
        }
    }
    manifest.split = rule.clone();
    manifest.counts.train_frames = train_frames;
    manifest.counts.test_frames = test_frames;
    manifest.files = super::staging::file_entries_with(staging.path(), &known)?;
    // The rewrite is in the current layout, whatever the dataset's was.
    manifest.schema_version = super::schema::SCHEMA_VERSION.to_string();
    manifest.write(staging.path())?;
    staging.commit(dataset, true)?;
    Ok(ResplitSummary { routes: routes.len(), train_frames, test_frames, moved_routes })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sites(n: i32) -> BTreeMap<i32, MapPoint> {
        (0..n).map(|i| (i, MapPoint::new(i as f64 * 100.0, 0.0))).collect()
    }

    #[test]
    fn paper_rule_takes_every_fifth_route() {
        let split = SplitRule::Paper.assign(&sites(11));
        let test: Vec<i32> = split.iter().filter(|(_, s)| **s == Split::Test).map(|(i, _)| *i).collect();
        assert_eq!(test, vec![0, 5, 10]);
    }

    #[test]
    fn random_rule_is_seeded_and_sized() {
        let rule = SplitRule::Random { test_fraction: 0.25, seed: 3 };
        let a = rule.assign(&sites(20));
        assert_eq!(a, rule.assign(&sites(20)));
        assert_eq!(a.values().filter(|s| **s == Split::Test).count(), 5);
        let other = SplitRule::Random { test_fraction: 0.25, seed: 4 }.assign(&sites(20));
        assert_ne!(a, other);
    }

    #[test]
    fn spatial_rule_holds_out_one_side() {
        let rule = SplitRule::Spatial { test_fraction: 0.3, seed: 9 };
        let split = rule.assign(&sites(10));
        let test: Vec<i32> = split.iter().filter(|(_, s)| **s == Split::Test).map(|(i, _)| *i).collect();
        assert_eq!(test.len(), 3);
        // On a line of routes the held-out ones are contiguous: one end of the line.
        assert!(test == vec![0, 1, 2] || test == vec![7, 8, 9], "{test:?}");
    }

    #[test]
    fn bad_fraction_is_refused() {
        assert!(SplitRule::Random { test_fraction: 1.5, seed: 0 }.validate().is_err());
        assert!(SplitRule::Spatial { test_fraction: f64::NAN, seed: 0 }.validate().is_err());
    }
}
