//! Geotagged JPEG folders: each image's EXIF GPS latitude, longitude and altitude (above sea
//! level, as EXIF defines it), its `DateTimeOriginal` (with `SubSecTimeOriginal` and
//! `OffsetTimeOriginal` when present) and its `GPSImgDirection` as yaw, read with the
//! `kamadak-exif` crate; and, where a DJI drone wrote them in the XMP packet, the height above
//! take-off and the gimbal's heading and tilt ([`super::xmp`]). The lens tags the ingest sizes
//! frames by are read in [`crate::ingest::lens::LensTags::of`].

use std::io::BufReader;
use std::path::{Path, PathBuf};

use exif::{Exif, In, Tag, Value};

use super::time::parse_datetime;
use super::xmp::{self, DjiTags};
use super::{FrameKey, LineProblem, LogError, LogRecord, ParsedLog, SeaLevel};

/// Image files of a folder (png, jpg, jpeg, tif, tiff), sorted by name.
///
/// # Errors
/// The folder cannot be listed.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, LogError> {
    let entries = std::fs::read_dir(dir).map_err(|source| LogError::Io { path: dir.to_path_buf(), source })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && matches!(
                    p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).as_deref(),
                    Some("png" | "jpg" | "jpeg" | "tif" | "tiff")
                )
        })
        .collect();
    files.sort();
    Ok(files)
}

fn rationals(exif: &Exif, tag: Tag) -> Option<Vec<f64>> {
    match &exif.get_field(tag, In::PRIMARY)?.value {
        Value::Rational(values) => Some(values.iter().map(|r| r.to_f64()).collect()),
        _ => None,
    }
}

fn ascii(exif: &Exif, tag: Tag) -> Option<String> {
    match &exif.get_field(tag, In::PRIMARY)?.value {
        Value::Ascii(values) => {
            values.first().map(|v| String::from_utf8_lossy(v).trim_end_matches('\0').trim().to_string())
        }
        _ => None,
    }
}

fn degrees(exif: &Exif, value: Tag, reference: Tag, negative: char) -> Result<f64, String> {
    let parts = rationals(exif, value).ok_or_else(|| format!("no {value}"))?;
    let [d, m, s] = parts.as_slice() else {
        return Err(format!("{value} has {} values, expected 3", parts.len()));
    };
    let sign = match ascii(exif, reference).as_deref().and_then(|r| r.chars().next()) {
        Some(c) if c.eq_ignore_ascii_case(&negative) => -1.0,
        _ => 1.0,
    };
    Ok(sign * (d + m / 60.0 + s / 3600.0))
}

/// The time an image was taken, epoch seconds, from its EXIF; `None` without `DateTimeOriginal`.
pub fn capture_time(exif: &Exif) -> Option<f64> {
    let base = ascii(exif, Tag::DateTimeOriginal)?;
    let offset = ascii(exif, Tag::OffsetTimeOriginal).unwrap_or_default();
    let mut time = parse_datetime(&format!("{base}{offset}"))?;
    if let Some(sub) =
        ascii(exif, Tag::SubSecTimeOriginal).filter(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))
    {
        time += sub.parse::<f64>().ok()? / 10f64.powi(sub.len() as i32);
    }
    Some(time)
}

/// [`capture_time`], and the offset from UTC `OffsetTimeOriginal` gives it, seconds (`None`:
/// the camera's clock, zone unknown).
pub fn capture_time_zoned(exif: &Exif) -> Option<(f64, Option<f64>)> {
    let time = capture_time(exif)?;
    let offset = ascii(exif, Tag::OffsetTimeOriginal).filter(|o| !o.is_empty()).and_then(|offset| {
        let base = ascii(exif, Tag::DateTimeOriginal)?;
        Some(parse_datetime(&base)? - parse_datetime(&format!("{base}{offset}"))?)
    });
    Some((time, offset))
}

/// The EXIF of an image file, if it has any.
pub fn read_exif(path: &Path) -> Result<Option<Exif>, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    // Leniently, as exiftool and Pillow read: a writer's overlapping or repeated IFD offsets
    // cost the fields they garble, not the GPS and time tags that are intact.
    match exif::Reader::new().continue_on_error(true).read_from_container(&mut BufReader::new(file)) {
        Ok(exif) => Ok(Some(exif)),
        Err(exif::Error::PartialResult(partial)) => Ok(Some(partial.into_inner().0)),
        Err(exif::Error::NotFound(_)) => Ok(None),
        Err(e) => Err(format!("EXIF: {e}")),
    }
}

/// A log record from one image's EXIF and the DJI properties of its XMP packet. DJI's
/// `RelativeAltitude` is the height; without it the altitude is above sea level (EXIF's
/// `GPSAltitude`, or DJI's `AbsoluteAltitude`). The camera's heading is DJI's `GimbalYawDegree`,
/// else EXIF's `GPSImgDirection`, else the aircraft's `FlightYawDegree`.
pub fn record_from_exif(exif: &Exif, dji: Option<&DjiTags>, index: usize, name: &str) -> Result<LogRecord, String> {
    let dji = dji.copied().unwrap_or_default();
    let exif_position = degrees(exif, Tag::GPSLatitude, Tag::GPSLatitudeRef, 'S')
        .and_then(|lat| Ok((lat, degrees(exif, Tag::GPSLongitude, Tag::GPSLongitudeRef, 'W')?)));
    let (lat, lon) = match (exif_position, dji.lat_deg, dji.lon_deg) {
        (Ok(position), _, _) => position,
        (Err(_), Some(lat), Some(lon)) => (lat, lon),
        (Err(reason), _, _) => return Err(reason),
    };
    let gps_altitude = rationals(exif, Tag::GPSAltitude).and_then(|v| v.first().copied()).map(|a| {
        let below = matches!(exif.get_field(Tag::GPSAltitudeRef, In::PRIMARY).map(|f| &f.value), Some(Value::Byte(b)) if b.first() == Some(&1));
        if below {
            -a
        } else {
            a
        }
    });
    let sea_level = match (gps_altitude, dji.absolute_altitude_m) {
        (Some(metres), _) => Some(SeaLevel { metres, tag: "EXIF GPSAltitude" }),
        (None, Some(metres)) => Some(SeaLevel { metres, tag: "XMP drone-dji:AbsoluteAltitude" }),
        (None, None) => None,
    };
    let yaw = dji
        .gimbal_yaw_deg
        .or_else(|| rationals(exif, Tag::GPSImgDirection).and_then(|v| v.first().copied()))
        .or(dji.flight_yaw_deg);
    Ok(LogRecord {
        altitude_m: dji.relative_altitude_m,
        sea_level: dji.relative_altitude_m.is_none().then_some(sea_level).flatten(),
        yaw_deg: yaw,
        pitch_deg: dji.gimbal_pitch_deg,
        frame: Some(FrameKey::File(name.to_string())),
        ..LogRecord::at(index + 1, Some(capture_time(exif).ok_or("no DateTimeOriginal")?), lat, lon)
    })
}

/// Reads the geotags of every image of a folder (EXIF, and the XMP packet's DJI properties);
/// images without usable tags are problems.
///
/// # Errors
/// The folder cannot be listed.
pub fn read(dir: &Path) -> Result<ParsedLog, LogError> {
    let mut log = ParsedLog::default();
    for (index, path) in image_files(dir)?.iter().enumerate() {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let problem = |reason: String| LineProblem { file: path.display().to_string(), line: 0, reason };
        let dji = match xmp::read_file(path) {
            Ok(dji) => dji,
            Err(reason) => {
                log.problems.push(problem(reason));
                continue;
            }
        };
        match read_exif(path) {
            Ok(Some(exif)) => match record_from_exif(&exif, dji.as_ref(), index, &name) {
                Ok(record) => log.records.push(record),
                Err(reason) => log.problems.push(problem(reason)),
            },
            Ok(None) => log.problems.push(problem("no EXIF".into())),
            Err(reason) => log.problems.push(problem(reason)),
        }
    }
    Ok(log)
}

/// A log record from the bytes of an image file (as [`read`] does for a file).
pub fn record_from_bytes(bytes: &[u8], index: usize, name: &str) -> Result<LogRecord, String> {
    let exif =
        exif::Reader::new().read_from_container(&mut std::io::Cursor::new(bytes)).map_err(|e| format!("EXIF: {e}"))?;
    let head = &bytes[..bytes.len().min(xmp::READ_LIMIT as usize)];
    let dji = xmp::from_bytes(head)?;
    record_from_exif(&exif, dji.as_ref(), index, name)
}
