//! Integration tests: one binary, helpers here, one module per area.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod backbone;
mod bench;
mod browser;
mod build;
mod check;
mod cli;
mod cluster;
mod datadir;
mod docs;
mod env;
mod flight_map;
mod geo_inputs;
mod ingest;
mod layers;
mod map_windows;
mod offline;
mod onnx;
mod photos;
mod release;
mod report_page;
mod sandbox;
mod scores;
mod serve;
mod slurm;
mod split;
mod train;
mod validate;
mod video;
mod visloc;

use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use indicatif::ProgressBar;
use uavnav::dataset::manifest::Manifest;
use uavnav::dataset::{build_dataset, frames_file, tables, BuildOptions, BuildSummary, Split, SplitRule};
use uavnav::route::Preset;

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

pub fn tiny_preset() -> Preset {
    Preset::from_file(&fixture("tiny_preset.json")).unwrap()
}

pub fn tiny_options(out: &Path) -> BuildOptions {
    BuildOptions {
        map: fixture("dc_crop_320.tif"),
        out: out.to_path_buf(),
        preset: tiny_preset(),
        seed: 7,
        split: SplitRule::Paper,
        overwrite: false,
        crs_override: None,
        threads: Some(2),
        map_licence: None,
    }
}

/// Builds the tiny dataset into `dir/name`.
pub fn build_tiny(dir: &Path, name: &str) -> (PathBuf, BuildSummary) {
    let out = dir.join(name);
    let summary = build_dataset(&tiny_options(&out), &ProgressBar::hidden()).unwrap();
    (out, summary)
}

/// Rewrites one split's frames file of a dataset through `edit`, then updates the manifest
/// (and so the card) so that only the check aimed at sees the damage.
pub fn edit_frames(dataset: &Path, split: Split, edit: impl Fn(Vec<RecordBatch>) -> Vec<RecordBatch>) {
    let name = frames_file(split);
    let path = dataset.join(&name);
    let batches: Vec<RecordBatch> = tables::open_reader(&path, None).unwrap().map(|b| b.unwrap()).collect();
    let edited = edit(batches);
    let scratch = dataset.join(format!("{name}.new"));
    let mut writer = tables::TableWriter::create(&scratch, tables::frames_schema()).unwrap();
    for b in &edited {
        writer.write(b).unwrap();
    }
    let entry = writer.close().unwrap();
    std::fs::rename(&scratch, &path).unwrap();
    let mut manifest = Manifest::read(dataset).unwrap();
    let rows = entry.rows.unwrap();
    match split {
        Split::Train => manifest.counts.train_frames = rows,
        Split::Test => manifest.counts.test_frames = rows,
    }
    manifest.counts.frames = manifest.counts.train_frames + manifest.counts.test_frames;
    manifest.files.insert(name, entry);
    manifest.write(dataset).unwrap();
}

/// sha256 of every file of a directory, by name.
pub fn hashes(dir: &Path) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            (name, uavnav::dataset::manifest::sha256_file(&p).unwrap().0)
        })
        .collect();
    out.sort();
    out
}
