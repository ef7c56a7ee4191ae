//! Where an ingested route came from, as the manifest records it: the log's format, what
//! cleaning dropped, and every source file with its sha256. The flight-log parsers that fill
//! these in are the `ingest` stage's.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Log formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Csv,
    Srt,
    Exif,
}

impl LogFormat {
    /// From the path: a folder is a geotagged JPEG folder, `.srt` a DJI subtitle track, anything
    /// else CSV.
    pub fn detect(path: &Path) -> LogFormat {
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
        }
    }
}

/// What the cleaning dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CleanReport {
    pub input: usize,
    /// NaN, infinite, out-of-range or (0, 0) coordinates, or no time stamp.
    pub invalid: usize,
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
}

/// A source file and its sha256.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceFile {
    pub path: String,
    pub sha256: String,
}
