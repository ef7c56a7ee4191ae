//! The UAV_AR368-style route dataset: frame and route records, position classes, labels,
//! splits, the Parquet tables with their versioned schemas, the manifest, and the builder.

pub mod build;
pub mod card;
pub mod classes;
pub mod labels;
pub mod manifest;
pub mod preview;
pub mod provenance;
pub mod release;
pub mod schema;
pub mod split;
pub mod staging;
pub mod tables;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::augment::Augmentation;
use crate::geo::{LatLon, MapPoint};

pub use build::{build_dataset, build_shard, merge_shards, BuildOptions, BuildSummary};
pub use release::{release_dataset, ReleaseSummary};
pub use split::{resplit_dataset, SplitRule};

/// File names inside a dataset directory. The frames table is one file per split
/// ([`frames_file`]), so that a dataset card can map each split to its own data files.
pub const ROUTES_FILE: &str = "routes.parquet";
pub const CLASSES_FILE: &str = "classes.parquet";
pub const MANIFEST_FILE: &str = "manifest.json";
pub const PREVIEW_FILE: &str = "routes.png";
/// The dataset card (Hugging Face `README.md` with a YAML header), derived from the manifest.
pub const CARD_FILE: &str = "README.md";
/// The single frames table of schema 1.0.0 datasets, both splits in one file. Still read;
/// never written (`uavnav split` rewrites such a dataset in the current layout).
pub const LEGACY_FRAMES_FILE: &str = "frames.parquet";

/// The frames table file of one split.
pub fn frames_file(split: Split) -> String {
    format!("frames-{}.parquet", split.as_str())
}

/// Errors of building, reading or rewriting a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Geo(#[from] crate::geo::GeoError),
    #[error(transparent)]
    Route(#[from] crate::route::RouteError),
    #[error("{path}: output exists; pass --overwrite to replace it")]
    OutputExists { path: PathBuf },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: Parquet: {reason}")]
    Parquet { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("route {route_id} frame {frame_index}: {source}")]
    Render { route_id: i32, frame_index: i32, source: crate::camera::RenderError },
    #[error("frame {frame_id}: augmentation: {source}")]
    Augment { frame_id: i64, source: crate::augment::AugmentError },
    #[error("frame {frame_id}: PNG encoding failed: {reason}")]
    Encode { frame_id: i64, reason: String },
    #[error("{points} frame positions cannot make {classes} classes: {reason}")]
    Classes { points: usize, classes: usize, reason: String },
    #[error("split rule: {0}")]
    SplitRule(String),
}

/// The frames table files of a dataset directory, train before test: those its manifest lists
/// (a split without frames has none), or the one file of a 1.0.0 dataset. Readers that need
/// frame-id order merge them ([`tables::read_frame_records_in`] does).
///
/// # Errors
/// An unreadable manifest, or a listed file that is missing.
pub fn frame_parts(dir: &std::path::Path) -> Result<Vec<PathBuf>, DatasetError> {
    let legacy = dir.join(LEGACY_FRAMES_FILE);
    if legacy.is_file() {
        return Ok(vec![legacy]);
    }
    let manifest = manifest::Manifest::read(dir)?;
    let parts: Vec<PathBuf> = Split::ALL
        .iter()
        .map(|s| frames_file(*s))
        .filter(|name| manifest.files.contains_key(name))
        .map(|name| dir.join(name))
        .collect();
    if parts.is_empty() {
        return Err(DatasetError::Invalid {
            path: dir.join(MANIFEST_FILE),
            reason: format!("lists no frames table ({} or {})", frames_file(Split::Train), frames_file(Split::Test)),
        });
    }
    if let Some(missing) = parts.iter().find(|p| !p.is_file()) {
        return Err(DatasetError::Invalid {
            path: missing.clone(),
            reason: "file not found (the manifest lists it)".into(),
        });
    }
    Ok(parts)
}

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> DatasetError {
        let path = path.into();
        move |source| DatasetError::Io { path, source }
    }
}

/// Which half of the data a route belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub const ALL: [Split; 2] = [Split::Train, Split::Test];

    pub fn as_str(&self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }

    pub fn parse(text: &str) -> Option<Split> {
        match text {
            "train" => Some(Split::Train),
            "test" => Some(Split::Test),
            _ => None,
        }
    }

    /// The split a benchmark flies when none is named (a serde default: files written before
    /// `bench --routes` existed are all of it).
    pub fn test() -> Split {
        Split::Test
    }

    /// Whether this is the test split (which a results file leaves unsaid, as it did before).
    pub fn is_test(&self) -> bool {
        *self == Split::Test
    }
}

/// Where a route's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// Rendered from the orthophoto along a planned route.
    Rendered,
    /// Real camera frames of a flight log.
    Flight,
}

impl Source {
    pub fn as_str(&self) -> &'static str {
        match self {
            Source::Rendered => "rendered",
            Source::Flight => "flight",
        }
    }

    pub fn parse(text: &str) -> Option<Source> {
        match text {
            "rendered" => Some(Source::Rendered),
            "flight" => Some(Source::Flight),
            _ => None,
        }
    }
}

/// One row of the frames table without its image.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub frame_id: i64,
    pub route_id: i32,
    pub frame_index: i32,
    pub split: Split,
    pub source: Source,
    pub augmentation: Augmentation,
    pub position: MapPoint,
    pub lat_lon: LatLon,
    pub altitude_m: f64,
    pub heading_deg: f64,
    pub speed_mps: f64,
    pub class_id: i32,
    pub next_class_id: i32,
    pub angle_sin: f64,
    pub angle_cos: f64,
    pub angle_deg: f64,
    pub dx_next_m: f64,
    pub dy_next_m: f64,
    pub outside_pixels: i32,
}

impl FrameRecord {
    /// The image's path inside the dataset's virtual image folder.
    pub fn image_path(&self) -> String {
        format!("images/r{:05}_f{:05}.png", self.route_id, self.frame_index)
    }
}

/// One row of the routes table.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteRecord {
    pub route_id: i32,
    pub base_route_id: i32,
    pub split: Split,
    pub source: Source,
    pub augmentation: Augmentation,
    pub mode: String,
    pub start: MapPoint,
    pub end: MapPoint,
    pub altitude_m: f64,
    pub speed_mps: f64,
    pub capture_interval_s: f64,
    pub length_m: f64,
    pub frame_count: i32,
    pub first_frame_id: i64,
    pub plan: Vec<MapPoint>,
    pub source_files: Vec<String>,
    pub source_sha256: Vec<String>,
}

/// One row of the classes table.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassRecord {
    pub class_id: i32,
    pub centroid: MapPoint,
    pub lat_lon: LatLon,
    pub frame_count: i64,
}
