//! The SRT subtitle track DJI drones write beside their videos: one block per video frame.
//! The firmware families write it differently, and all of these are read:
//! - `FrameCnt: N` (or `SrtCnt : N`), a date-time (`2023-05-01 12:00:00.123`, or
//!   `2019-09-25 01:22:35,118,697` with milliseconds and microseconds), then bracketed fields
//!   `[latitude: ...] [longitude: ...] [rel_alt: ... abs_alt: ...]`, also with a space before the
//!   colon and DJI's misspelt `[longtitude: ...]`, or `[altitude: ...]` alone;
//! - `GPS(lon,lat,alt)` of older tracks;
//! - Phantom 3/4: `HOME(lon,lat) 2017.08.05 14:11:51`, then `GPS(lon,lat,satellites)
//!   BAROMETER:h`, where h is metres above take-off;
//! - the same with metres suffixed `M`: `GPS(lat,lon,0.0M) BAROMETER:36.9M`, latitude first.
//!
//! The height is `rel_alt` or the barometer's (above the take-off point), the closest a log
//! comes to height above ground; `abs_alt` or `[altitude: ...]` alone is above sea level, and is
//! recorded as such for the ingest to subtract the ground's elevation. Which of a `GPS(...)` pair is the latitude is plain when a value
//! is beyond +-90 degrees; otherwise the form's order is only a convention, and the track says so
//! ([`ParsedLog::order_unsure`]) for the ingest to decide by which order lands on the map.

use std::path::Path;

use super::time::{parse_cue_time, parse_datetime};
use super::{read_text, FrameKey, LineProblem, LogError, LogRecord, ParsedLog, SeaLevel};

/// The number after `name:` (DJI writes `latitude:` or `latitude :`), up to the next space,
/// comma or bracket.
fn value_after(text: &str, name: &str) -> Option<f64> {
    text.match_indices(name).find_map(|(at, _)| {
        let rest = text[at + name.len()..].trim_start().strip_prefix(':')?.trim_start();
        let end = rest.find(|c: char| c.is_whitespace() || c == ']' || c == ',').unwrap_or(rest.len());
        rest[..end].parse().ok()
    })
}

/// A fix of a `GPS(...)` form.
struct GpsFix {
    lat: f64,
    lon: f64,
    altitude: Option<f64>,
    /// The order came from the form's convention alone (both values within +-90 degrees).
    order_unsure: bool,
}

/// `GPS(lon,lat[,alt])` of older DJI tracks, `GPS(lon,lat,satellites) BAROMETER:h` of Phantom
/// 3/4 tracks, or `GPS(lat,lon,altM) BAROMETER:hM` (metres suffixed, latitude first).
fn legacy_gps(text: &str) -> Option<GpsFix> {
    let start = text.find("GPS(").or_else(|| text.find("GPS ("))?;
    let start = start + text[start..].find('(')? + 1;
    let end = start + text[start..].find(')')?;
    let fields: Vec<&str> = text[start..end].split(',').map(str::trim).collect();
    let metres = fields.iter().any(|f| f.ends_with(['M', 'm']));
    let parts: Vec<f64> =
        fields.iter().map(|p| p.trim_end_matches(['M', 'm']).parse()).collect::<Result<_, _>>().ok()?;
    let barometer = text.find("BAROMETER").and_then(|at| {
        let rest = text[at + "BAROMETER".len()..].trim_start().strip_prefix(':')?.trim_start();
        let end = rest.find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-')).unwrap_or(rest.len());
        rest[..end].parse::<f64>().ok()
    });
    let (first, second, third) = match parts.as_slice() {
        [a, b] => (*a, *b, None),
        [a, b, c] => (*a, *b, Some(*c)),
        _ => return None,
    };
    // With a barometer, the third value is the satellite count (or a GPS height), not the
    // height above take-off.
    let altitude = barometer.or(third);
    // The form's order: latitude first when metres are suffixed, else longitude first.
    let (mut lat, mut lon) = if metres { (first, second) } else { (second, first) };
    let order_unsure = first.abs() <= 90.0 && second.abs() <= 90.0;
    if !order_unsure && lat.abs() > 90.0 {
        std::mem::swap(&mut lat, &mut lon);
    }
    Some(GpsFix { lat, lon, altitude, order_unsure })
}

/// The first date-time in a line: at its start, or after a Phantom track's `HOME(lon,lat)`.
fn line_datetime(line: &str) -> Option<f64> {
    let plain = strip_tags(line);
    let trimmed = plain.trim();
    let after_home = trimmed.strip_prefix("HOME(").and_then(|rest| rest.split_once(')')).map(|(_, t)| t.trim());
    for text in [Some(trimmed), after_home].into_iter().flatten() {
        if let Some(t) = [27, 23, 19].into_iter().find_map(|n| text.get(..n).and_then(parse_datetime)) {
            return Some(t);
        }
    }
    None
}

/// Parses SRT text; `file` names the track in problems.
pub fn parse(text: &str, file: &str) -> ParsedLog {
    let mut log = ParsedLog::default();
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        while i < lines.len() && lines[i].trim().is_empty() {
            i += 1;
        }
        if i >= lines.len() {
            break;
        }
        let start = i;
        while i < lines.len() && !lines[i].trim().is_empty() {
            i += 1;
        }
        let block = &lines[start..i];
        let line_number = start + 1;
        match parse_block(block, line_number) {
            Ok((record, unsure)) => {
                log.order_unsure |= unsure;
                log.records.push(record);
            }
            Err(reason) => log.problems.push(LineProblem { file: file.to_string(), line: line_number, reason }),
        }
    }
    log
}

/// A block's record, and whether its latitude/longitude order is only the form's convention.
fn parse_block(block: &[&str], line_number: usize) -> Result<(LogRecord, bool), String> {
    let index: Option<u64> = block.first().and_then(|l| l.trim().trim_start_matches('\u{feff}').parse().ok());
    let cue = block.iter().find(|l| l.contains("-->")).ok_or("no cue time line (`00:00:00,000 --> ...`)")?;
    let cue_start = cue.split("-->").next().and_then(parse_cue_time).ok_or_else(|| format!("bad cue time {cue:?}"))?;
    let body = block.join(" ");
    // `FrameCnt: 12,`, `FrameCnt : 12` or `SrtCnt : 12`
    let frame_count = ["FrameCnt", "SrtCnt"].into_iter().find_map(|name| {
        let p = body.find(name)?;
        body[p + name.len()..].trim_start_matches([' ', ':']).split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
    });
    let datetime = block.iter().find_map(|l| line_datetime(l));
    let longitude = value_after(&body, "longitude").or_else(|| value_after(&body, "longtitude"));
    let (lat, lon, altitude, unsure) = match (value_after(&body, "latitude"), longitude) {
        (Some(lat), Some(lon)) => (lat, lon, value_after(&body, "rel_alt"), false),
        _ => {
            let fix = legacy_gps(&body).ok_or("no [latitude: ...] [longitude: ...] or GPS(...) fields")?;
            (fix.lat, fix.lon, fix.altitude, fix.order_unsure)
        }
    };
    // Without `rel_alt`, a named field's height is above sea level: `abs_alt`, or the older
    // firmwares' `[altitude: ...]`.
    let sea_level = if altitude.is_some() {
        None
    } else {
        [("abs_alt", "SRT abs_alt"), ("altitude", "SRT [altitude: ...]")]
            .into_iter()
            .find_map(|(name, tag)| value_after(&body, name).map(|metres| SeaLevel { metres, tag }))
    };
    let record = LogRecord {
        altitude_m: altitude,
        sea_level,
        yaw_deg: value_after(&body, "gb_yaw").or_else(|| value_after(&body, "yaw")),
        frame: frame_count.or(index).map(FrameKey::Number),
        ..LogRecord::at(line_number, Some(datetime.unwrap_or(cue_start)), lat, lon)
    };
    Ok((record, unsure))
}

fn strip_tags(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut in_tag = false;
    for c in line.chars() {
        match c {
            '<' => in_tag = true,
            '>' => in_tag = false,
            c if !in_tag => out.push(c),
            _ => {}
        }
    }
    out
}

/// Reads and parses an SRT track.
///
/// # Errors
/// Unreadable file.
pub fn read(path: &Path) -> Result<ParsedLog, LogError> {
    Ok(parse(&read_text(path)?, &path.display().to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRACK: &str = "1\n00:00:00,000 --> 00:00:00,033\n<font size=\"28\">FrameCnt: 1, DiffTime: 33ms\n\
        2023-05-01 12:00:00.123\n[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [latitude: 38.897700] \
        [longitude: -77.036500] [rel_alt: 80.000 abs_alt: 120.500] </font>\n\n\
        2\n00:00:00,033 --> 00:00:00,066\nno position here\n\n\
        3\n00:00:00,066 --> 00:00:00,100\nGPS(-77.0366,38.8978,81)\n";

    #[test]
    fn dji_blocks_and_the_legacy_gps_form() {
        let log = parse(TRACK, "v.srt");
        assert_eq!(log.records.len(), 2);
        let first = &log.records[0];
        assert_eq!(first.frame, Some(FrameKey::Number(1)));
        assert_eq!((first.lat_deg, first.lon_deg, first.altitude_m), (38.8977, -77.0365, Some(80.0)));
        assert!((first.time_s.unwrap() - 1_682_942_400.123).abs() < 1e-6);
        assert_eq!(log.records[1].frame, Some(FrameKey::Number(3)));
        assert_eq!(log.records[1].time_s, Some(0.066));
        assert_eq!((log.records[1].lat_deg, log.records[1].altitude_m), (38.8978, Some(81.0)));
        assert_eq!(log.problems.len(), 1);
        assert_eq!(log.problems[0].line, 7);
    }

    /// Blocks as three firmware families write them (values of the tests' own making).
    const OLDER_FIRMWARE: &str = "1\n00:00:00,000 --> 00:00:00,033\n<font size=\"36\">SrtCnt : 101, DiffTime : 33ms\n\
        2019-09-25 01:22:35,118,697\n[iso : 110] [shutter : 1/200.0] [fnum : 280] [ev : 0] [ct : 5064] \
        [color_md : default] [focal_len : 240] [latitude: 38.897712] [longtitude: -77.036534] [altitude: 95.300000] </font>\n\n\
        2\n00:00:00,033 --> 00:00:00,066\n<font size=\"36\">SrtCnt : 102, DiffTime : 33ms\n\
        2019-09-25 01:22:35,151,997\n[iso : 110] [shutter : 1/200.0] [fnum : 280] [ev : 0] [ct : 5064] \
        [color_md : default] [focal_len : 240] [latitude: 38.897715] [longtitude: -77.036530] [altitude: 95.400000] </font>\n";
    const PHANTOM: &str = "1\n00:00:01,000 --> 00:00:02,000\nHOME(-77.036500,38.897700) 2017.08.05 14:11:51\n\
        GPS(-77.036612,38.897811,19) BAROMETER:64.8\nISO:100 Shutter:60 EV: Fnum:F2.2\n\n\
        2\n00:00:02,000 --> 00:00:03,000\nHOME(-77.036500,38.897700) 2017.08.05 14:11:52\n\
        GPS(-77.036640,38.897830,18) BAROMETER:65.1\nISO:100 Shutter:60 EV: Fnum:F2.2\n";
    const METRES: &str = "1\n00:00:01,000 --> 00:00:02,000\nHOME(38.897700,-77.036500) 2017.08.05 14:11:51\n\
        GPS(38.897811,-77.036612,0.0M) BAROMETER:36.9M\n";

    #[test]
    fn srtcnt_spaced_colons_longtitude_and_microseconds() {
        let log = parse(OLDER_FIRMWARE, "DJI_0002.SRT");
        assert!(log.problems.is_empty(), "{:?}", log.problems);
        assert!(!log.order_unsure, "named fields say which is which");
        let (a, b) = (&log.records[0], &log.records[1]);
        assert_eq!((a.frame.clone(), b.frame.clone()), (Some(FrameKey::Number(101)), Some(FrameKey::Number(102))));
        assert_eq!((a.lat_deg, a.lon_deg, a.altitude_m), (38.897712, -77.036534, None));
        assert_eq!(a.sea_level, Some(SeaLevel { metres: 95.3, tag: "SRT [altitude: ...]" }));
        // 01:22:35,118,697 and ,151,997: 33.3 ms apart, to the microsecond.
        assert!((a.time_s.unwrap() - 1_569_374_555.118_697).abs() < 1e-6);
        assert!((b.time_s.unwrap() - a.time_s.unwrap() - 0.0333).abs() < 1e-6);
    }

    #[test]
    fn phantom_home_dotted_date_and_barometer() {
        let log = parse(PHANTOM, "phantom.srt");
        assert!(log.problems.is_empty(), "{:?}", log.problems);
        let a = &log.records[0];
        // Longitude first; the third value is the satellite count, the height the barometer's.
        assert_eq!((a.lat_deg, a.lon_deg, a.altitude_m), (38.897811, -77.036612, Some(64.8)));
        assert_eq!(a.time_s, Some(1_501_942_311.0));
        assert_eq!(log.records[1].time_s, Some(1_501_942_312.0));
        assert_eq!(log.records[1].frame, Some(FrameKey::Number(2)));
        // -77 and 38 are both latitudes as far as the text goes.
        assert!(log.order_unsure);
    }

    #[test]
    fn metres_suffixed_gps_reads_latitude_first() {
        let log = parse(METRES, "m.srt");
        let a = &log.records[0];
        assert_eq!((a.lat_deg, a.lon_deg, a.altitude_m), (38.897811, -77.036612, Some(36.9)));
        assert!(log.order_unsure);
    }

    #[test]
    fn a_value_beyond_ninety_degrees_settles_the_order() {
        for (text, convention) in [
            ("1\n00:00:01,000 --> 00:00:02,000\nGPS(149.025100,-20.253300,19) BAROMETER:64.8\n", "lon first"),
            ("1\n00:00:01,000 --> 00:00:02,000\nGPS(-20.253300,149.025100,0.0M) BAROMETER:36.9M\n", "lat first"),
            // Against either form's convention: the magnitude still decides.
            ("1\n00:00:01,000 --> 00:00:02,000\nGPS(-20.253300,149.025100,19) BAROMETER:64.8\n", "swapped"),
        ] {
            let log = parse(text, "far.srt");
            let a = &log.records[0];
            assert_eq!((a.lat_deg, a.lon_deg), (-20.2533, 149.0251), "{convention}");
            assert!(!log.order_unsure, "{convention}");
        }
    }

    #[test]
    fn the_committed_fixture_track() {
        let log = parse(include_str!("../../../tests/fixtures/logs/DJI_0001.SRT"), "DJI_0001.SRT");
        assert_eq!(log.records.len(), 3);
        assert_eq!(log.problems.len(), 1);
        assert_eq!(log.problems[0].line, 13);
        // `[latitude : ...]` with a space, `[altitude: ...]`, and no FrameCnt: the block index.
        let last = &log.records[2];
        assert_eq!((last.lat_deg, last.altitude_m, last.frame.clone()), (38.990103, None, Some(FrameKey::Number(4))));
        assert_eq!(last.sea_level.map(|s| s.metres), Some(120.03));
        assert!((log.records[1].time_s.unwrap() - log.records[0].time_s.unwrap() - 0.033).abs() < 1e-6);
    }
}
