//! validate: a clean dataset passes; each kind of damage fails the check that names it.

use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Int32Array, RecordBatch, StringArray, StructArray};
use indicatif::ProgressBar;
use tempfile::tempdir;
use uavnav::dataset::FRAMES_FILE;
use uavnav::validate::{validate, Status};

use crate::{build_tiny, edit_frames};

fn replace(batch: &RecordBatch, name: &str, column: ArrayRef) -> RecordBatch {
    let index = batch.schema().index_of(name).unwrap();
    let mut columns = batch.columns().to_vec();
    columns[index] = column;
    RecordBatch::try_new(batch.schema(), columns).unwrap()
}

#[test]
fn clean_dataset_passes_every_check() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let report = validate(&out, &ProgressBar::hidden());
    assert!(report.passed, "{}", report.to_text());
    assert_eq!(report.checks.len(), 10);
    let codes: Vec<&str> = report.checks.iter().map(|c| c.code).collect();
    assert_eq!(codes, ["V001", "V002", "V003", "V004", "V005", "V006", "V007", "V008", "V009", "V010"]);
}

#[test]
fn one_corrupted_image_fails_the_image_check_naming_the_frame() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    edit_frames(&out, |mut batches| {
        let b = &batches[0];
        let image = b.column_by_name("image").unwrap().as_any().downcast_ref::<StructArray>().unwrap();
        let bytes = image.column(0).as_any().downcast_ref::<BinaryArray>().unwrap();
        let mut values: Vec<Vec<u8>> = (0..bytes.len()).map(|i| bytes.value(i).to_vec()).collect();
        let n = values[3].len();
        values[3].truncate(n / 2); // a PNG cut in half
        let fields = image.fields().clone();
        let new_bytes = BinaryArray::from_iter_values(values.iter());
        let new_image = StructArray::new(fields, vec![Arc::new(new_bytes), image.column(1).clone()], None);
        batches[0] = replace(b, "image", Arc::new(new_image));
        batches
    });
    let report = validate(&out, &ProgressBar::hidden());
    assert!(!report.passed);
    assert_eq!(report.failed_codes(), vec!["V003"], "{}", report.to_text());
    let images = report.checks.iter().find(|c| c.code == "V003").unwrap();
    assert_eq!(images.offender_count, 1);
    assert!(images.offenders[0].contains("frame_id 3 "), "{}", images.offenders[0]);
}

#[test]
fn one_flipped_class_id_fails_the_class_check() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    edit_frames(&out, |mut batches| {
        let b = &batches[0];
        let class = b.column_by_name("class_id").unwrap().as_any().downcast_ref::<Int32Array>().unwrap();
        let mut values: Vec<i32> = class.values().to_vec();
        values[10] = (values[10] + 1) % 12;
        batches[0] = replace(b, "class_id", Arc::new(Int32Array::from(values)));
        batches
    });
    let report = validate(&out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V006"], "{}", report.to_text());
    let classes = report.checks.iter().find(|c| c.code == "V006").unwrap();
    assert!(classes.offenders.iter().any(|o| o.contains("frame_id 10 ")), "{:?}", classes.offenders);
}

#[test]
fn a_route_copied_into_both_splits_fails_the_split_checks() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    // Route 1 is train; append a copy of its frames marked test.
    edit_frames(&out, |mut batches| {
        let b = batches[0].clone();
        let route = b.column_by_name("route_id").unwrap().as_any().downcast_ref::<Int32Array>().unwrap();
        let rows: Vec<u32> = (0..b.num_rows() as u32).filter(|i| route.value(*i as usize) == 1).collect();
        let taken = arrow_select_take(&b, &rows);
        let splits: StringArray = std::iter::repeat_n(Some("test"), taken.num_rows()).collect();
        batches.push(replace(&taken, "split", Arc::new(splits)));
        batches
    });
    let report = validate(&out, &ProgressBar::hidden());
    let failed = report.failed_codes();
    assert!(failed.contains(&"V008") && failed.contains(&"V009"), "{}", report.to_text());
    let leak = report.checks.iter().find(|c| c.code == "V008").unwrap();
    assert!(leak.offenders[0].contains("route 1: frames in two splits"), "{:?}", leak.offenders);
}

/// Rows of a batch by index (a small stand-in for arrow's `take`).
fn arrow_select_take(batch: &RecordBatch, rows: &[u32]) -> RecordBatch {
    let parts: Vec<RecordBatch> = rows.iter().map(|r| batch.slice(*r as usize, 1)).collect();
    arrow_concat(&parts)
}

fn arrow_concat(parts: &[RecordBatch]) -> RecordBatch {
    let schema = parts[0].schema();
    let mut out = parts[0].clone();
    for p in &parts[1..] {
        let columns: Vec<ArrayRef> = (0..schema.fields().len())
            .map(|i| {
                let a = out.column(i).to_data();
                let b = p.column(i).to_data();
                let mut mutable = arrow_data::transform::MutableArrayData::new(vec![&a, &b], false, a.len() + b.len());
                mutable.extend(0, 0, a.len());
                mutable.extend(1, 0, b.len());
                arrow_array::make_array(mutable.freeze())
            })
            .collect();
        out = RecordBatch::try_new(schema.clone(), columns).unwrap();
    }
    out
}

#[test]
fn truncated_table_and_missing_manifest_fail_without_panicking() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let frames = out.join(FRAMES_FILE);
    let bytes = std::fs::read(&frames).unwrap();
    std::fs::write(&frames, &bytes[..bytes.len() / 3]).unwrap();
    let report = validate(&out, &ProgressBar::hidden());
    assert!(!report.passed);
    let manifest = report.checks.iter().find(|c| c.code == "V001").unwrap();
    assert_eq!(manifest.status, Status::Fail);
    assert!(manifest.offenders.iter().any(|o| o.starts_with("frames.parquet")), "{:?}", manifest.offenders);
    let images = report.checks.iter().find(|c| c.code == "V003").unwrap();
    assert_eq!(images.status, Status::Skip);
    assert!(images.message.contains("frames.parquet"), "{}", images.message);

    std::fs::remove_file(out.join("manifest.json")).unwrap();
    let report = validate(&out, &ProgressBar::hidden());
    assert!(report.failed_codes().contains(&"V001"));
}

#[test]
fn json_report_lists_every_check() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let report = validate(&out, &ProgressBar::hidden());
    let json: serde_json::Value = serde_json::to_value(&report).unwrap();
    assert_eq!(json["passed"], true);
    assert_eq!(json["checks"].as_array().unwrap().len(), 10);
    assert_eq!(json["checks"][2]["name"], "images");
    assert_eq!(json["checks"][2]["status"], "pass");
}
