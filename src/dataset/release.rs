//! The participants' copy of a dataset: its train split and classes only. A challenge host
//! keeps the full dataset and flies its test routes; participants train on the release. The
//! release has no test frame, no test route and no record of their geometry (the routes
//! table, the frames table and the manifest's ingest provenance hold train routes only), and
//! its manifest and card say what it is a release of.
//!
//! The classes table is kept as built (the models predict its classes), with each class's
//! frame count recounted over the released frames. A class is a mean of frame positions
//! over both splits, so its centroid is the one trace of test positions a release keeps, the
//! same one a model trained on the full dataset carries.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use arrow_array::BooleanArray;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};

use super::manifest::{sha256_file, Manifest};
use super::staging::{file_entries_with, Staging};
use super::{tables, DatasetError, Split, CLASSES_FILE, MANIFEST_FILE, ROUTES_FILE};

/// What a release's manifest says it is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReleaseOf {
    /// sha256 of the full dataset's `manifest.json`: names the exact dataset released.
    pub manifest_sha256: String,
    /// The splits the release holds (`train`).
    pub splits: Vec<String>,
    /// What was left out.
    pub withheld_routes: u64,
    pub withheld_frames: u64,
}

/// What `release_dataset` wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReleaseSummary {
    pub routes: usize,
    pub frames: u64,
    pub withheld_routes: u64,
    pub withheld_frames: u64,
    pub bytes: u64,
}

fn invalid(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Invalid { path: path.to_path_buf(), reason: reason.into() }
}

/// Writes the release of `dataset` to `out` through a staging directory: nothing at `out`
/// until it is complete, and an existing `out` replaced only with `overwrite`.
///
/// # Errors
/// A dataset whose tables do not match its manifest (checked before anything is copied), a
/// release of a release, a dataset without train routes, `out` inside or equal to the dataset,
/// I/O and Parquet failures.
pub fn release_dataset(
    dataset: &Path,
    out: &Path,
    overwrite: bool,
    progress: &ProgressBar,
) -> Result<ReleaseSummary, DatasetError> {
    let manifest = Manifest::read(dataset)?;
    if manifest.release_of.is_some() {
        return Err(invalid(dataset, "is already a release (its manifest has release_of); release the full dataset"));
    }
    let (source_abs, out_abs) = (
        std::fs::canonicalize(dataset).map_err(DatasetError::io(dataset))?,
        std::path::absolute(out).map_err(DatasetError::io(out))?,
    );
    if out_abs.starts_with(&source_abs) {
        return Err(invalid(out, "the release must be written outside the dataset it is made from"));
    }
    // Copy only what the manifest vouches for.
    let parts = super::frame_parts(dataset)?;
    let mut vouched: Vec<std::path::PathBuf> = parts.clone();
    vouched.extend([dataset.join(ROUTES_FILE), dataset.join(CLASSES_FILE)]);
    for path in vouched {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let expected = manifest.files.get(&name).ok_or_else(|| invalid(&path, "the manifest does not list it"))?;
        let (sha256, bytes) = sha256_file(&path)?;
        if sha256 != expected.sha256 || bytes != expected.bytes {
            return Err(invalid(
                &path,
                format!(
                    "sha256 {sha256} ({bytes} bytes), the manifest records {}: it changed after the build",
                    expected.sha256
                ),
            ));
        }
    }
    let routes = tables::read_routes(&dataset.join(ROUTES_FILE))?;
    let kept: BTreeSet<i32> = routes.iter().filter(|r| r.split == Split::Train).map(|r| r.route_id).collect();
    if kept.is_empty() {
        return Err(invalid(dataset, "has no train route to release"));
    }
    let withheld_routes = (routes.len() - kept.len()) as u64;

    let staging = Staging::create(out)?;
    let released_routes: Vec<_> = routes.into_iter().filter(|r| kept.contains(&r.route_id)).collect();
    tables::write_routes(&staging.path().join(ROUTES_FILE), &released_routes)?;

    let mut writers = tables::SplitWriters::new(staging.path());
    let (mut frames, mut withheld_frames) = (0u64, 0u64);
    let mut class_counts: BTreeMap<i32, i64> = BTreeMap::new();
    progress.set_length(manifest.counts.frames);
    for item in tables::frame_batches(&parts, None) {
        let (frames_in, batch) = item?;
        let columns = tables::Columns::new(frames_in, &batch);
        let (route_ids, splits, class_ids) =
            (columns.i32("route_id")?, columns.str("split")?, columns.i32("class_id")?);
        let mut keep = Vec::with_capacity(batch.num_rows());
        for row in 0..batch.num_rows() {
            let route = route_ids.value(row);
            let train = kept.contains(&route);
            if train != (splits.value(row) == Split::Train.as_str()) {
                return Err(invalid(
                    frames_in,
                    format!("row of route {route} has split {}, its route does not", splits.value(row)),
                ));
            }
            if train {
                *class_counts.entry(class_ids.value(row)).or_default() += 1;
                frames += 1;
            } else {
                withheld_frames += 1;
            }
            keep.push(train);
        }
        let filtered = arrow_select::filter::filter_record_batch(&batch, &BooleanArray::from(keep))
            .map_err(|e| DatasetError::Parquet { path: frames_in.to_path_buf(), reason: e.to_string() })?;
        if filtered.num_rows() > 0 {
            writers.write(&filtered, &vec![Split::Train; filtered.num_rows()])?;
        }
        progress.inc(batch.num_rows() as u64);
    }
    let known = writers.close()?;

    let mut classes = tables::read_classes(&dataset.join(CLASSES_FILE))?;
    for class in &mut classes {
        class.frame_count = class_counts.get(&class.class_id).copied().unwrap_or(0);
    }
    tables::write_classes(&staging.path().join(CLASSES_FILE), &classes)?;

    let (source_manifest_sha256, _) = sha256_file(&dataset.join(MANIFEST_FILE))?;
    let mut released = manifest.clone();
    released.release_of = Some(ReleaseOf {
        manifest_sha256: source_manifest_sha256,
        splits: vec![Split::Train.as_str().to_string()],
        withheld_routes,
        withheld_frames,
    });
    released.ingested.retain(|i| kept.contains(&i.route_id));
    released.counts.routes = kept.len() as u64;
    released.counts.frames = frames;
    released.counts.train_frames = frames;
    released.counts.test_frames = 0;
    released.schema_version = super::schema::SCHEMA_VERSION.to_string();
    released.files = file_entries_with(staging.path(), &known)?;
    released.write(staging.path())?;
    let bytes = released.files.values().map(|f| f.bytes).sum();
    staging.commit(out, overwrite)?;
    Ok(ReleaseSummary { routes: kept.len(), frames, withheld_routes, withheld_frames, bytes })
}
