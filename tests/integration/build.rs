//! Building datasets: contents, determinism, schemas, and refusing bad output paths.

use std::path::{Path, PathBuf};

use indicatif::ProgressBar;
use tempfile::tempdir;
use uavnav::dataset::schema::{differences, Table};
use uavnav::dataset::{
    build_dataset, build_shard, frames_file, merge_shards, tables, DatasetError, Split, CLASSES_FILE, ROUTES_FILE,
};

use crate::{build_tiny, hashes, tiny_options};

#[test]
fn tiny_build_has_the_preset_geometry() {
    let dir = tempdir().unwrap();
    let (out, summary) = build_tiny(dir.path(), "d");
    assert_eq!(summary.routes, 8);
    assert_eq!(summary.classes, 12);
    let frames = tables::read_frame_records_in(&out).unwrap();
    let routes = tables::read_routes(&out.join(ROUTES_FILE)).unwrap();
    assert_eq!(frames.len() as u64, summary.frames);
    // One frames file per split, each holding its split's frames in frame-id order.
    for split in Split::ALL {
        let part = tables::read_frame_records(&out.join(frames_file(split))).unwrap();
        let expected: Vec<_> = frames.iter().filter(|f| f.split == split).cloned().collect();
        assert_eq!(part, expected, "{}", split.as_str());
    }
    // Shared pair: every route joins the same start and end, about 900 m apart.
    for r in &routes {
        assert_eq!(r.start, routes[0].start);
        assert_eq!(r.end, routes[0].end);
        assert!((r.start.distance_to(r.end) - 900.0).abs() < 1e-6);
        assert!(r.length_m >= 850.0);
        assert!((60.0..=80.0).contains(&r.altitude_m) && (5.0..=15.0).contains(&r.speed_mps));
    }
    // Paper rule: base routes 0 and 5 are test.
    let test: Vec<i32> = routes.iter().filter(|r| r.split == Split::Test).map(|r| r.route_id).collect();
    assert_eq!(test, vec![0, 5]);
    // Consecutive frames 15-45 m apart; no fill pixels; every class used.
    for pair in frames.windows(2).filter(|w| w[0].route_id == w[1].route_id) {
        let gap = pair[0].position.distance_to(pair[1].position);
        assert!((14.0..=45.0 + 1e-9).contains(&gap), "gap {gap}");
    }
    assert!(frames.iter().all(|f| f.outside_pixels == 0));
    let classes = tables::read_classes(&out.join(CLASSES_FILE)).unwrap();
    assert!(classes.iter().all(|c| c.frame_count > 0));
    assert_eq!(classes.iter().map(|c| c.frame_count).sum::<i64>(), frames.len() as i64);
    // Lat/lon of College Park, Maryland.
    assert!(frames
        .iter()
        .all(|f| (38.9..39.1).contains(&f.lat_lon.lat_deg) && (-77.1..-76.9).contains(&f.lat_lon.lon_deg)));
}

#[test]
fn writer_matches_the_published_schemas() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    for table in Table::ALL {
        let published = table.published().unwrap();
        assert_eq!(published.table, table.name());
        let files = table.files(&out).unwrap();
        assert_eq!(files.len(), if table == Table::Frames { 2 } else { 1 });
        for file in files {
            let actual = tables::file_schema(&file).unwrap();
            assert_eq!(differences(&published, &actual), Vec::<String>::new(), "{}", file.display());
        }
    }
}

#[test]
fn schema_differences_are_reported() {
    let published = Table::Classes.published().unwrap();
    let mut schema = (*tables::classes_schema()).clone();
    let mut fields: Vec<_> = schema.fields().iter().map(|f| (**f).clone()).collect();
    fields[1] = arrow_schema::Field::new("x_m", arrow_schema::DataType::Float32, false);
    fields.pop();
    schema = arrow_schema::Schema::new(fields);
    let found = differences(&published, &schema);
    assert!(found.iter().any(|d| d.contains("`x_m` has type float32")), "{found:?}");
    assert!(found.iter().any(|d| d.contains("missing field `frame_count`")), "{found:?}");
}

#[test]
fn same_seed_gives_identical_files_at_one_and_two_threads() {
    let dir = tempdir().unwrap();
    let mut one = tiny_options(&dir.path().join("one"));
    one.threads = Some(1);
    let mut two = tiny_options(&dir.path().join("two"));
    two.threads = Some(2);
    build_dataset(&one, &ProgressBar::hidden()).unwrap();
    build_dataset(&two, &ProgressBar::hidden()).unwrap();
    assert_eq!(hashes(&dir.path().join("one")), hashes(&dir.path().join("two")));
    let mut other_seed = tiny_options(&dir.path().join("three"));
    other_seed.seed = 8;
    build_dataset(&other_seed, &ProgressBar::hidden()).unwrap();
    assert_ne!(hashes(&dir.path().join("one")), hashes(&dir.path().join("three")));
}

#[test]
fn existing_output_is_refused_without_overwrite_and_kept_on_failure() {
    let dir = tempdir().unwrap();
    let (out, _) = build_tiny(dir.path(), "d");
    let before = hashes(&out);
    let err = build_dataset(&tiny_options(&out), &ProgressBar::hidden()).unwrap_err();
    assert!(matches!(err, DatasetError::OutputExists { .. }), "{err}");
    assert!(err.to_string().contains("--overwrite"));

    // A failing rebuild with --overwrite leaves the old dataset untouched.
    let mut failing = tiny_options(&out);
    failing.overwrite = true;
    failing.preset.pair_distance_m = 5000.0;
    let err = build_dataset(&failing, &ProgressBar::hidden()).unwrap_err();
    assert!(err.to_string().contains("too small"), "{err}");
    assert_eq!(hashes(&out), before);

    let mut ok = tiny_options(&out);
    ok.overwrite = true;
    ok.seed = 99;
    build_dataset(&ok, &ProgressBar::hidden()).unwrap();
    assert_ne!(hashes(&out), before);
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("d")], "no staging directories left behind");
}

#[test]
fn map_too_small_for_the_preset_leaves_no_output() {
    let dir = tempdir().unwrap();
    let mut options = tiny_options(&dir.path().join("d"));
    options.preset = uavnav::route::Preset::default_map();
    let err = build_dataset(&options, &ProgressBar::hidden()).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("too small for preset `default`"), "{text}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn stale_staging_directory_of_a_dead_build_is_cleared() {
    let dir = tempdir().unwrap();
    // A build killed mid-way leaves .NAME.partial-PID; pid 4000000 cannot be alive.
    let stale = dir.path().join(".d.partial-4000000");
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join(frames_file(Split::Train)), b"half a table").unwrap();
    build_tiny(dir.path(), "d");
    assert!(!stale.exists());
}

#[test]
fn augmented_half_carries_all_five_tags_and_validates() {
    let dir = tempdir().unwrap();
    let mut options = tiny_options(&dir.path().join("d"));
    options.preset.augmented_copies = 1;
    let summary = build_dataset(&options, &ProgressBar::hidden()).unwrap();
    assert_eq!(summary.routes, 16);
    let frames = tables::read_frame_records_in(&options.out).unwrap();
    let routes = tables::read_routes(&options.out.join(ROUTES_FILE)).unwrap();
    let mut tags: Vec<&str> = routes.iter().map(|r| r.augmentation.as_str()).collect();
    tags.sort();
    tags.dedup();
    assert_eq!(tags, ["bright", "cutout", "fog", "none", "rain", "snow"]);
    // A copy flies its base route's frames with the same labels and split, other pixels.
    for copy in &routes[8..] {
        let base = &routes[copy.base_route_id as usize];
        assert_eq!((copy.split, copy.frame_count, &copy.plan), (base.split, base.frame_count, &base.plan));
        let a = &frames[base.first_frame_id as usize];
        let b = &frames[copy.first_frame_id as usize];
        assert_eq!((a.position, a.class_id, a.angle_deg), (b.position, b.class_id, b.angle_deg));
        assert_eq!(b.augmentation, copy.augmentation);
    }
    let report = uavnav::validate::validate(&options.out, &ProgressBar::hidden());
    assert!(report.passed, "{}", report.to_text());
}

#[test]
fn a_build_in_shards_merges_to_the_one_machine_build_byte_for_byte() {
    let dir = tempdir().unwrap();
    let (single, summary) = build_tiny(dir.path(), "single");
    // Three shards of two row groups: the last part holds no frame, and merges all the same.
    let part = |i: u32, options: &uavnav::dataset::BuildOptions| {
        let mut options = options.clone();
        options.out = dir.path().join(format!("part-{i}"));
        options.threads = Some(1 + i as usize % 2);
        build_shard(&options, i, 3, &ProgressBar::hidden()).unwrap();
        options.out
    };
    let options = tiny_options(&dir.path().join("unused"));
    let parts: Vec<PathBuf> = [2, 0, 1].into_iter().map(|i| part(i, &options)).collect();
    let frames: u64 = parts
        .iter()
        .map(|p| {
            let text = std::fs::read_to_string(p.join("part.json")).unwrap();
            serde_json::from_str::<serde_json::Value>(&text).unwrap()["frames"].as_u64().unwrap()
        })
        .sum();
    assert_eq!(frames, summary.frames);
    let merged = dir.path().join("merged");
    let merge = |parts: &[PathBuf], out: &Path| merge_shards(parts, out, false, &ProgressBar::hidden());
    let merged_summary = merge(&parts, &merged).unwrap();
    assert_eq!(merged_summary.frames, summary.frames);
    assert_eq!(hashes(&merged), hashes(&single), "the merged dataset is the one-machine build, byte for byte");

    // Refused, naming the part, and nothing written: a missing shard, one given twice, a part
    // of another build, an output that exists.
    let refused = |parts: &[PathBuf], needle: &str| {
        let out = dir.path().join("refused");
        let err = merge(parts, &out).err().unwrap().to_string();
        assert!(err.contains(needle), "{err}");
        assert!(!out.exists(), "{needle}: nothing written");
    };
    refused(&parts[..2], "no part of shard 1/3");
    refused(&[parts.clone(), vec![parts[1].clone()]].concat(), "given twice");
    let mut other = tiny_options(&dir.path().join("other"));
    other.seed = 8;
    build_shard(&other, 1, 3, &ProgressBar::hidden()).unwrap();
    refused(&[parts[0].clone(), parts[1].clone(), other.out.clone()], "`seed` differs");
    refused(&[parts[0].clone(), single.clone()], "not a shard's part");
    let err = merge(&parts, &merged).err().unwrap().to_string();
    assert!(err.contains("exists"), "{err}");
    // A truncated part is refused too.
    let frames_file = parts[1].join("frames.parquet");
    let bytes = std::fs::read(&frames_file).unwrap();
    std::fs::write(&frames_file, &bytes[..bytes.len() / 2]).unwrap();
    refused(&parts, "frames.parquet");
    // A shard index beyond the count is refused before any work.
    let err = build_shard(&tiny_options(&dir.path().join("x")), 3, 3, &ProgressBar::hidden()).err().unwrap();
    assert!(err.to_string().contains("shard 3/3"), "{err}");
}
