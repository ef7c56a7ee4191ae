//! CSV flight logs with a header: time, latitude, longitude, optional altitude, yaw and frame
//! file columns, found by common names or named explicitly, with their units stated.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::time::parse_datetime;
use super::{read_text, FrameKey, LineProblem, LogError, LogRecord, ParsedLog};

/// Unit of a numeric time column (date-time strings are recognised whatever this says).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeUnit {
    #[default]
    S,
    Ms,
    Us,
}

/// Unit of the altitude column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    #[default]
    M,
    Ft,
}

/// Which columns hold what; `None` looks for the usual names.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CsvOptions {
    pub time: Option<String>,
    pub lat: Option<String>,
    pub lon: Option<String>,
    pub altitude: Option<String>,
    pub yaw: Option<String>,
    pub file: Option<String>,
    pub time_unit: TimeUnit,
    pub altitude_unit: LengthUnit,
    /// The frames will be matched to the log by EXIF capture time: among several time
    /// columns, one of calendar date-times (what EXIF clocks can match) is taken over one of
    /// seconds from take-off. A log without a frame-file column is matched by time anyway.
    pub match_by_time: bool,
}

const TIME_NAMES: &[&str] = &[
    "time",
    "timestamp",
    "time_s",
    "t",
    "datetime",
    "date_time",
    "datetime_utc",
    "date_time_utc",
    "time_utc",
    "utc_time",
    "gps_time",
    "timestamp_utc",
];
const LAT_NAMES: &[&str] = &["lat", "latitude", "lat_deg", "latitude_deg"];
const LON_NAMES: &[&str] = &["lon", "lng", "long", "longitude", "lon_deg", "longitude_deg"];
const ALT_NAMES: &[&str] = &["alt", "altitude", "altitude_m", "alt_m", "height", "rel_alt", "relative_altitude"];
const YAW_NAMES: &[&str] = &["yaw", "heading", "yaw_deg", "heading_deg", "compass_heading"];
const FILE_NAMES: &[&str] = &["file", "filename", "file_name", "image", "frame", "frame_file"];

/// Splits one CSV line into fields (RFC 4180 quotes; a comma or semicolon separator).
fn fields(line: &str, separator: char) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            ('"', true) => quoted = false,
            ('"', false) if field.trim().is_empty() => {
                field.clear();
                quoted = true;
            }
            (c, false) if c == separator => out.push(std::mem::take(&mut field).trim().to_string()),
            (c, _) => field.push(c),
        }
    }
    if quoted {
        return Err("unterminated quote".into());
    }
    out.push(field.trim().to_string());
    Ok(out)
}

fn find(header: &[String], wanted: &Option<String>, names: &[&str], what: &str) -> Result<Option<usize>, String> {
    let normalised: Vec<String> = header.iter().map(|h| h.trim().to_ascii_lowercase()).collect();
    match wanted {
        Some(name) => normalised
            .iter()
            .position(|h| *h == name.to_ascii_lowercase())
            .map(Some)
            .ok_or_else(|| format!("no column named {name:?} for {what} (header: {})", header.join(", "))),
        None => Ok(normalised.iter().position(|h| names.contains(&h.as_str()))),
    }
}

/// The time column when none is named: the first header in [`TIME_NAMES`], unless frames will
/// be matched by time and another such column holds date-times in the first data row while
/// the first does not (seconds from take-off cannot match an EXIF clock).
fn time_column(header: &[String], first_row: Option<&[String]>, by_time: bool) -> Option<usize> {
    let candidates: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(_, h)| TIME_NAMES.contains(&h.trim().to_ascii_lowercase().as_str()))
        .map(|(i, _)| i)
        .collect();
    let first = *candidates.first()?;
    let calendar = |i: usize| {
        first_row.and_then(|row| row.get(i)).is_some_and(|v| v.parse::<f64>().is_err() && parse_datetime(v).is_some())
    };
    if by_time && !calendar(first) {
        if let Some(&dated) = candidates.iter().find(|&&i| calendar(i)) {
            return Some(dated);
        }
    }
    Some(first)
}

/// Parses CSV text; `file` names the log in problems.
///
/// # Errors
/// No header, or no latitude, longitude or time column.
pub fn parse(text: &str, file: &str, options: &CsvOptions) -> Result<ParsedLog, String> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((_, header_line)) = lines.next() else {
        return Err("empty log: no header line".into());
    };
    let header_line = header_line.trim_start_matches('\u{feff}');
    let separator = if header_line.matches(';').count() > header_line.matches(',').count() { ';' } else { ',' };
    let header = fields(header_line, separator).map_err(|e| format!("header: {e}"))?;
    let lat = find(&header, &options.lat, LAT_NAMES, "latitude")?.ok_or("no latitude column (e.g. `lat`)")?;
    let lon = find(&header, &options.lon, LON_NAMES, "longitude")?.ok_or("no longitude column (e.g. `lon`)")?;
    let altitude = find(&header, &options.altitude, ALT_NAMES, "altitude")?;
    let yaw = find(&header, &options.yaw, YAW_NAMES, "yaw")?;
    let frame = find(&header, &options.file, FILE_NAMES, "frame file")?;
    let first_row = lines.clone().next().and_then(|(_, line)| fields(line, separator).ok());
    let time = match &options.time {
        Some(_) => find(&header, &options.time, TIME_NAMES, "time")?,
        None => time_column(&header, first_row.as_deref(), options.match_by_time || frame.is_none()),
    }
    .ok_or("no time column (e.g. `time`)")?;
    let time_scale = match options.time_unit {
        TimeUnit::S => 1.0,
        TimeUnit::Ms => 1e-3,
        TimeUnit::Us => 1e-6,
    };
    let altitude_scale = match options.altitude_unit {
        LengthUnit::M => 1.0,
        LengthUnit::Ft => 0.3048,
    };
    let mut log = ParsedLog { time_column: Some(header[time].clone()), ..ParsedLog::default() };
    for (index, line) in lines {
        let line_number = index + 1;
        let problem = |reason: String| LineProblem { file: file.to_string(), line: line_number, reason };
        let values = match fields(line, separator) {
            Ok(v) => v,
            Err(reason) => {
                log.problems.push(problem(reason));
                continue;
            }
        };
        let get = |column: usize| values.get(column).map(String::as_str).unwrap_or("");
        let number = |column: usize, what: &str| -> Result<f64, String> {
            let text = get(column);
            text.parse::<f64>().map_err(|_| format!("{what} {text:?} is not a number"))
        };
        let optional = |column: Option<usize>, what: &str| -> Result<Option<f64>, String> {
            match column {
                Some(c) if !get(c).is_empty() => number(c, what).map(Some),
                _ => Ok(None),
            }
        };
        let parsed = (|| -> Result<LogRecord, String> {
            let time_text = get(time);
            let time_s = match time_text.parse::<f64>() {
                Ok(t) => t * time_scale,
                Err(_) => parse_datetime(time_text)
                    .ok_or_else(|| format!("time {time_text:?} is neither a number nor a date-time"))?,
            };
            Ok(LogRecord {
                altitude_m: optional(altitude, "altitude")?.map(|a| a * altitude_scale),
                yaw_deg: optional(yaw, "yaw")?,
                frame: frame.map(get).filter(|f| !f.is_empty()).map(|f| FrameKey::File(f.to_string())),
                ..LogRecord::at(line_number, Some(time_s), number(lat, "latitude")?, number(lon, "longitude")?)
            })
        })();
        match parsed {
            Ok(record) => log.records.push(record),
            Err(reason) => log.problems.push(problem(reason)),
        }
    }
    Ok(log)
}

/// Reads and parses a CSV log.
///
/// # Errors
/// Unreadable file; no header or required columns.
pub fn read(path: &Path, options: &CsvOptions) -> Result<ParsedLog, LogError> {
    let text = read_text(path)?;
    parse(&text, &path.display().to_string(), options)
        .map_err(|reason| LogError::Format { path: path.to_path_buf(), reason })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_by_name_units_and_bad_lines_reported_by_number() {
        let text = "Time,Latitude,Longitude,Altitude,Heading,Image\n\
                    1000,38.9,-77.0,262.5,90,a.jpg\n\
                    1001,38.9001,-77.0,\"262.5\",,b.jpg\n\
                    1002,north,-77.0,1,1,c.jpg\n\
                    2023-05-01T12:00:00Z,38.9,-77.0,,,\n";
        let options = CsvOptions { time_unit: TimeUnit::Ms, altitude_unit: LengthUnit::Ft, ..Default::default() };
        let log = parse(text, "log.csv", &options).unwrap();
        assert_eq!(log.records.len(), 3);
        assert_eq!(log.records[0].time_s, Some(1.0));
        assert!((log.records[0].altitude_m.unwrap() - 80.01).abs() < 1e-9);
        assert_eq!(log.records[1].yaw_deg, None);
        assert_eq!(log.records[1].frame, Some(FrameKey::File("b.jpg".into())));
        assert_eq!(log.records[2].time_s, Some(1_682_942_400.0));
        assert_eq!(log.problems.len(), 1);
        assert_eq!(log.problems[0].to_string(), "log.csv:4: latitude \"north\" is not a number");
    }

    #[test]
    fn the_committed_fixture_log() {
        let log = parse(include_str!("../../../tests/fixtures/logs/flight.csv"), "flight.csv", &CsvOptions::default())
            .unwrap();
        assert_eq!(log.records.len(), 4);
        assert_eq!(log.problems.len(), 1);
        assert_eq!(log.problems[0].line, 6);
        assert_eq!(log.records[2].altitude_m, None);
        assert_eq!(log.records[3].yaw_deg, None);
        assert_eq!(log.records[1].frame, Some(FrameKey::File("frame_00002.jpg".into())));
        assert_eq!(log.records[1].time_s.unwrap() - log.records[0].time_s.unwrap(), 3.0);
    }

    #[test]
    fn frames_matched_by_time_take_the_date_time_column() {
        let text =
            "time_s,datetime_utc,lat,lon\n0.0,2024-01-01T10:00:00Z,38.9,-77.0\n3.0,2024-01-01T10:00:03Z,38.9,-77.0\n";
        let log = parse(text, "x.csv", &CsvOptions::default()).unwrap();
        assert_eq!(log.time_column.as_deref(), Some("datetime_utc"));
        assert_eq!(log.records[1].time_s, Some(1_704_103_203.0));
        // Matched by name, the first time column stays.
        let named = "time_s,datetime_utc,lat,lon,file\n0.0,2024-01-01T10:00:00Z,38.9,-77.0,a.jpg\n";
        let log = parse(named, "x.csv", &CsvOptions::default()).unwrap();
        assert_eq!(log.time_column.as_deref(), Some("time_s"));
        let log = parse(named, "x.csv", &CsvOptions { match_by_time: true, ..Default::default() }).unwrap();
        assert_eq!(log.time_column.as_deref(), Some("datetime_utc"));
    }

    #[test]
    fn missing_columns_are_named() {
        let err = parse("when,lat,lon\n1,2,3\n", "x.csv", &CsvOptions::default()).unwrap_err();
        assert!(err.contains("time"), "{err}");
        let options = CsvOptions { time: Some("when".into()), lat: Some("phi".into()), ..Default::default() };
        let err = parse("when,lat,lon\n1,2,3\n", "x.csv", &options).unwrap_err();
        assert!(err.contains("phi"), "{err}");
        let log =
            parse("when;lat;lon\n1;2;3\n", "x.csv", &CsvOptions { time: Some("when".into()), ..Default::default() })
                .unwrap();
        assert_eq!(log.records.len(), 1);
    }
}
