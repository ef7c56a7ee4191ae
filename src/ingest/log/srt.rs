//! The SRT subtitle track DJI drones write beside their videos: one block per video frame with
//! `FrameCnt`, a date-time, and `[latitude: ...] [longitude: ...] [rel_alt: ... abs_alt: ...]`.
//! Older firmwares write `GPS(lon,lat,alt)` instead; both are read. The altitude is `rel_alt`
//! (above the take-off point), the closest a log comes to height above ground.

use std::path::Path;

use super::time::{parse_cue_time, parse_datetime};
use super::{read_text, FrameKey, LineProblem, LogError, LogRecord, ParsedLog};

/// The number after `name:` (DJI writes `latitude:` or `latitude :`), up to the next space,
/// comma or bracket.
fn value_after(text: &str, name: &str) -> Option<f64> {
    text.match_indices(name).find_map(|(at, _)| {
        let rest = text[at + name.len()..].trim_start().strip_prefix(':')?.trim_start();
        let end = rest.find(|c: char| c.is_whitespace() || c == ']' || c == ',').unwrap_or(rest.len());
        rest[..end].parse().ok()
    })
}

/// `GPS(lon, lat, alt)` of older DJI tracks.
fn legacy_gps(text: &str) -> Option<(f64, f64, Option<f64>)> {
    let start = text.find("GPS(")? + 4;
    let end = start + text[start..].find(')')?;
    let parts: Vec<f64> =
        text[start..end].split(',').map(|p| p.trim().trim_end_matches('M').parse()).collect::<Result<_, _>>().ok()?;
    match parts.as_slice() {
        [lon, lat] => Some((*lat, *lon, None)),
        [lon, lat, alt] => Some((*lat, *lon, Some(*alt))),
        _ => None,
    }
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
            Ok(record) => log.records.push(record),
            Err(reason) => log.problems.push(LineProblem { file: file.to_string(), line: line_number, reason }),
        }
    }
    log
}

fn parse_block(block: &[&str], line_number: usize) -> Result<LogRecord, String> {
    let index: Option<u64> = block.first().and_then(|l| l.trim().trim_start_matches('\u{feff}').parse().ok());
    let cue = block.iter().find(|l| l.contains("-->")).ok_or("no cue time line (`00:00:00,000 --> ...`)")?;
    let cue_start = cue.split("-->").next().and_then(parse_cue_time).ok_or_else(|| format!("bad cue time {cue:?}"))?;
    let body = block.join(" ");
    // `FrameCnt: 12,` or `FrameCnt : 12`
    let frame_count = body.find("FrameCnt").and_then(|p| {
        body[p + 8..].trim_start_matches([' ', ':']).split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
    });
    let datetime = block.iter().find_map(|l| {
        let plain = strip_tags(l);
        let trimmed = plain.trim();
        trimmed.get(..23).and_then(parse_datetime).or_else(|| trimmed.get(..19).and_then(parse_datetime))
    });
    let (lat, lon, altitude) = match (value_after(&body, "latitude"), value_after(&body, "longitude")) {
        (Some(lat), Some(lon)) => (lat, lon, value_after(&body, "rel_alt").or_else(|| value_after(&body, "altitude"))),
        _ => legacy_gps(&body).ok_or("no [latitude: ...] [longitude: ...] or GPS(...) fields")?,
    };
    Ok(LogRecord {
        line: line_number,
        time_s: Some(datetime.unwrap_or(cue_start)),
        lat_deg: lat,
        lon_deg: lon,
        altitude_m: altitude,
        yaw_deg: value_after(&body, "gb_yaw").or_else(|| value_after(&body, "yaw")),
        frame: frame_count.or(index).map(FrameKey::Number),
    })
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

    #[test]
    fn the_committed_fixture_track() {
        let log = parse(include_str!("../../../tests/fixtures/logs/DJI_0001.SRT"), "DJI_0001.SRT");
        assert_eq!(log.records.len(), 3);
        assert_eq!(log.problems.len(), 1);
        assert_eq!(log.problems[0].line, 13);
        // `[latitude : ...]` with a space, `[altitude: ...]`, and no FrameCnt: the block index.
        let last = &log.records[2];
        assert_eq!(
            (last.lat_deg, last.altitude_m, last.frame.clone()),
            (38.990103, Some(120.03), Some(FrameKey::Number(4)))
        );
        assert!((log.records[1].time_s.unwrap() - log.records[0].time_s.unwrap() - 0.033).abs() < 1e-6);
    }
}
