//! uavnav split: rewriting the split without re-rendering.

use indicatif::ProgressBar;
use tempfile::tempdir;
use uavnav::dataset::manifest::Manifest;
use uavnav::dataset::{frames_file, resplit_dataset, tables, Split, SplitRule, LEGACY_FRAMES_FILE, ROUTES_FILE};
use uavnav::validate::validate;

use crate::build_tiny;

#[test]
fn resplit_changes_only_the_split_and_stays_valid() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let before = tables::read_frame_records_in(&out).unwrap();
    let rule = SplitRule::Random { test_fraction: 0.5, seed: 1 };
    let summary = resplit_dataset(&out, &rule).unwrap();
    assert_eq!(summary.routes, 8);
    let after = tables::read_frame_records_in(&out).unwrap();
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

/// Rewrites a dataset in the 1.0.0 layout: one `frames.parquet` with both splits in frame-id
/// order, no card.
fn to_legacy_layout(dataset: &std::path::Path) {
    let mut rows: Vec<(i64, arrow_array::RecordBatch)> = Vec::new();
    for part in uavnav::dataset::frame_parts(dataset).unwrap() {
        for batch in tables::open_reader(&part, None).unwrap() {
            let batch = batch.unwrap();
            let ids = tables::frame_records(&part, &batch).unwrap();
            rows.extend(ids.iter().enumerate().map(|(i, r)| (r.frame_id, batch.slice(i, 1))));
        }
        std::fs::remove_file(&part).unwrap();
    }
    rows.sort_by_key(|(id, _)| *id);
    let mut writer = tables::TableWriter::create(&dataset.join(LEGACY_FRAMES_FILE), tables::frames_schema()).unwrap();
    for (_, row) in &rows {
        writer.write(row).unwrap();
    }
    let entry = writer.close().unwrap();
    let mut manifest = Manifest::read(dataset).unwrap();
    manifest.files.retain(|name, _| !name.starts_with("frames-"));
    manifest.files.insert(LEGACY_FRAMES_FILE.to_string(), entry);
    manifest.schema_version = "1.0.0".into();
    manifest.write(dataset).unwrap();
    std::fs::remove_file(dataset.join(uavnav::dataset::CARD_FILE)).unwrap();
}

#[test]
fn a_dataset_of_the_old_layout_is_read_and_split_rewrites_it_in_the_new() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let current = tables::read_frame_records_in(&out).unwrap();
    to_legacy_layout(&out);
    // Readers take it as it is; validate says what is out of date.
    assert_eq!(tables::read_frame_records_in(&out).unwrap(), current);
    let report = validate(&out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V001", "V012"], "{}", report.to_text());
    let v001 = report.checks.iter().find(|c| c.code == "V001").unwrap();
    assert!(
        v001.offenders.iter().any(|o| o.contains("schema_version 1.0.0 (this build reads 1.1.0)")),
        "{:?}",
        v001.offenders
    );
    // Re-splitting by its own rule migrates it: same frames, one file per split, a card.
    resplit_dataset(&out, &SplitRule::Paper).unwrap();
    assert!(!out.join(LEGACY_FRAMES_FILE).exists());
    assert!(out.join(frames_file(Split::Train)).exists() && out.join(frames_file(Split::Test)).exists());
    assert_eq!(tables::read_frame_records_in(&out).unwrap(), current);
    let report = validate(&out, &ProgressBar::hidden());
    assert!(report.passed, "{}", report.to_text());
}
