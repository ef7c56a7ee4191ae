//! Where an ingested route came from, as the manifest records it: the log's format, what
//! cleaning dropped, every source file with its sha256, and for a video the frames taken. The flight-log parsers that fill
//! these in are the `ingest` stage's.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Whether `folder` is laid out as UAV-VisLoc lays out a flight: a table named after the folder
/// (`03/03.csv`) and a `drone/` folder of photos.
pub fn is_visloc_flight(folder: &Path) -> bool {
    let Some(name) = folder.file_name().and_then(|n| n.to_str()) else { return false };
    folder.is_dir() && folder.join(format!("{name}.csv")).is_file() && folder.join("drone").is_dir()
}

/// Log formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Csv,
    Srt,
    Exif,
    /// A UAV-VisLoc flight folder (`NN/NN.csv`, `NN/drone/`).
    #[serde(rename = "visloc")]
    VisLoc,
}

impl LogFormat {
    /// From the path: a folder laid out as UAV-VisLoc lays out a flight is one, another folder
    /// is a geotagged JPEG folder, `.srt` a DJI subtitle track, anything else CSV.
    pub fn detect(path: &Path) -> LogFormat {
        if is_visloc_flight(path) {
            return LogFormat::VisLoc;
        }
        if path.is_dir() {
            return LogFormat::Exif;
        }
        match path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).as_deref() {
            Some("srt") => LogFormat::Srt,
            _ => LogFormat::Csv,
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            LogFormat::Csv => "csv",
            LogFormat::Srt => "srt",
            LogFormat::Exif => "exif",
            LogFormat::VisLoc => "visloc",
        }
    }
}

/// What the cleaning dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CleanReport {
    pub input: usize,
    /// NaN, infinite, out-of-range or (0, 0) coordinates, or no time stamp.
    pub invalid: usize,
    /// Of those, rows without a fix: written at latitude 0, longitude 0 (AirData, flight
    /// records before the GNSS locks).
    #[serde(default)]
    pub no_fix: usize,
    /// Time stamps not after the previous kept one (with a different position).
    pub non_monotonic: usize,
    /// The same time and position as the previous kept record.
    pub duplicates: usize,
    /// Faster than `max_speed_mps` from the previous kept record.
    pub jumps: usize,
    pub kept: usize,
}

/// A flight's source files, as the manifest records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestedRoute {
    pub route_id: i32,
    pub format: LogFormat,
    pub log: String,
    pub log_sha256: String,
    pub frames_dir: String,
    pub frames: usize,
    /// Every source file (the log, then each frame) with its sha256, as in the routes table.
    pub sources: Vec<SourceFile>,
    pub cleaning: CleanReport,
    /// For a flight ingested from its video: the video, what its track held, and the time of
    /// every frame taken.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video: Option<VideoReport>,
    /// The lens the frames were sized by (routes ingested before lenses were read have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lens: Option<LensUsed>,
}

/// A track block taken, and its video frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TakenFrame {
    /// The block's `FrameCnt` (1-based); the video frame is `frame_count - 1`.
    pub frame_count: u64,
    /// The frame's presentation time in the video, seconds.
    pub video_time_s: f64,
    /// The block's time, seconds (epoch for absolute time stamps).
    pub track_time_s: f64,
}

/// What the video and its track held, and what was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoReport {
    pub video: String,
    pub video_sha256: String,
    pub width: u32,
    pub height: u32,
    pub video_frames: u64,
    pub fps: f64,
    pub variable_rate: bool,
    pub every_s: f64,
    /// Frame numbers within the track's range that no usable block names (missing from the
    /// track, or dropped by cleaning or for lying off the map).
    pub blocks_missing: u64,
    /// Blocks naming a frame an earlier block already named (the first is kept).
    pub blocks_extra: u64,
    /// Blocks naming a frame past the video's end (a video shorter than its track).
    pub blocks_beyond_video: u64,
    /// Largest difference between a taken block's time and its frame's time in the video,
    /// both counted from the first taken frame, seconds.
    pub largest_drift_s: f64,
    pub taken: Vec<TakenFrame>,
}

/// Where a frame's field of view came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LensSource {
    /// `--hfov-deg`.
    Flag,
    /// EXIF `FocalLengthIn35mmFilm`.
    Exif35mm,
    /// EXIF `FocalLength` and the sensor width from `FocalPlaneXResolution`.
    ExifFocalPlane,
    /// Nothing said: taken to be the dataset camera's.
    Assumed,
}

impl LensSource {
    pub fn describe(&self) -> &'static str {
        match self {
            LensSource::Flag => "--hfov-deg",
            LensSource::Exif35mm => "EXIF FocalLengthIn35mmFilm",
            LensSource::ExifFocalPlane => "EXIF FocalLength and FocalPlaneXResolution",
            LensSource::Assumed => "none found: taken to be the dataset camera's (pass --hfov-deg)",
        }
    }
}

/// The lens an ingested route's frames were sized by: the range of their horizontal fields of
/// view, and where the first frame's came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensUsed {
    pub hfov_deg_min: f64,
    pub hfov_deg_max: f64,
    pub source: LensSource,
}

/// A source file and its sha256.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceFile {
    pub path: String,
    pub sha256: String,
}
