//! `manifest.json`: what a dataset is made of and from. Written last, after every table, with
//! the sha256, size and row count of each file, so `validate` can prove a copy intact.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::split::SplitRule;
use super::DatasetError;
use crate::geo::{Affine, MapBounds};
use crate::route::{Preset, Range};

/// The dataset manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub schema_version: String,
    pub tool: ToolInfo,
    pub source_map: SourceMap,
    pub preset: Preset,
    pub seed: u64,
    pub split: SplitRule,
    pub image: ImageInfo,
    /// Plausible distance between consecutive frames of a route.
    pub spacing_m: Range,
    /// Augmentation tags this dataset may use.
    pub augmentations: Vec<String>,
    pub counts: Counts,
    /// Every file of the dataset but the manifest, by name.
    pub files: BTreeMap<String, FileEntry>,
    /// Flights ingested into the dataset, with their source files.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ingested: Vec<super::provenance::IngestedRoute>,
    /// Set in a participants' release (`uavnav release`): the dataset it was made from and
    /// what it withholds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub release_of: Option<super::release::ReleaseOf>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolInfo {
    pub name: String,
    pub version: String,
}

impl ToolInfo {
    pub fn current() -> ToolInfo {
        ToolInfo { name: env!("CARGO_PKG_NAME").to_string(), version: env!("CARGO_PKG_VERSION").to_string() }
    }
}

/// The orthophoto a dataset was rendered from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceMap {
    /// The map's absolute path when the dataset was built (older datasets: as given). When it
    /// is gone, readers look for a file of the same sha256 in the data folders' `maps/`.
    pub path: String,
    pub sha256: String,
    pub bytes: u64,
    pub crs_name: String,
    pub crs_code: Option<String>,
    pub width_px: usize,
    pub height_px: usize,
    pub metres_per_pixel: f64,
    /// Pixel `(col, row)` -> map metres.
    pub map_from_pixel: Affine,
    pub bounds: MapBounds,
    /// The map's licence (`--map-licence`, or known by its sha256), for the dataset card.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub licence: Option<String>,
    /// The georeference the map was read with in place of its own (a table of map corners
    /// beside a satellite image that carries none): every reader opens the map with it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub given_georef: Option<crate::geo::GivenGeoref>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInfo {
    pub width_px: u32,
    pub height_px: u32,
    pub format: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counts {
    pub routes: u64,
    pub frames: u64,
    pub classes: u64,
    pub train_frames: u64,
    pub test_frames: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    pub sha256: String,
    pub bytes: u64,
    /// Rows, for Parquet tables.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rows: Option<u64>,
}

impl SourceMap {
    /// The map file: the recorded path if it is there, else a file of the same sha256 and
    /// size in a data folder's `maps/`; `None` when neither exists.
    pub fn locate(&self) -> Option<std::path::PathBuf> {
        let recorded = std::path::PathBuf::from(&self.path);
        if recorded.exists() {
            return Some(recorded);
        }
        find_by_sha256("maps", &self.sha256, Some(self.bytes))
    }

    /// The manifest entry of an opened map, as given by `path`, with its checksum and size.
    pub fn describe(path: &Path, map: &crate::geo::Orthophoto, sha256: String, bytes: u64) -> SourceMap {
        let absolute = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        SourceMap {
            licence: super::card::known_licence(&sha256),
            path: absolute.display().to_string(),
            sha256,
            bytes,
            crs_name: map.georef.crs_name.clone(),
            crs_code: map.georef.crs_code.clone(),
            width_px: map.width_px(),
            height_px: map.height_px(),
            metres_per_pixel: map.georef.metres_per_pixel(),
            map_from_pixel: map.georef.map_from_pixel,
            bounds: map.georef.bounds(),
            given_georef: map.given.clone(),
        }
    }

    /// How to open the map as the dataset read it: with its given georeference if it had one,
    /// else with `crs_override` (a CLI's `--crs`) over the file's own CRS.
    pub fn open_options(&self, crs_override: Option<String>) -> crate::geo::OpenOptions {
        crate::geo::OpenOptions { crs_override, given: self.given_georef.clone() }
    }
}

/// A file with this sha256 (and size, when known) directly under `sub` of a data folder
/// ([`crate::datadir`]), for a map or weights that moved since they were recorded.
pub fn find_by_sha256(sub: &str, sha256: &str, bytes: Option<u64>) -> Option<std::path::PathBuf> {
    crate::datadir::files_of_size(sub, bytes)
        .into_iter()
        .find(|p| sha256_file(p).is_ok_and(|(found, _)| found == sha256))
}

impl Manifest {
    /// Reads and parses `manifest.json` of a dataset directory.
    ///
    /// # Errors
    /// Missing, unreadable or malformed manifest.
    pub fn read(dataset: &Path) -> Result<Manifest, DatasetError> {
        let path = dataset.join(super::MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(DatasetError::io(&path))?;
        serde_json::from_str(&text)
            .map_err(|e| DatasetError::Invalid { path, reason: format!("malformed manifest: {e}") })
    }

    /// Writes the manifest into a dataset directory, and the dataset card derived from it.
    ///
    /// # Errors
    /// I/O failure.
    pub fn write(&self, dataset: &Path) -> Result<(), DatasetError> {
        let path = dataset.join(super::MANIFEST_FILE);
        let mut text = serde_json::to_string_pretty(self)
            .map_err(|e| DatasetError::Invalid { path: path.clone(), reason: e.to_string() })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(DatasetError::io(&path))?;
        super::card::write(dataset, self)
    }
}

/// Lower-case hex sha256 of a file, streamed.
///
/// # Errors
/// I/O failure.
pub fn sha256_file(path: &Path) -> Result<(String, u64), DatasetError> {
    let mut file = std::fs::File::open(path).map_err(DatasetError::io(path))?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = file.read(&mut buffer).map_err(DatasetError::io(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
        total += n as u64;
    }
    Ok((hex(&hasher.finalize()), total))
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A writer that hashes what passes through it, so a table's sha256 costs no second read.
pub struct HashingWriter<W> {
    inner: W,
    hasher: Sha256,
    bytes: u64,
}

impl<W: std::io::Write> HashingWriter<W> {
    pub fn new(inner: W) -> HashingWriter<W> {
        HashingWriter { inner, hasher: Sha256::new(), bytes: 0 }
    }

    /// The inner writer, the hex sha256 and the byte count of everything written.
    pub fn finish(self) -> (W, String, u64) {
        (self.inner, hex(&self.hasher.finalize()), self.bytes)
    }
}

impl<W: std::io::Write> std::io::Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}
