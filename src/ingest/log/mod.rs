//! Flight logs: where each camera frame of a real flight was taken. One parser per format
//! (`csv`, `srt` for DJI subtitle tracks, `exif` for geotagged JPEG folders, `visloc` for
//! UAV-VisLoc's flight folders), all producing
//! [`LogRecord`]s; lines that cannot be parsed are reported with file and line and the rest is
//! kept. [`clean`] then drops what a GNSS track should not contain.

pub mod clean;
pub mod csv;
pub mod exif;
pub mod srt;
pub mod time;
pub mod visloc;
pub mod xmp;

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Errors that stop a log from being read at all (bad lines are [`LineProblem`]s instead).
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {reason}")]
    Format { path: PathBuf, reason: String },
}

/// How a log record names its frame.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum FrameKey {
    /// An image file name (CSV `file` column, or the JPEG itself).
    File(String),
    /// A frame number (DJI `FrameCnt`), matched to the trailing number of a file stem.
    Number(u64),
}

/// One position fix of a flight.
#[derive(Debug, Clone, PartialEq)]
pub struct LogRecord {
    /// Line (CSV, SRT block start) or file index (EXIF) it came from, 1-based.
    pub line: usize,
    /// Seconds; epoch seconds for absolute time stamps.
    pub time_s: Option<f64>,
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Metres above ground (above the take-off point, as drones log it).
    pub altitude_m: Option<f64>,
    /// A height above sea level, when the log gives that and no height above take-off; the
    /// ingest turns it into one with `--ground-elevation-m`.
    pub sea_level: Option<SeaLevel>,
    /// Camera yaw, degrees clockwise from north (compass convention).
    pub yaw_deg: Option<f64>,
    /// Camera pitch, degrees (-90: straight down), when the log says.
    pub pitch_deg: Option<f64>,
    pub frame: Option<FrameKey>,
    /// Whether the camera was recording video (AirData `isVideo`, DJI `CAMERA.isVideo`), when
    /// the log says.
    pub recording: Option<bool>,
}

/// A height above sea level and the tag it was read from (what a refusal names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeaLevel {
    pub metres: f64,
    pub tag: &'static str,
}

impl LogRecord {
    /// A fix with nothing but its line, time and position.
    pub fn at(line: usize, time_s: Option<f64>, lat_deg: f64, lon_deg: f64) -> LogRecord {
        LogRecord {
            line,
            time_s,
            lat_deg,
            lon_deg,
            altitude_m: None,
            sea_level: None,
            yaw_deg: None,
            pitch_deg: None,
            frame: None,
            recording: None,
        }
    }
}

/// A line that could not be parsed (or a file that could not be used); the rest is kept.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LineProblem {
    pub file: String,
    /// 1-based line, or 0 for a problem with the whole file (an image).
    pub line: usize,
    pub reason: String,
}

impl fmt::Display for LineProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.line == 0 {
            write!(f, "{}: {}", self.file, self.reason)
        } else {
            write!(f, "{}:{}: {}", self.file, self.line, self.reason)
        }
    }
}

/// A parsed log.
#[derive(Debug, Clone, Default)]
pub struct ParsedLog {
    pub records: Vec<LogRecord>,
    pub problems: Vec<LineProblem>,
    /// The column the times came from (CSV logs).
    pub time_column: Option<String>,
    /// Which value of a pair is the latitude is only the form's convention (SRT `GPS(a,b,...)`
    /// with both within +-90 degrees): the ingest keeps the order that puts the track on the map.
    pub order_unsure: bool,
    /// What was assumed of the heights (a CSV height column without a unit).
    pub height_note: Option<String>,
    /// What the log's date-times are on, for matching them to EXIF clocks.
    pub clock: ClockZone,
}

/// What a log's clock is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClockZone {
    /// Not said (seconds from take-off, or a date-time without a zone): matched as written.
    #[default]
    Unstated,
    /// UTC: `datetime(utc)`, or date-times with `Z` or an offset.
    Utc,
    /// The drone's local clock (`[local]`), as cameras write `DateTimeOriginal`.
    Local,
}

impl LogRecord {
    /// The record with latitude and longitude exchanged.
    pub fn swapped(&self) -> LogRecord {
        LogRecord { lat_deg: self.lon_deg, lon_deg: self.lat_deg, ..self.clone() }
    }
}

pub use crate::dataset::provenance::LogFormat;

/// Reads a file as text, replacing bytes that are not UTF-8 (a parser must survive any input).
pub(crate) fn read_text(path: &Path) -> Result<String, LogError> {
    let bytes = std::fs::read(path).map_err(|source| LogError::Io { path: path.to_path_buf(), source })?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}
