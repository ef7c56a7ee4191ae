//! validate: a clean dataset passes; each kind of damage fails the check that names it.

use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Int32Array, RecordBatch, StringArray, StructArray};
use indicatif::ProgressBar;
use tempfile::tempdir;
use uavnav::dataset::{build_dataset, frames_file, Split, CARD_FILE};
use uavnav::validate::{validate, validate_with, Status, ValidateOptions};

use crate::{build_tiny, edit_frames, tiny_options};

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
    assert_eq!(report.checks.len(), 12);
    let codes: Vec<&str> = report.checks.iter().map(|c| c.code).collect();
    assert_eq!(codes, ["V001", "V002", "V003", "V004", "V005", "V006", "V007", "V008", "V009", "V010", "V011", "V012"]);
    let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
    assert!(pictures.message.contains("rendered 1.000"), "{}", pictures.message);
}

#[test]
fn one_corrupted_image_fails_the_image_check_naming_the_frame() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    // Route 0 is test and holds frames 0, 1, ...
    edit_frames(&out, Split::Test, |mut batches| {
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
    edit_frames(&out, Split::Test, |mut batches| {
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
    edit_frames(&out, Split::Train, |mut batches| {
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
    // The copies sit in the train file: the card's train split would hold test frames.
    let card = report.checks.iter().find(|c| c.code == "V012").unwrap();
    assert!(card.offenders[0].starts_with("frames-train.parquet: frame_id "), "{:?}", card.offenders);
    assert!(card.offenders[0].ends_with("has split test"), "{:?}", card.offenders);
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
    let frames = out.join(frames_file(Split::Test));
    let bytes = std::fs::read(&frames).unwrap();
    std::fs::write(&frames, &bytes[..bytes.len() / 3]).unwrap();
    let report = validate(&out, &ProgressBar::hidden());
    assert!(!report.passed);
    let manifest = report.checks.iter().find(|c| c.code == "V001").unwrap();
    assert_eq!(manifest.status, Status::Fail);
    assert!(manifest.offenders.iter().any(|o| o.starts_with("frames-test.parquet")), "{:?}", manifest.offenders);
    let images = report.checks.iter().find(|c| c.code == "V003").unwrap();
    assert_eq!(images.status, Status::Skip);
    assert!(images.message.contains("frames-test.parquet"), "{}", images.message);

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
    assert_eq!(json["checks"].as_array().unwrap().len(), 12);
    assert_eq!(json["checks"][2]["name"], "images");
    assert_eq!(json["checks"][2]["status"], "pass");
}

/// Exchanges the pictures of two frames (by row), leaving every other column as it was: what a
/// re-export that sorted the images and the metadata apart would leave.
/// `a` and `b` index the split's frames file (frame-id order).
fn swap_pictures(dataset: &std::path::Path, split: Split, a: usize, b: usize) {
    edit_frames(dataset, split, |batches| {
        let all = arrow_concat(&batches);
        let image = all.column_by_name("image").unwrap().as_any().downcast_ref::<StructArray>().unwrap();
        let bytes = image.column(0).as_any().downcast_ref::<BinaryArray>().unwrap();
        let mut values: Vec<Vec<u8>> = (0..bytes.len()).map(|i| bytes.value(i).to_vec()).collect();
        values.swap(a, b);
        let new_bytes = BinaryArray::from_iter_values(values.iter());
        let new_image =
            StructArray::new(image.fields().clone(), vec![Arc::new(new_bytes), image.column(1).clone()], None);
        vec![replace(&all, "image", Arc::new(new_image))]
    });
}

#[test]
fn two_exchanged_test_pictures_of_one_route_fail_the_picture_check_only() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let frames = uavnav::dataset::tables::read_frame_records(&out.join(frames_file(Split::Test))).unwrap();
    let test: Vec<usize> = (0..frames.len()).filter(|&i| frames[i].augmentation.as_str() == "none").collect();
    let route = frames[test[0]].route_id;
    let of_route: Vec<usize> = test.iter().copied().filter(|&i| frames[i].route_id == route).collect();
    // Adjacent frames (the hardest case: their views overlap most), then two far apart.
    for (a, b) in [(of_route[2], of_route[3]), (of_route[1], of_route[of_route.len() - 2])] {
        let (copy, _) = build_tiny(dir.path(), &format!("swap-{a}-{b}"));
        swap_pictures(&copy, Split::Test, a, b);
        let report = validate(&copy, &ProgressBar::hidden());
        assert_eq!(report.failed_codes(), vec!["V011"], "{}", report.to_text());
        let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
        assert_eq!(pictures.offender_count, 2, "{:?}", pictures.offenders);
        for i in [a, b] {
            let label = format!("frame_id {} ", frames[i].frame_id);
            assert!(pictures.offenders.iter().any(|o| o.contains(&label)), "{label}: {:?}", pictures.offenders);
        }
    }
    // A seeded sample checks that many frames, the same ones every time.
    let options = ValidateOptions { sample: Some(10), sample_seed: 4, ..Default::default() };
    let sampled = validate_with(&out, &options, &ProgressBar::hidden());
    let message = &sampled.checks.iter().find(|c| c.code == "V011").unwrap().message;
    assert!(message.starts_with("a seeded sample of 10 of "), "{message}");
    // Without its map the check cannot run, and says how to point at it.
    let moved = ValidateOptions { map: Some(dir.path().join("nowhere.tif")), ..Default::default() };
    let report = validate_with(&out, &moved, &ProgressBar::hidden());
    let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
    assert!(pictures.status == Status::Skip && pictures.message.contains("--map"), "{}", pictures.message);
}

#[test]
fn a_snow_copy_exchanged_with_a_picture_of_elsewhere_fails_the_picture_check() {
    // A snow copy's floor allows for snow burying the scene; a picture of another place is
    // not passed for that.
    let dir = tempdir().unwrap();
    let mut options = tiny_options(&dir.path().join("d"));
    options.preset.augmented_copies = 1;
    build_dataset(&options, &ProgressBar::hidden()).unwrap();
    let train = uavnav::dataset::tables::read_frame_records(&options.out.join(frames_file(Split::Train))).unwrap();
    let snow = (0..train.len()).find(|&i| train[i].augmentation.as_str() == "snow").unwrap();
    let away = (0..train.len())
        .find(|&i| {
            train[i].route_id != train[snow].route_id && train[i].position.distance_to(train[snow].position) > 300.0
        })
        .unwrap();
    swap_pictures(&options.out, Split::Train, snow, away);
    let report = validate(&options.out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V011"], "{}", report.to_text());
    let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
    assert_eq!(pictures.offender_count, 2, "{:?}", pictures.offenders);
    for i in [snow, away] {
        let label = format!("frame_id {} ", train[i].frame_id);
        assert!(pictures.offenders.iter().any(|o| o.contains(&label)), "{label}: {:?}", pictures.offenders);
    }
}

#[test]
fn the_card_is_checked_against_the_manifest() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let card = out.join(CARD_FILE);
    let text = std::fs::read_to_string(&card).unwrap();
    assert!(text.starts_with("---\n") && text.contains("\n  - split: test\n    path: frames-test.parquet\n"));
    // The prose under the header is the maintainer's.
    std::fs::write(&card, format!("{text}\nCollected for a course.\n")).unwrap();
    assert!(validate(&out, &ProgressBar::hidden()).passed);
    // A header that claims another licence, or a card that is gone, fails V012 alone.
    std::fs::write(&card, text.replace("license: unknown", "license: cc-by-4.0")).unwrap();
    let report = validate(&out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V012"], "{}", report.to_text());
    let check = report.checks.iter().find(|c| c.code == "V012").unwrap();
    assert!(
        check.offenders[0].contains("line 3: `license: cc-by-4.0`, the manifest gives `license: unknown`"),
        "{:?}",
        check.offenders
    );
    std::fs::remove_file(&card).unwrap();
    let report = validate(&out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V012"], "{}", report.to_text());
}

#[test]
fn an_nd_dataset_with_weather_over_farmland_validates_and_an_exchanged_picture_still_fails() {
    // Regression: over nd's uniform fields, correct fog, snow and rain copies used to fail the
    // picture check (120 of a full build's frames). A slice of the nd preset, every effect.
    let dir = tempdir().unwrap();
    let mut options = tiny_options(&dir.path().join("nd"));
    options.map = crate::flight_map::nd_map("2010");
    options.preset = uavnav::route::Preset { base_routes: 20, ..uavnav::route::Preset::named("nd").unwrap() };
    build_dataset(&options, &ProgressBar::hidden()).unwrap();
    let report = validate(&options.out, &ProgressBar::hidden());
    assert!(report.failed_codes().is_empty(), "{}", report.to_text());
    let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
    eprintln!("nd slice: {}", pictures.message);

    // Two unaugmented pictures of one route far apart, exchanged, still fail.
    let train = uavnav::dataset::tables::read_frame_records(&options.out.join(frames_file(Split::Train))).unwrap();
    let plain: Vec<usize> = (0..train.len()).filter(|&i| train[i].augmentation.as_str() == "none").collect();
    let route = train[plain[0]].route_id;
    let of_route: Vec<usize> = plain.iter().copied().filter(|&i| train[i].route_id == route).collect();
    let (a, b) = (of_route[5], of_route[of_route.len() - 5]);
    swap_pictures(&options.out, Split::Train, a, b);
    let report = validate(&options.out, &ProgressBar::hidden());
    assert_eq!(report.failed_codes(), vec!["V011"], "{}", report.to_text());
    let pictures = report.checks.iter().find(|c| c.code == "V011").unwrap();
    assert_eq!(pictures.offender_count, 2, "{:?}", pictures.offenders);
}
