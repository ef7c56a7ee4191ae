//! CSV flight logs with a header: time, latitude, longitude, optional altitude, yaw, pitch and
//! frame file columns, found by common names or named explicitly. The logs of the tools pilots
//! export with are read as they come: AirData UAV (`time(millisecond)` with `datetime(utc)`,
//! `height_above_takeoff(feet)`, `gimbal_heading(degrees)`, ...) and DJI flight records
//! converted to CSV (a `sep=,` line, `CUSTOM.date [local]` with `CUSTOM.updateTime [local]`,
//! `OSD.height [ft]`, `GIMBAL.yaw`, ...). A unit in the header (`(feet)`, `[ft]`, `(meters)`,
//! `(millisecond)`) is applied, one it does not know refused by name; without one, the flags'
//! units hold. A height above take-off is taken over a sea-level altitude, the gimbal's heading
//! over the aircraft's.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::time::{parse_datetime, parse_month_day_year_clock, states_zone};
use super::{read_text, ClockZone, FrameKey, LineProblem, LogError, LogRecord, ParsedLog, SeaLevel};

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
    "osd.flytime",
];
const LAT_NAMES: &[&str] = &["lat", "latitude", "lat_deg", "latitude_deg", "osd.latitude"];
const LON_NAMES: &[&str] = &["lon", "lng", "long", "longitude", "lon_deg", "longitude_deg", "osd.longitude"];
/// Heights above take-off (or ground), preferred to sea-level altitudes.
const ALT_NAMES: &[&str] = &[
    "alt",
    "altitude",
    "altitude_m",
    "alt_m",
    "height",
    "rel_alt",
    "relative_altitude",
    "height_above_takeoff",
    "osd.height",
];
/// Altitudes above sea level, with the tag a refusal names.
const SEA_LEVEL_NAMES: &[(&str, &str)] = &[
    ("altitude_above_sealevel", "CSV altitude_above_seaLevel"),
    ("osd.altitude", "CSV OSD.altitude"),
    ("abs_alt", "CSV abs_alt"),
    ("altitude_msl", "CSV altitude_msl"),
    ("altitude_amsl", "CSV altitude_amsl"),
];
/// The camera's heading: the gimbal's first, then the aircraft's.
const YAW_NAMES: &[&str] = &[
    "gimbal_heading",
    "gimbal.yaw",
    "gimbal_yaw",
    "yaw",
    "heading",
    "yaw_deg",
    "heading_deg",
    "compass_heading",
    "osd.yaw",
];
const PITCH_NAMES: &[&str] = &["gimbal_pitch", "gimbal.pitch", "pitch"];
const FILE_NAMES: &[&str] = &["file", "filename", "file_name", "image", "frame", "frame_file"];
/// Whether the camera records video at the row's time (AirData, DJI flight records).
const RECORDING_NAMES: &[&str] = &["isvideo", "camera.isvideo", "is_video", "recording"];

/// A flag cell: `1`/`0`, `true`/`false`, `yes`/`no` in any case; `None` for an empty cell.
fn flag(text: &str, what: &str) -> Result<Option<bool>, String> {
    match text.trim().to_ascii_lowercase().as_str() {
        "" => Ok(None),
        "1" | "true" | "yes" => Ok(Some(true)),
        "0" | "false" | "no" => Ok(Some(false)),
        other => Err(format!("{what} {other:?} is neither 1/true nor 0/false")),
    }
}

/// A header cell: what it says (trimmed), its name (lower case, without the unit) and the unit
/// written after it in parentheses or brackets (`height_above_takeoff(feet)`, `OSD.height [ft]`).
#[derive(Debug, Clone, PartialEq)]
struct Heading {
    text: String,
    name: String,
    unit: Option<String>,
}

impl Heading {
    fn of(cell: &str) -> Heading {
        let text = cell.trim().to_string();
        let lower = text.to_ascii_lowercase();
        for (open, close) in [('(', ')'), ('[', ']')] {
            if let Some(body) = lower.strip_suffix(close) {
                if let Some((name, unit)) = body.rsplit_once(open) {
                    return Heading { text, name: name.trim().to_string(), unit: Some(unit.trim().to_string()) };
                }
            }
        }
        Heading { text, name: lower, unit: None }
    }
}

/// Metres per unit of a length column's stated unit.
fn metres_per(heading: &Heading, unit: &str) -> Result<f64, String> {
    match unit {
        "m" | "meter" | "meters" | "metre" | "metres" => Ok(1.0),
        "ft" | "feet" | "foot" => Ok(0.3048),
        _ => Err(format!(
            "column {:?}: unit {unit:?} is not a length this reads (m, meters, metres, ft, feet)",
            heading.text
        )),
    }
}

/// Checks an angle column's stated unit.
fn check_degrees(heading: &Heading) -> Result<(), String> {
    match heading.unit.as_deref() {
        None | Some("degrees" | "degree" | "deg" | "\u{b0}") => Ok(()),
        Some(unit) => Err(format!("column {:?}: unit {unit:?} is not an angle this reads (degrees)", heading.text)),
    }
}

/// Seconds per unit of a numeric time column's stated unit; `None` for a clock's zone
/// (`(utc)`, `[local]`).
fn seconds_per(heading: &Heading) -> Result<Option<f64>, String> {
    match heading.unit.as_deref() {
        None => Ok(None),
        Some("s" | "sec" | "second" | "seconds") => Ok(Some(1.0)),
        Some("ms" | "millisecond" | "milliseconds") => Ok(Some(1e-3)),
        Some("us" | "microsecond" | "microseconds") => Ok(Some(1e-6)),
        Some("utc" | "local" | "gmt") => Ok(None),
        Some(unit) => Err(format!("column {:?}: unit {unit:?} is not a time this reads (s, ms, us)", heading.text)),
    }
}

/// Splits one CSV line into fields (RFC 4180 quotes; a comma or semicolon separator).
pub(super) fn fields(line: &str, separator: char) -> Result<Vec<String>, String> {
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

/// The column named `wanted` (as the header writes it, with or without its unit), or else the
/// first of `names` the header has.
fn find(header: &[Heading], wanted: &Option<String>, names: &[&str], what: &str) -> Result<Option<usize>, String> {
    match wanted {
        Some(name) => {
            let name = name.trim().to_ascii_lowercase();
            header.iter().position(|h| h.text.to_ascii_lowercase() == name || h.name == name).map(Some).ok_or_else(
                || {
                    let texts: Vec<&str> = header.iter().map(|h| h.text.as_str()).collect();
                    format!("no column named {name:?} for {what} (header: {})", texts.join(", "))
                },
            )
        }
        None => Ok(names.iter().find_map(|n| header.iter().position(|h| h.name == *n))),
    }
}

/// The time column when none is named: the first header in [`TIME_NAMES`], unless frames will
/// be matched by time and another such column holds date-times in the first data row while
/// the first does not (seconds from take-off cannot match an EXIF clock).
fn time_column(header: &[Heading], first_row: Option<&[String]>, by_time: bool) -> Option<usize> {
    let candidates: Vec<usize> =
        header.iter().enumerate().filter(|(_, h)| TIME_NAMES.contains(&h.name.as_str())).map(|(i, _)| i).collect();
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

/// Where a row's time comes from.
#[derive(Debug, Clone, Copy)]
enum Clock {
    /// One column: seconds times `scale`, or a date-time.
    Column { column: usize, scale: f64 },
    /// AirData: `datetime(utc)` to the second, and `time(millisecond)` since the log began,
    /// which places the rows within the second.
    AirData { datetime: usize, millis: usize },
    /// A DJI flight record: `CUSTOM.date [local]` (m/d/Y) and `CUSTOM.updateTime [local]` (a
    /// 12-hour clock), on the drone's local clock.
    DjiRecord { date: usize, clock: usize },
}

/// The log's clock: the named column, else a known tool's pair of columns, else a time column.
fn clock(
    header: &[Heading],
    first_row: Option<&[String]>,
    options: &CsvOptions,
    by_time: bool,
) -> Result<Clock, String> {
    let flag_scale = match options.time_unit {
        TimeUnit::S => 1.0,
        TimeUnit::Ms => 1e-3,
        TimeUnit::Us => 1e-6,
    };
    let column_clock = |column: usize| -> Result<Clock, String> {
        Ok(Clock::Column { column, scale: seconds_per(&header[column])?.unwrap_or(flag_scale) })
    };
    if options.time.is_some() {
        let column = find(header, &options.time, TIME_NAMES, "time")?.ok_or("no time column")?;
        return column_clock(column);
    }
    let named = |name: &str, unit: Option<&str>| {
        header.iter().position(|h| h.name == name && unit.is_none_or(|u| h.unit.as_deref() == Some(u)))
    };
    let millis = named("time", Some("millisecond")).or_else(|| named("time", Some("ms")));
    if let (Some(datetime), Some(millis)) = (named("datetime", Some("utc")), millis) {
        return Ok(Clock::AirData { datetime, millis });
    }
    if let (Some(date), Some(clock)) = (named("custom.date", None), named("custom.updatetime", None)) {
        return Ok(Clock::DjiRecord { date, clock });
    }
    column_clock(time_column(header, first_row, by_time).ok_or("no time column (e.g. `time`)")?)
}

/// Parses CSV text; `file` names the log in problems.
///
/// # Errors
/// No header; no latitude, longitude or time column; a column's unit it does not read.
pub fn parse(text: &str, file: &str, options: &CsvOptions) -> Result<ParsedLog, String> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((_, mut header_line)) = lines.next() else {
        return Err("empty log: no header line".into());
    };
    header_line = header_line.trim_start_matches('\u{feff}');
    // A spreadsheet's `sep=,` line (DJI flight-record converters write one) names the separator.
    let mut separator = None;
    if let Some(named) = header_line.trim().strip_prefix("sep=") {
        separator = named.chars().next();
        header_line = lines.next().ok_or("no header line after `sep=`")?.1;
    }
    let separator = separator.unwrap_or(if header_line.matches(';').count() > header_line.matches(',').count() {
        ';'
    } else {
        ','
    });
    let header: Vec<Heading> =
        fields(header_line, separator).map_err(|e| format!("header: {e}"))?.iter().map(|c| Heading::of(c)).collect();
    let lat = find(&header, &options.lat, LAT_NAMES, "latitude")?.ok_or("no latitude column (e.g. `lat`)")?;
    let lon = find(&header, &options.lon, LON_NAMES, "longitude")?.ok_or("no longitude column (e.g. `lon`)")?;
    let altitude = find(&header, &options.altitude, ALT_NAMES, "altitude")?;
    let sea_level_names: Vec<&str> = SEA_LEVEL_NAMES.iter().map(|(n, _)| *n).collect();
    let sea_level = match altitude {
        Some(_) => None,
        None => find(&header, &None, &sea_level_names, "sea-level altitude")?,
    };
    let yaw = find(&header, &options.yaw, YAW_NAMES, "yaw")?;
    let pitch = find(&header, &None, PITCH_NAMES, "pitch")?;
    let frame = find(&header, &options.file, FILE_NAMES, "frame file")?;
    let recording = find(&header, &None, RECORDING_NAMES, "recording")?;
    for column in [yaw, pitch].into_iter().flatten() {
        check_degrees(&header[column])?;
    }
    let flag_metres = match options.altitude_unit {
        LengthUnit::M => 1.0,
        LengthUnit::Ft => 0.3048,
    };
    let length_scale = |column: usize| match &header[column].unit {
        Some(unit) => metres_per(&header[column], unit),
        None => Ok(flag_metres),
    };
    let altitude_scale = altitude.map(length_scale).transpose()?.unwrap_or(1.0);
    let sea_level_scale = sea_level.map(length_scale).transpose()?.unwrap_or(1.0);
    let first_row = lines.clone().next().and_then(|(_, line)| fields(line, separator).ok());
    let clock = clock(&header, first_row.as_deref(), options, options.match_by_time || frame.is_none())?;
    let time_column = match clock {
        Clock::Column { column, .. } => header[column].text.clone(),
        Clock::AirData { datetime, millis } => format!("{} + {}", header[datetime].text, header[millis].text),
        Clock::DjiRecord { date, clock } => format!("{} + {}", header[date].text, header[clock].text),
    };
    let height_note = altitude.filter(|&c| header[c].unit.is_none()).map(|c| {
        format!(
            "column {:?} states no unit: read as {} (--altitude-unit)",
            header[c].text,
            if options.altitude_unit == LengthUnit::Ft { "feet" } else { "metres" }
        )
    });
    let sea_level_tag = sea_level.map(|c| {
        SEA_LEVEL_NAMES.iter().find(|(n, _)| *n == header[c].name).map_or("CSV sea-level altitude", |(_, tag)| tag)
    });
    let zone = match clock {
        Clock::AirData { .. } => ClockZone::Utc,
        Clock::DjiRecord { .. } => ClockZone::Local,
        Clock::Column { column, .. } => match header[column].unit.as_deref() {
            Some("utc" | "gmt") => ClockZone::Utc,
            Some("local") => ClockZone::Local,
            _ if first_row
                .as_ref()
                .and_then(|r| r.get(column))
                .is_some_and(|v| v.parse::<f64>().is_err() && parse_datetime(v).is_some() && states_zone(v)) =>
            {
                ClockZone::Utc
            }
            _ => ClockZone::Unstated,
        },
    };
    let mut log = ParsedLog { time_column: Some(time_column), height_note, clock: zone, ..ParsedLog::default() };
    // AirData rows' date-times, to place the millisecond clock on the calendar after the loop.
    let mut airdata_offsets: Vec<f64> = Vec::new();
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
        let parsed = (|| -> Result<(LogRecord, Option<f64>), String> {
            let (time_s, airdata_offset) = match clock {
                Clock::Column { column, scale } => {
                    let time_text = get(column);
                    let time_s = match time_text.parse::<f64>() {
                        Ok(t) => t * scale,
                        Err(_) => parse_datetime(time_text)
                            .ok_or_else(|| format!("time {time_text:?} is neither a number nor a date-time"))?,
                    };
                    (time_s, None)
                }
                Clock::AirData { datetime, millis } => {
                    let since_start = number(millis, "time")? * 1e-3;
                    let text = get(datetime);
                    let calendar = parse_datetime(text).ok_or_else(|| format!("date-time {text:?} is not one"))?;
                    (since_start, Some(calendar - since_start))
                }
                Clock::DjiRecord { date, clock } => {
                    let (d, c) = (get(date), get(clock));
                    let time = parse_month_day_year_clock(d, c)
                        .ok_or_else(|| format!("date {d:?} and time {c:?} are not m/d/Y and a clock"))?;
                    (time, None)
                }
            };
            let record = LogRecord {
                altitude_m: optional(altitude, "altitude")?.map(|a| a * altitude_scale),
                sea_level: match (sea_level, sea_level_tag) {
                    (Some(c), Some(tag)) => {
                        optional(Some(c), "sea-level altitude")?.map(|m| SeaLevel { metres: m * sea_level_scale, tag })
                    }
                    _ => None,
                },
                yaw_deg: optional(yaw, "yaw")?,
                pitch_deg: optional(pitch, "pitch")?,
                frame: frame.map(get).filter(|f| !f.is_empty()).map(|f| FrameKey::File(f.to_string())),
                recording: recording.map(|c| flag(get(c), &header[c].text)).transpose()?.flatten(),
                ..LogRecord::at(line_number, Some(time_s), number(lat, "latitude")?, number(lon, "longitude")?)
            };
            Ok((record, airdata_offset))
        })();
        match parsed {
            Ok((record, offset)) => {
                log.records.push(record);
                airdata_offsets.extend(offset);
            }
            Err(reason) => log.problems.push(problem(reason)),
        }
    }
    // The date-time is the millisecond clock plus an offset, cut to the second: the largest
    // (date-time - clock) over the rows is the offset to within the rows' spacing.
    if let Some(offset) = airdata_offsets.iter().copied().reduce(f64::max) {
        for record in &mut log.records {
            if let Some(t) = record.time_s.as_mut() {
                *t += offset;
            }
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

    /// Rows as AirData UAV exports them (values of the test's own): a row without a fix first,
    /// ten rows a second, the date-time to the second, a leading space in one header.
    const AIRDATA: &str = "time(millisecond),datetime(utc),latitude,longitude,height_above_takeoff(feet),\
        altitude_above_seaLevel(feet),height_sonar(feet),speed(mph), compass_heading(degrees),gimbal_heading(degrees),\
        gimbal_pitch(degrees),isPhoto,isVideo\n\
        0,2024-01-01 10:00:00,0.0,0.0,0.0,374.0,0,0,0,0,0,0,0\n\
        700,2024-01-01 10:00:00,38.8977,-77.0365,262.5,636.5,0,0,90.0,80.5,-89.9,0,0\n\
        800,2024-01-01 10:00:00,38.89771,-77.0365,262.8,636.8,0,0,90.0,80.5,-89.9,0,0\n\
        900,2024-01-01 10:00:00,38.89772,-77.0365,263.1,637.1,0,0,90.0,80.5,-89.9,0,0\n\
        1000,2024-01-01 10:00:01,38.89773,-77.0365,263.4,637.4,0,0,90.0,80.5,-45.0,1,0\n";

    #[test]
    fn an_airdata_export_reads_its_units_clock_and_gimbal() {
        let log = parse(AIRDATA, "airdata.csv", &CsvOptions::default()).unwrap();
        assert!(log.problems.is_empty(), "{:?}", log.problems);
        assert_eq!(log.records.len(), 5);
        let a = &log.records[1];
        // Feet to metres; the gimbal's heading over the aircraft's; its pitch.
        assert!((a.altitude_m.unwrap() - 80.01).abs() < 1e-9);
        assert_eq!((a.yaw_deg, a.pitch_deg, a.sea_level), (Some(80.5), Some(-89.9), None));
        // 10:00:00 at 700 ms and 10:00:01 at 1000 ms: the millisecond clock starts at 09:59:59.999..10:00:00.
        let t = |i: usize| log.records[i].time_s.unwrap();
        assert!((t(4) - 1_704_103_201.0).abs() <= 0.1, "{}", t(4));
        assert!((t(2) - t(1) - 0.1).abs() < 1e-6);
        assert_eq!(log.time_column.as_deref(), Some("datetime(utc) + time(millisecond)"));
        // The row without a fix is read (cleaning drops and counts it).
        assert_eq!((log.records[0].lat_deg, log.records[0].lon_deg), (0.0, 0.0));
        // Without the height above take-off, the sea-level altitude is kept as such.
        let sea = AIRDATA.replace("height_above_takeoff(feet)", "height_x(feet)");
        let log = parse(&sea, "airdata.csv", &CsvOptions::default()).unwrap();
        let a = &log.records[1];
        assert_eq!(a.altitude_m, None);
        let sea_level = a.sea_level.unwrap();
        assert!((sea_level.metres - 194.0052).abs() < 1e-6 && sea_level.tag == "CSV altitude_above_seaLevel");
    }

    #[test]
    fn a_unit_it_does_not_know_is_refused_by_name() {
        let furlongs = AIRDATA.replace("height_above_takeoff(feet)", "height_above_takeoff(furlongs)");
        let err = parse(&furlongs, "airdata.csv", &CsvOptions::default()).unwrap_err();
        assert!(err.contains("\"height_above_takeoff(furlongs)\"") && err.contains("\"furlongs\""), "{err}");
        let radians = AIRDATA.replace("gimbal_heading(degrees)", "gimbal_heading(radians)");
        assert!(parse(&radians, "a.csv", &CsvOptions::default()).unwrap_err().contains("radians"));
        // A height column stating no unit is read in --altitude-unit, and the log says so.
        let log = parse("time,lat,lon,height\n0,38.9,-77.0,80\n", "x.csv", &CsvOptions::default()).unwrap();
        assert!(log.height_note.unwrap().contains("\"height\" states no unit: read as metres"));
    }

    /// A DJI flight record converted to CSV: the spreadsheet's `sep=,` line, the local date and
    /// 12-hour clock, heights in feet, the aircraft's and the gimbal's yaw.
    const DJI_RECORD: &str = "sep=,\n\
        CUSTOM.date [local],CUSTOM.updateTime [local],OSD.flyTime [s],OSD.latitude,OSD.longitude,OSD.height [ft],\
        OSD.altitude [ft],OSD.yaw,GIMBAL.yaw,GIMBAL.pitch,CAMERA.isPhoto,CAMERA.isVideo\n\
        1/1/2024,1:59:59.90 PM,0.0,0,0,0.0,374.0,0.0,0.0,0.0,,\n\
        1/1/2024,2:00:00.00 PM,0.1,38.8977,-77.0365,262.5,636.5,-170.0,-169.5,-90.0,,\n\
        1/1/2024,2:00:00.10 PM,0.2,38.89771,-77.0365,262.8,636.8,-170.0,-169.5,-90.0,,\n";

    #[test]
    fn a_dji_flight_record_reads_its_separator_line_and_local_clock() {
        let log = parse(DJI_RECORD, "record.csv", &CsvOptions::default()).unwrap();
        assert!(log.problems.is_empty(), "{:?}", log.problems);
        assert_eq!(log.records.len(), 3);
        let a = &log.records[1];
        assert_eq!(a.time_s, Some(1_704_117_600.0));
        assert!((log.records[2].time_s.unwrap() - a.time_s.unwrap() - 0.1).abs() < 1e-6);
        assert!((a.altitude_m.unwrap() - 80.01).abs() < 1e-9);
        assert_eq!((a.yaw_deg, a.pitch_deg), (Some(-169.5), Some(-90.0)));
        assert_eq!(log.time_column.as_deref(), Some("CUSTOM.date [local] + CUSTOM.updateTime [local]"));
        assert_eq!(log.clock, ClockZone::Local);
        assert_eq!(parse(AIRDATA, "a.csv", &CsvOptions::default()).unwrap().clock, ClockZone::Utc);
        let iso = "time,lat,lon\n2024-01-01T10:00:00Z,38.9,-77.0\n";
        assert_eq!(parse(iso, "a.csv", &CsvOptions::default()).unwrap().clock, ClockZone::Utc);
        let naive = "time,lat,lon\n2024-01-01 10:00:00,38.9,-77.0\n";
        assert_eq!(parse(naive, "a.csv", &CsvOptions::default()).unwrap().clock, ClockZone::Unstated);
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
