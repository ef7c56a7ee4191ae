//! Backbone features of a dataset's frames, computed once per image and cached on disk under
//! the sha256 of the image's PNG bytes (`CACHE/ab/abcdef....f32`), so a frozen backbone costs
//! one pass per distinct image however many epochs, models or datasets use it. A cache holds
//! one backbone's features: `CACHE/backbone.sha256` names its weights, and a cache of other
//! weights is refused rather than read.

use std::path::{Path, PathBuf};

use indicatif::ProgressBar;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::dataset::{tables, FrameRecord};
use crate::models::backbone::Frozen;

/// Errors of computing or reading features.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error("{path}: {reason}")]
    Cache { path: PathBuf, reason: String },
    #[error("frame {frame_id}: {reason}")]
    Frame { frame_id: i64, reason: String },
}

/// A content-addressed store of feature vectors.
pub struct FeatureCache {
    dir: PathBuf,
    width: usize,
}

/// The file of a cache that names the weights its features came from.
pub const CACHE_OWNER_FILE: &str = "backbone.sha256";

impl FeatureCache {
    /// Opens (or starts) the cache of the backbone whose weights have sha256 `weights_sha256`
    /// and whose features are `width` values long.
    ///
    /// # Errors
    /// A cache that holds another backbone's features; an unwritable directory.
    pub fn open(dir: &Path, width: usize, weights_sha256: &str) -> Result<FeatureCache, FeatureError> {
        let owner = dir.join(CACHE_OWNER_FILE);
        let fail = |e: std::io::Error| FeatureError::Cache { path: owner.clone(), reason: e.to_string() };
        match std::fs::read_to_string(&owner) {
            Ok(text) if text.trim() == weights_sha256 => {}
            Ok(text) => {
                return Err(FeatureError::Cache {
                    path: dir.to_path_buf(),
                    reason: format!(
                    "holds the features of backbone weights {}, not of these ({weights_sha256}); pass another --cache",
                    text.trim()
                ),
                })
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::create_dir_all(dir).map_err(fail)?;
                let partial = owner.with_extension(format!("partial-{}", std::process::id()));
                std::fs::write(&partial, format!("{weights_sha256}\n")).map_err(fail)?;
                std::fs::rename(&partial, &owner).map_err(fail)?;
            }
            Err(e) => return Err(fail(e)),
        }
        Ok(FeatureCache { dir: dir.to_path_buf(), width })
    }

    /// The cache's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, key: &str) -> PathBuf {
        self.dir.join(&key[..2]).join(format!("{key}.f32"))
    }

    fn read(&self, key: &str) -> Option<Vec<f32>> {
        let bytes = std::fs::read(self.path(key)).ok()?;
        (bytes.len() == self.width * 4)
            .then(|| bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    fn write(&self, key: &str, features: &[f32]) -> Result<(), FeatureError> {
        let path = self.path(key);
        let fail = |e: std::io::Error| FeatureError::Cache { path: path.clone(), reason: e.to_string() };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(fail)?;
        }
        let bytes: Vec<u8> = features.iter().flat_map(|v| v.to_le_bytes()).collect();
        let partial = path.with_extension(format!("partial-{}-{:?}", std::process::id(), std::thread::current().id()));
        std::fs::write(&partial, bytes).map_err(fail)?;
        std::fs::rename(&partial, &path).map_err(fail)
    }

    /// Whatever row `compute` makes of the inputs named by `key_parts` (their bytes, hashed
    /// together): from the cache, or computed and stored; and whether it was cached.
    ///
    /// # Errors
    /// `compute`'s; a row of another width; a cache write failure.
    pub fn row_of(
        &self,
        key_parts: &[&[u8]],
        compute: impl FnOnce() -> Result<Vec<f32>, String>,
    ) -> Result<(Vec<f32>, bool), String> {
        let mut hasher = Sha256::new();
        for part in key_parts {
            hasher.update((part.len() as u64).to_le_bytes());
            hasher.update(part);
        }
        let key: String = hasher.finalize().iter().map(|b| format!("{b:02x}")).collect();
        if let Some(row) = self.read(&key) {
            return Ok((row, true));
        }
        let row = compute()?;
        if row.len() != self.width {
            return Err(format!("a row of {} values in a cache of rows of {}", row.len(), self.width));
        }
        self.write(&key, &row).map_err(|e| e.to_string())?;
        Ok((row, false))
    }

    /// The features of an encoded image: from the cache, or computed and stored.
    ///
    /// # Errors
    /// An undecodable image; a cache write failure.
    pub fn features(&self, backbone: &Frozen, encoded: &[u8]) -> Result<(Vec<f32>, bool), String> {
        let key: String = Sha256::digest(encoded).iter().map(|b| format!("{b:02x}")).collect();
        if let Some(features) = self.read(&key) {
            return Ok((features, true));
        }
        let image = image::load_from_memory(encoded).map_err(|e| format!("undecodable image: {e}"))?.to_rgb8();
        let features = backbone.features(&image).map_err(|e| e.to_string())?;
        self.write(&key, &features).map_err(|e| e.to_string())?;
        Ok((features, false))
    }
}

/// Every frame's record and features, in frame-table order.
pub struct DatasetFeatures {
    pub records: Vec<FrameRecord>,
    /// `records.len() x width`, row-major.
    pub features: Vec<f32>,
    pub width: usize,
    pub computed: usize,
    pub cached: usize,
}

impl DatasetFeatures {
    pub fn row(&self, index: usize) -> &[f32] {
        &self.features[index * self.width..(index + 1) * self.width]
    }
}

/// Features of all frames of a dataset.
///
/// # Errors
/// An unreadable frames table or image; a cache failure.
pub fn dataset_features(
    dataset: &Path,
    backbone: &Frozen,
    cache: &FeatureCache,
    progress: &ProgressBar,
) -> Result<DatasetFeatures, FeatureError> {
    let parts = crate::dataset::frame_parts(dataset)?;
    let mut rows_total = 0;
    for part in &parts {
        rows_total += tables::row_count(part)?;
    }
    progress.set_length(rows_total);
    let mut out =
        DatasetFeatures { records: Vec::new(), features: Vec::new(), width: backbone.width(), computed: 0, cached: 0 };
    for item in tables::frame_batches(&parts, None) {
        let (path, batch) = item?;
        let records = tables::frame_records(path, &batch)?;
        let images = tables::Columns::new(path, &batch).image_bytes()?;
        let rows: Vec<Result<(Vec<f32>, bool), FeatureError>> = (0..records.len())
            .into_par_iter()
            .map(|i| {
                let result = cache
                    .features(backbone, images.value(i))
                    .map_err(|reason| FeatureError::Frame { frame_id: records[i].frame_id, reason });
                progress.inc(1);
                result
            })
            .collect();
        for row in rows {
            let (features, hit) = row?;
            out.features.extend(features);
            if hit {
                out.cached += 1;
            } else {
                out.computed += 1;
            }
        }
        out.records.extend(records);
    }
    if let Some(order) = tables::frame_id_order(&out.records) {
        out.records = order.iter().map(|&i| out.records[i].clone()).collect();
        out.features = order.iter().flat_map(|&i| out.row(i).to_vec()).collect();
    }
    Ok(out)
}

/// The features of the frames `wanted` (by frame id) of a dataset, the same as
/// [`dataset_features`] gives them, without hashing or reading the features of any other
/// frame: for callers that need a few frames (each route's end frame) of a large dataset.
///
/// # Errors
/// An unreadable frames table or image; a cache failure; a wanted frame not in the dataset.
pub fn frames_features(
    dataset: &Path,
    backbone: &Frozen,
    cache: &FeatureCache,
    wanted: &std::collections::BTreeSet<i64>,
) -> Result<std::collections::BTreeMap<i64, Vec<f32>>, FeatureError> {
    let mut found = std::collections::BTreeMap::new();
    let parts = crate::dataset::frame_parts(dataset)?;
    for item in tables::frame_batches(&parts, None) {
        let (path, batch) = item?;
        let records = tables::frame_records(path, &batch)?;
        let images = tables::Columns::new(path, &batch).image_bytes()?;
        let rows: Vec<Result<(i64, Vec<f32>), FeatureError>> = (0..records.len())
            .into_par_iter()
            .filter(|&i| wanted.contains(&records[i].frame_id))
            .map(|i| {
                let frame_id = records[i].frame_id;
                cache
                    .features(backbone, images.value(i))
                    .map(|(features, _)| (frame_id, features))
                    .map_err(|reason| FeatureError::Frame { frame_id, reason })
            })
            .collect();
        for row in rows {
            let (frame_id, features) = row?;
            found.insert(frame_id, features);
        }
    }
    if let Some(missing) = wanted.iter().find(|id| !found.contains_key(id)) {
        return Err(FeatureError::Frame { frame_id: *missing, reason: "not in the frames tables".into() });
    }
    Ok(found)
}

/// The frames of a dataset, in frame-id order, with their encoded images (for a backbone
/// trained with the navigator, which needs pixels rather than cached features) and features
/// left at zero, `width` wide.
///
/// # Errors
/// An unreadable frames table.
pub fn dataset_frames(dataset: &Path, width: usize) -> Result<(DatasetFeatures, Vec<Vec<u8>>), FeatureError> {
    let mut out = DatasetFeatures { records: Vec::new(), features: Vec::new(), width, computed: 0, cached: 0 };
    let mut encoded = Vec::new();
    let parts = crate::dataset::frame_parts(dataset)?;
    for item in tables::frame_batches(&parts, None) {
        let (path, batch) = item?;
        let records = tables::frame_records(path, &batch)?;
        let images = tables::Columns::new(path, &batch).image_bytes()?;
        encoded.extend((0..records.len()).map(|i| images.value(i).to_vec()));
        out.records.extend(records);
    }
    if let Some(order) = tables::frame_id_order(&out.records) {
        out.records = order.iter().map(|&i| out.records[i].clone()).collect();
        encoded = order.iter().map(|&i| std::mem::take(&mut encoded[i])).collect();
    }
    out.features = vec![0.0; out.records.len() * width];
    Ok((out, encoded))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cache_of_other_backbone_weights_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cache_dir = dir.path().join("cache");
        let cache = FeatureCache::open(&cache_dir, 2, "aaaa").unwrap();
        cache.write(&"ab".repeat(32), &[1.0, 2.0]).unwrap();
        let again = FeatureCache::open(&cache_dir, 2, "aaaa").unwrap();
        assert_eq!(again.read(&"ab".repeat(32)), Some(vec![1.0, 2.0]));
        let err = FeatureCache::open(&cache_dir, 2, "bbbb").err().unwrap().to_string();
        assert!(err.contains("cache") && err.contains("aaaa") && err.contains("bbbb"), "{err}");
        // A row of another width is not taken for a hit.
        let wider = FeatureCache::open(&cache_dir, 3, "aaaa").unwrap();
        assert_eq!(wider.read(&"ab".repeat(32)), None);
    }
}
