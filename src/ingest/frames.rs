//! The frames of a flight: pairing each image file with its log record (by name or by EXIF
//! time), and turning each image into a dataset frame (the dataset camera's footprint, by the
//! lens, turned to face the direction of travel).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::lens::{scaled_size, Uncovered};
use super::log::exif::{capture_time_zoned, read_exif};
use super::log::{ClockZone, FrameKey, LineProblem, LogRecord};
use super::Matching;
use crate::camera::Camera;
use crate::geo::MapPoint;

/// The trailing number of a file stem (`DJI_0001_frame_000123` -> 123).
fn trailing_number(name: &str) -> Option<u64> {
    let stem = Path::new(name).file_stem()?.to_string_lossy().into_owned();
    let digits: String = stem.chars().rev().take_while(char::is_ascii_digit).collect();
    let digits: String = digits.chars().rev().collect();
    digits.parse().ok()
}

/// A frame as the dataset stores it.
pub(super) struct Converted {
    pub png: Vec<u8>,
    pub outside_pixels: i32,
    pub rotated: bool,
}

/// One frame matched to its record, with the position projected into the map.
pub(super) struct Matched {
    pub file: PathBuf,
    pub record: LogRecord,
    pub position: MapPoint,
}

fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// The clocks of a match by time: the log's, and the hours a camera's local clock is ahead of
/// UTC (`--utc-offset-h`).
#[derive(Debug, Clone, Copy)]
pub(super) struct Clocks {
    pub log: ClockZone,
    pub utc_offset_h: Option<f64>,
}

/// What matching found: the pairs in time order, the unmatched files, (by time) the smallest
/// signed gap from a frame's EXIF time to its nearest log time in seconds (what
/// `--time-offset-s` should add to align them), and the frames whose local EXIF clock could not
/// be put on the log's UTC one.
pub(super) struct Matches {
    pub matched: Vec<Matched>,
    pub unmatched: usize,
    pub nearest_gap_s: Option<f64>,
    pub zoneless: usize,
}

/// Pairs frame files with records. By time, a frame's EXIF clock is put on the log's: a UTC time
/// (with `OffsetTimeOriginal`) back on a local log's clock, a camera's local time onto a UTC log's
/// with `--utc-offset-h` (without it the frame is unmatched and counted in `zoneless`).
pub(super) fn match_frames(
    files: &[PathBuf],
    records: &[(LogRecord, MapPoint)],
    matching: Matching,
    tolerance_s: f64,
    clocks: Clocks,
    problems: &mut Vec<LineProblem>,
) -> Matches {
    let mut zoneless = 0;
    let mut used = BTreeSet::new();
    let mut matched = Vec::new();
    let mut unmatched = 0;
    let mut nearest_gap: Option<f64> = None;
    let by_name: BTreeMap<String, usize> = records
        .iter()
        .enumerate()
        .filter_map(|(i, (r, _))| match &r.frame {
            Some(FrameKey::File(name)) => Some((file_name(Path::new(name)), i)),
            Some(FrameKey::Number(n)) => Some((format!("#{n}"), i)),
            None => None,
        })
        .collect();
    let mut times: Vec<(f64, usize)> =
        records.iter().enumerate().filter_map(|(i, (r, _))| r.time_s.map(|t| (t, i))).collect();
    times.sort_by(|a, b| a.0.total_cmp(&b.0));
    for file in files {
        let name = file_name(file);
        let found = match matching {
            Matching::Name => by_name
                .get(&name)
                .or_else(|| trailing_number(&name).and_then(|n| by_name.get(&format!("#{n}"))))
                .copied()
                .ok_or_else(|| "no log record names it".to_string()),
            Matching::Time => match read_exif(file) {
                Ok(Some(exif)) => {
                    match capture_time_zoned(&exif).map(|(t, offset)| match (clocks.log, offset, clocks.utc_offset_h) {
                        (ClockZone::Local, Some(offset), _) => Some(t + offset),
                        (ClockZone::Utc, None, Some(hours)) => Some(t - hours * 3600.0),
                        (ClockZone::Utc, None, None) => None,
                        _ => Some(t),
                    }) {
                        Some(None) => {
                            zoneless += 1;
                            Err("its EXIF time is the camera's local clock (no OffsetTimeOriginal) and the log's is UTC: \
                             pass --utc-offset-h"
                            .into())
                        }
                        Some(Some(t)) => {
                            let at = times.partition_point(|(time, _)| *time < t);
                            let nearest = [at.checked_sub(1), Some(at)]
                                .into_iter()
                                .flatten()
                                .filter_map(|i| times.get(i))
                                .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()));
                            if let Some((time, _)) = nearest {
                                let gap = t - time;
                                if nearest_gap.is_none_or(|g| gap.abs() < g.abs()) {
                                    nearest_gap = Some(gap);
                                }
                            }
                            match nearest {
                                Some((time, i)) if (time - t).abs() <= tolerance_s => Ok(*i),
                                Some((time, _)) => Err(format!("nearest log record is {:.3} s away", (time - t).abs())),
                                None => Err("the log has no time stamps".into()),
                            }
                        }
                        None => Err("no EXIF DateTimeOriginal to match by time".into()),
                    }
                }
                Ok(None) => Err("no EXIF time stamp to match by time".into()),
                Err(reason) => Err(reason),
            },
        };
        match found {
            Ok(i) if used.insert(i) => {
                let (record, position) = records[i].clone();
                matched.push(Matched { file: file.clone(), record, position });
            }
            Ok(i) => {
                unmatched += 1;
                problems.push(LineProblem {
                    file: file.display().to_string(),
                    line: records[i].0.line,
                    reason: "its log record is already taken by another frame".into(),
                });
            }
            Err(reason) => {
                unmatched += 1;
                problems.push(LineProblem { file: file.display().to_string(), line: 0, reason });
            }
        }
    }
    matched.sort_by(|a, b| a.record.time_s.unwrap_or(0.0).total_cmp(&b.record.time_s.unwrap_or(0.0)));
    Matches { matched, unmatched, nearest_gap_s: nearest_gap, zoneless }
}

/// The part of `image` the dataset's camera sees from the same pose (see [`super::lens`]),
/// turned by `turn_deg` (counter-clockwise) so its top faces the direction of travel. Returns
/// the frame and the pixels that fell outside the photo (black).
///
/// # Errors
/// The photo does not hold the footprint: what each sees at `altitude_m`.
pub(super) fn convert(
    image: &RgbImage,
    camera: &Camera,
    lens_hfov_deg: f64,
    altitude_m: f64,
    turn_deg: f64,
) -> Result<(RgbImage, i32), Uncovered> {
    let scaled = fit(image, camera, lens_hfov_deg, altitude_m)?;
    Ok(window(&scaled, camera, turn_deg))
}

/// The first half of [`convert`]: the photo scaled so the footprint is the camera's frame
/// width. A photo already at that scale is returned as it is, so fitting twice changes nothing.
///
/// # Errors
/// As [`convert`].
pub(super) fn fit(
    image: &RgbImage,
    camera: &Camera,
    lens_hfov_deg: f64,
    altitude_m: f64,
) -> Result<RgbImage, Uncovered> {
    let (w, h) = scaled_size(image.width(), image.height(), lens_hfov_deg, camera, altitude_m)?;
    Ok(if (w, h) == image.dimensions() {
        image.clone()
    } else {
        image::imageops::resize(image, w, h, image::imageops::FilterType::CatmullRom)
    })
}

/// The second half of [`convert`]: the camera's frame from the centre of `scaled`, turned by
/// `turn_deg` about it.
fn window(scaled: &RgbImage, camera: &Camera, turn_deg: f64) -> (RgbImage, i32) {
    let (sw, sh) = scaled.dimensions();
    if turn_deg.abs() < 0.5 {
        let (x, y) = ((sw - camera.width_px.min(sw)) / 2, (sh - camera.height_px.min(sh)) / 2);
        return (image::imageops::crop_imm(scaled, x, y, camera.width_px, camera.height_px).to_image(), 0);
    }
    // Output offset (right, up) from the centre -> source offset, rotated by `turn_deg`.
    let (sin, cos) = turn_deg.to_radians().sin_cos();
    let (cx, cy) = ((camera.width_px as f64 - 1.0) / 2.0, (camera.height_px as f64 - 1.0) / 2.0);
    let (scx, scy) = ((sw as f64 - 1.0) / 2.0, (sh as f64 - 1.0) / 2.0);
    let (max_x, max_y) = ((sw - 1) as f64, (sh - 1) as f64);
    let mut out = RgbImage::new(camera.width_px, camera.height_px);
    let mut outside = 0;
    for (x, y, px) in out.enumerate_pixels_mut() {
        let (right, up) = (x as f64 - cx, cy - y as f64);
        let (sr, su) = (right * cos - up * sin, right * sin + up * cos);
        let (sx, sy) = (scx + sr, scy - su);
        // A hair of slack, so an exact half turn does not lose its edges to rounding.
        if sx < -1e-6 || sy < -1e-6 || sx > max_x + 1e-6 || sy > max_y + 1e-6 {
            outside += 1;
            continue;
        }
        let (sx, sy) = (sx.clamp(0.0, max_x), sy.clamp(0.0, max_y));
        let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(sw - 1), (y0 + 1).min(sh - 1));
        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
        let sample = |xx, yy| scaled.get_pixel(xx, yy).0;
        let (a, b, c, d) = (sample(x0, y0), sample(x1, y0), sample(x0, y1), sample(x1, y1));
        for ch in 0..3 {
            let top = a[ch] as f64 * (1.0 - fx) + b[ch] as f64 * fx;
            let bottom = c[ch] as f64 * (1.0 - fx) + d[ch] as f64 * fx;
            px.0[ch] = (top * (1.0 - fy) + bottom * fy).round() as u8;
        }
    }
    (out, outside)
}

pub(super) fn wrap_deg(angle: f64) -> f64 {
    let a = angle.rem_euclid(360.0);
    if a > 180.0 {
        a - 360.0
    } else {
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_numbers_come_from_the_end_of_the_stem() {
        assert_eq!(trailing_number("DJI_0001_frame_000123.jpg"), Some(123));
        assert_eq!(trailing_number("frame.png"), None);
    }

    #[test]
    fn conversion_crops_to_16_9_and_turns_about_the_centre() {
        let camera = Camera { hfov_deg: 80.0, width_px: 32, height_px: 18 };
        // 64x64 with the camera's lens: scaled to 32x32, its middle 32x18 kept.
        let image = RgbImage::from_fn(64, 64, |x, _| image::Rgb([(x * 4) as u8, 0, 0]));
        let (out, outside) = convert(&image, &camera, 80.0, 80.0, 0.0).unwrap();
        assert_eq!((out.width(), out.height(), outside), (32, 18, 0));
        // A half turn maps left to right: the red ramp reverses.
        let ramp = RgbImage::from_fn(32, 18, |x, _| image::Rgb([(x * 8) as u8, 0, 0]));
        let (turned, outside) = convert(&ramp, &camera, 80.0, 80.0, 180.0).unwrap();
        assert_eq!(outside, 0);
        assert_eq!(turned.get_pixel(0, 9).0[0], ramp.get_pixel(31, 9).0[0]);
        let (_, outside) = convert(&ramp, &camera, 80.0, 80.0, 90.0).unwrap();
        assert!(outside > 0);
    }

    #[test]
    fn a_wide_lens_gives_the_footprint_and_room_to_turn_in() {
        let camera = Camera { hfov_deg: 80.0, width_px: 32, height_px: 18 };
        // A lens whose footprint tangent is twice the camera's: the middle half of the photo.
        let wide = 2.0 * (2.0 * 40f64.to_radians().tan()).atan().to_degrees();
        let photo = RgbImage::from_fn(128, 96, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let (out, outside) = convert(&photo, &camera, wide, 80.0, 0.0).unwrap();
        assert_eq!(outside, 0);
        // Scaled to 64x48: the frame's left edge is photo column 32 (scaled 16).
        assert!((i32::from(out.get_pixel(0, 0).0[0]) - 33).abs() <= 2, "{:?}", out.get_pixel(0, 0));
        assert!((i32::from(out.get_pixel(0, 0).0[1]) - 30).abs() <= 2, "{:?}", out.get_pixel(0, 0));
        // A quarter turn stays inside the photo.
        assert_eq!(convert(&photo, &camera, wide, 80.0, 90.0).unwrap().1, 0);
        // A lens narrower than the camera's is refused.
        assert!(convert(&photo, &camera, 60.0, 80.0, 0.0).is_err());
    }
}
