//! uavnav split: rewriting the split without re-rendering.

use indicatif::ProgressBar;
use tempfile::tempdir;
use uavnav::dataset::manifest::Manifest;
use uavnav::dataset::{resplit_dataset, tables, Split, SplitRule, FRAMES_FILE, ROUTES_FILE};
use uavnav::validate::validate;

use crate::build_tiny;

#[test]
fn resplit_changes_only_the_split_and_stays_valid() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let before = tables::read_frame_records(&out.join(FRAMES_FILE)).unwrap();
    let rule = SplitRule::Random { test_fraction: 0.5, seed: 1 };
    let summary = resplit_dataset(&out, &rule).unwrap();
    assert_eq!(summary.routes, 8);
    let after = tables::read_frame_records(&out.join(FRAMES_FILE)).unwrap();
    assert_eq!(before.len(), after.len());
    for (a, b) in before.iter().zip(&after) {
        let mut b = b.clone();
        b.split = a.split;
        assert_eq!(*a, b, "only the split may change");
    }
    let routes = tables::read_routes(&out.join(ROUTES_FILE)).unwrap();
    assert_eq!(routes.iter().filter(|r| r.split == Split::Test).count(), 4);
    let manifest = Manifest::read(&out).unwrap();
    assert_eq!(manifest.split, rule);
    assert_eq!(manifest.counts.test_frames + manifest.counts.train_frames, after.len() as u64);
    let report = validate(&out, &ProgressBar::hidden());
    assert!(report.passed, "{}", report.to_text());

    let spatial = SplitRule::Spatial { test_fraction: 0.25, seed: 2 };
    resplit_dataset(&out, &spatial).unwrap();
    assert!(validate(&out, &ProgressBar::hidden()).passed);
    assert!(resplit_dataset(&out, &SplitRule::Random { test_fraction: 0.0, seed: 1 }).is_err());
}
