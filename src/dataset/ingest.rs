//! Ingesting a real flight: a flight log plus its camera frames become a route of the same
//! tables as rendered routes. Frames are matched to log records (by name or by time), the track
//! is cleaned, positions are projected into the map's CRS, frames are centre-cropped to 16:9,
//! resized to the dataset's frame size and turned to face the direction of travel, and the
//! route is labelled like a rendered one. A new dataset gets its own classes; `append` adds
//! the route to an existing dataset and re-runs class assignment over all its frames.
//! Everything is written through a staging directory: a failure changes nothing.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use image::RgbImage;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::build::{encode_png, file_entries_with, Staging};
use super::classes::{kmeans, Classes};
use super::labels::label_route;
use super::manifest::{sha256_file, Counts, ImageInfo, Manifest, SourceMap, ToolInfo};
use super::split::SplitRule;
use super::tables::{self, FRAMES_ROW_GROUP};
use super::{
    Augmentation, DatasetError, FrameRecord, RouteRecord, Source, Split, CLASSES_FILE, FRAMES_FILE, MANIFEST_FILE,
    PREVIEW_FILE, ROUTES_FILE,
};
use crate::camera::Camera;
use crate::geo::{LatLon, MapPoint, OpenOptions, Orthophoto};
use crate::route::log::clean::{clean, CleanOptions, CleanReport};
use crate::route::log::csv::CsvOptions;
use crate::route::log::exif::{capture_time, image_files, read_exif};
use crate::route::log::{self, FrameKey, LineProblem, LogFormat, LogRecord};
use crate::route::Preset;

/// How frames find their log record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Matching {
    /// The record's file name (CSV) or frame number (SRT `FrameCnt`, matched to the trailing
    /// number of the file stem).
    Name,
    /// The nearest record in time to the frame's EXIF `DateTimeOriginal`, within a tolerance.
    Time,
}

/// What to ingest and how.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    pub log: PathBuf,
    /// `None`: from the path (folder: EXIF, `.srt`: SRT, else CSV).
    pub format: Option<LogFormat>,
    /// The frames' folder (for EXIF folders, the log folder itself).
    pub frames: PathBuf,
    pub map: PathBuf,
    pub crs_override: Option<String>,
    pub out: PathBuf,
    pub append: bool,
    pub overwrite: bool,
    /// `None`: by name when the log names frames, else by time.
    pub matching: Option<Matching>,
    pub tolerance_s: f64,
    /// Added to every log time before matching by time (a log clock in another zone).
    pub time_offset_s: f64,
    pub csv: CsvOptions,
    pub clean: CleanOptions,
    /// Keep only frames at least this far from the previous kept frame, metres.
    pub resample_m: Option<f64>,
    /// Altitude above ground for logs that carry none, metres.
    pub altitude_m: Option<f64>,
    pub split: Split,
    /// Classes of a new dataset (at most one per frame).
    pub classes: usize,
    /// Camera of a new dataset (its frame size is what frames are resized to).
    pub camera: Camera,
    pub seed: u64,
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

/// What an ingest did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IngestSummary {
    pub format: LogFormat,
    pub matching: Option<Matching>,
    /// Unparseable lines, unreadable images, unmatched frames: each named.
    pub problems: Vec<LineProblem>,
    /// Entries of the log that could not be parsed (the first of `problems`).
    pub log_problems: usize,
    pub cleaning: CleanReport,
    pub off_map: usize,
    pub frame_files: usize,
    pub unmatched_frames: usize,
    pub unreadable_frames: usize,
    pub resampled_out: usize,
    pub route_id: i32,
    pub frames: usize,
    pub rotated_frames: usize,
    pub length_m: f64,
    pub dataset_routes: usize,
    pub dataset_frames: u64,
}

fn invalid(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Invalid { path: path.to_path_buf(), reason: reason.into() }
}

/// The trailing number of a file stem (`DJI_0001_frame_000123` -> 123).
fn trailing_number(name: &str) -> Option<u64> {
    let stem = Path::new(name).file_stem()?.to_string_lossy().into_owned();
    let digits: String = stem.chars().rev().take_while(char::is_ascii_digit).collect();
    let digits: String = digits.chars().rev().collect();
    digits.parse().ok()
}

/// A frame as the dataset stores it.
struct Converted {
    png: Vec<u8>,
    outside_pixels: i32,
    rotated: bool,
}

/// One frame matched to its record, with the position projected into the map.
struct Matched {
    file: PathBuf,
    record: LogRecord,
    position: MapPoint,
}

fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Pairs frame files with records; returns the pairs in time order and the unmatched files.
fn match_frames(
    files: &[PathBuf],
    records: &[(LogRecord, MapPoint)],
    matching: Matching,
    tolerance_s: f64,
    problems: &mut Vec<LineProblem>,
) -> (Vec<Matched>, usize) {
    let mut used = BTreeSet::new();
    let mut matched = Vec::new();
    let mut unmatched = 0;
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
                Ok(Some(exif)) => match capture_time(&exif) {
                    Some(t) => {
                        let at = times.partition_point(|(time, _)| *time < t);
                        let nearest = [at.checked_sub(1), Some(at)]
                            .into_iter()
                            .flatten()
                            .filter_map(|i| times.get(i))
                            .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()));
                        match nearest {
                            Some((time, i)) if (time - t).abs() <= tolerance_s => Ok(*i),
                            Some((time, _)) => Err(format!("nearest log record is {:.3} s away", (time - t).abs())),
                            None => Err("the log has no time stamps".into()),
                        }
                    }
                    None => Err("no EXIF DateTimeOriginal to match by time".into()),
                },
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
    (matched, unmatched)
}

/// Centre-crops to the camera's aspect, resizes to its size, and turns the view by `turn_deg`
/// (counter-clockwise) so its top faces the direction of travel. Returns the frame and the
/// pixels that fell outside the source (black).
fn convert(image: &RgbImage, camera: &Camera, turn_deg: f64) -> (RgbImage, i32) {
    let (w, h) = (image.width(), image.height());
    let aspect = camera.width_px as f64 / camera.height_px as f64;
    let (cw, ch) = if w as f64 / h as f64 > aspect {
        (((h as f64 * aspect).round() as u32).clamp(1, w), h)
    } else {
        (w, ((w as f64 / aspect).round() as u32).clamp(1, h))
    };
    let cropped = image::imageops::crop_imm(image, (w - cw) / 2, (h - ch) / 2, cw, ch).to_image();
    let sized = if (cw, ch) == (camera.width_px, camera.height_px) {
        cropped
    } else {
        image::imageops::resize(&cropped, camera.width_px, camera.height_px, image::imageops::FilterType::CatmullRom)
    };
    if turn_deg.abs() < 0.5 {
        return (sized, 0);
    }
    // Output offset (right, up) from the centre -> source offset, rotated by `turn_deg`.
    let (sin, cos) = turn_deg.to_radians().sin_cos();
    let (cx, cy) = ((camera.width_px as f64 - 1.0) / 2.0, (camera.height_px as f64 - 1.0) / 2.0);
    let mut out = RgbImage::new(camera.width_px, camera.height_px);
    let mut outside = 0;
    for (x, y, px) in out.enumerate_pixels_mut() {
        let (right, up) = (x as f64 - cx, cy - y as f64);
        let (sr, su) = (right * cos - up * sin, right * sin + up * cos);
        let (sx, sy) = (cx + sr, cy - su);
        let (max_x, max_y) = ((camera.width_px - 1) as f64, (camera.height_px - 1) as f64);
        // A hair of slack, so an exact half turn does not lose its edges to rounding.
        if sx < -1e-6 || sy < -1e-6 || sx > max_x + 1e-6 || sy > max_y + 1e-6 {
            outside += 1;
            continue;
        }
        let (sx, sy) = (sx.clamp(0.0, max_x), sy.clamp(0.0, max_y));
        let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(camera.width_px - 1), (y0 + 1).min(camera.height_px - 1));
        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
        let sample = |xx, yy| sized.get_pixel(xx, yy).0;
        let (a, b, c, d) = (sample(x0, y0), sample(x1, y0), sample(x0, y1), sample(x1, y1));
        for ch in 0..3 {
            let top = a[ch] as f64 * (1.0 - fx) + b[ch] as f64 * fx;
            let bottom = c[ch] as f64 * (1.0 - fx) + d[ch] as f64 * fx;
            px.0[ch] = (top * (1.0 - fy) + bottom * fy).round() as u8;
        }
    }
    (out, outside)
}

fn wrap_deg(angle: f64) -> f64 {
    let a = angle.rem_euclid(360.0);
    if a > 180.0 {
        a - 360.0
    } else {
        a
    }
}

/// Ingests a flight as `options` says.
///
/// # Errors
/// Unreadable log, map or dataset; a log off the map; no frame matched; an existing output
/// without `overwrite` (or a missing one with `append`); I/O.
pub fn ingest(options: &IngestOptions, progress: &ProgressBar) -> Result<IngestSummary, DatasetError> {
    if options.append && !options.out.join(MANIFEST_FILE).exists() {
        return Err(invalid(&options.out, "--append needs an existing dataset here"));
    }
    if !options.append && options.out.exists() && !options.overwrite {
        return Err(DatasetError::OutputExists { path: options.out.clone() });
    }
    if !(options.tolerance_s.is_finite() && options.tolerance_s >= 0.0) {
        return Err(invalid(&options.log, "the time tolerance must be >= 0 s"));
    }
    let format = options.format.unwrap_or_else(|| LogFormat::detect(&options.log));
    let parsed = match format {
        LogFormat::Csv => log::csv::read(&options.log, &options.csv),
        LogFormat::Srt => log::srt::read(&options.log),
        LogFormat::Exif => log::exif::read(&options.log),
    }
    .map_err(|e| invalid(&options.log, e.to_string()))?;
    let mut problems = parsed.problems;
    let log_problems = problems.len();
    let (mut records, cleaning) = clean(parsed.records, &options.clean);
    for record in &mut records {
        if let Some(t) = record.time_s.as_mut() {
            *t += options.time_offset_s;
        }
    }

    let map = Orthophoto::open(&options.map, &OpenOptions { crs_override: options.crs_override.clone() })?;
    let lat_lons: Vec<LatLon> = records.iter().map(|r| LatLon { lat_deg: r.lat_deg, lon_deg: r.lon_deg }).collect();
    let positions = map.georef.from_wgs84(&lat_lons)?;
    let mut on_map: Vec<(LogRecord, MapPoint)> = Vec::with_capacity(records.len());
    let mut off_map = 0;
    for (record, position) in records.into_iter().zip(positions) {
        if position.is_finite() && map.georef.contains(position) {
            on_map.push((record, position));
        } else {
            off_map += 1;
        }
    }
    if on_map.is_empty() {
        return Err(invalid(
            &options.log,
            format!(
                "no usable record falls on the map {} ({off_map} off the map, {} dropped by cleaning)",
                options.map.display(),
                cleaning.input - cleaning.kept
            ),
        ));
    }

    let files = image_files(&options.frames).map_err(|e| invalid(&options.frames, e.to_string()))?;
    let names_frames = on_map.iter().any(|(r, _)| r.frame.is_some());
    let matching = match format {
        LogFormat::Exif => Matching::Name,
        _ => options.matching.unwrap_or(if names_frames { Matching::Name } else { Matching::Time }),
    };
    let (mut matched, unmatched_frames) = match_frames(&files, &on_map, matching, options.tolerance_s, &mut problems);
    let mut resampled_out = 0;
    if let Some(spacing) = options.resample_m {
        let mut kept: Vec<Matched> = Vec::with_capacity(matched.len());
        for m in matched {
            if kept.last().is_none_or(|last| last.position.distance_to(m.position) >= spacing) {
                kept.push(m);
            } else {
                resampled_out += 1;
            }
        }
        matched = kept;
    }

    // Existing dataset (append) or a new one: its camera, classes count, seed, map.
    let existing = if options.append { Some(Manifest::read(&options.out)?) } else { None };
    let camera = existing.as_ref().map_or(options.camera, |m| m.preset.camera);
    if let Some(manifest) = &existing {
        let (sha, _) = sha256_file(&options.map)?;
        if sha != manifest.source_map.sha256 {
            return Err(invalid(
                &options.map,
                format!("not the dataset's map (sha256 {sha}, the manifest records {})", manifest.source_map.sha256),
            ));
        }
    }

    // Decode and convert the frames in parallel; unreadable ones are reported and dropped.
    progress.set_length(matched.len() as u64);
    let decoded: Vec<Result<RgbImage, String>> = matched
        .par_iter()
        .map(|m| {
            let image = image::open(&m.file).map(|i| i.to_rgb8()).map_err(|e| format!("unreadable image: {e}"));
            progress.inc(1);
            image
        })
        .collect();
    let mut unreadable_frames = 0;
    let mut frames: Vec<(Matched, RgbImage)> = Vec::with_capacity(matched.len());
    for (m, image) in matched.into_iter().zip(decoded) {
        match image {
            Ok(image) if image.width() > 0 && image.height() > 0 => frames.push((m, image)),
            Ok(_) | Err(_) => {
                unreadable_frames += 1;
                problems.push(LineProblem {
                    file: m.file.display().to_string(),
                    line: 0,
                    reason: "unreadable or empty image".into(),
                });
            }
        }
    }
    if frames.len() < 2 {
        return Err(invalid(
            &options.frames,
            format!(
                "{} usable frame(s) after matching ({} of {} files unmatched, {unreadable_frames} unreadable); a route needs at least 2",
                frames.len(),
                unmatched_frames,
                files.len()
            ),
        ));
    }
    let default_altitude = options.altitude_m.filter(|a| a.is_finite() && *a > 0.0);
    if frames.iter().any(|(m, _)| m.record.altitude_m.is_none_or(|a| a <= 0.0)) && default_altitude.is_none() {
        return Err(invalid(&options.log, "some records carry no positive altitude above ground; pass --altitude-m"));
    }

    // Track headings and speeds, then the frames as the dataset stores them.
    let n = frames.len();
    let positions: Vec<MapPoint> = frames.iter().map(|(m, _)| m.position).collect();
    let times: Vec<f64> = frames.iter().map(|(m, _)| m.record.time_s.unwrap_or(0.0)).collect();
    let leg = |i: usize| if i + 1 < n { (i, i + 1) } else { (n - 2, n - 1) };
    let headings: Vec<f64> = (0..n)
        .map(|i| {
            let (a, b) = leg(i);
            positions[a].bearing_to_deg(positions[b])
        })
        .collect();
    let speeds: Vec<f64> = (0..n)
        .map(|i| {
            let (a, b) = leg(i);
            positions[a].distance_to(positions[b]) / (times[b] - times[a]).max(1e-6)
        })
        .collect();
    let converted: Vec<Converted> = frames
        .par_iter()
        .enumerate()
        .map(|(i, (m, image))| {
            let turn = m.record.yaw_deg.map_or(0.0, |yaw| wrap_deg(headings[i] - (90.0 - yaw)));
            let (frame, outside) = convert(image, &camera, turn);
            let mut png = Vec::new();
            encode_png(frame.as_raw(), &camera, &mut png)
                .map_err(|e| DatasetError::Encode { frame_id: i as i64, reason: e.to_string() })?;
            Ok(Converted { png, outside_pixels: outside, rotated: turn.abs() >= 0.5 })
        })
        .collect::<Result<_, DatasetError>>()?;
    let rotated_frames = converted.iter().filter(|c| c.rotated).count();

    let staging = Staging::create(&options.out)?;
    let (old_frames, old_routes) = match &existing {
        Some(_) => (
            tables::read_frame_records(&options.out.join(FRAMES_FILE))?,
            tables::read_routes(&options.out.join(ROUTES_FILE))?,
        ),
        None => (Vec::new(), Vec::new()),
    };
    let route_id = old_routes.iter().map(|r| r.route_id + 1).max().unwrap_or(0);
    let base_route_id = old_routes.iter().map(|r| r.base_route_id + 1).max().unwrap_or(0);
    let first_frame_id = old_frames.iter().map(|f| f.frame_id + 1).max().unwrap_or(0);
    let lat_lons = map.georef.to_wgs84(&positions)?;
    let mut new_frames: Vec<FrameRecord> = (0..n)
        .map(|i| FrameRecord {
            frame_id: first_frame_id + i as i64,
            route_id,
            frame_index: i as i32,
            split: options.split,
            source: Source::Flight,
            augmentation: Augmentation::None,
            position: positions[i],
            lat_lon: lat_lons[i],
            altitude_m: frames[i].0.record.altitude_m.filter(|a| *a > 0.0).or(default_altitude).unwrap_or(1.0),
            heading_deg: headings[i],
            speed_mps: speeds[i],
            class_id: 0,
            next_class_id: 0,
            angle_sin: 0.0,
            angle_cos: 1.0,
            angle_deg: 0.0,
            dx_next_m: 0.0,
            dy_next_m: 0.0,
            outside_pixels: converted[i].outside_pixels,
        })
        .collect();
    let length_m: f64 = positions.windows(2).map(|w| w[0].distance_to(w[1])).sum();
    let mut intervals: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    intervals.sort_by(f64::total_cmp);
    let log_sha256 = if options.log.is_file() { sha256_file(&options.log)?.0 } else { String::new() };
    let mut source_files = Vec::with_capacity(n + 1);
    let mut source_sha256 = Vec::with_capacity(n + 1);
    if options.log.is_file() {
        source_files.push(options.log.display().to_string());
        source_sha256.push(log_sha256.clone());
    }
    for (m, _) in &frames {
        source_files.push(m.file.display().to_string());
        source_sha256.push(sha256_file(&m.file)?.0);
    }
    let route = RouteRecord {
        route_id,
        base_route_id,
        split: options.split,
        source: Source::Flight,
        augmentation: Augmentation::None,
        mode: "flight".into(),
        start: positions[0],
        end: positions[n - 1],
        altitude_m: new_frames.iter().map(|f| f.altitude_m).sum::<f64>() / n as f64,
        speed_mps: length_m / (times[n - 1] - times[0]).max(1e-6),
        capture_interval_s: intervals[intervals.len() / 2],
        length_m,
        frame_count: n as i32,
        first_frame_id,
        plan: positions.clone(),
        source_files,
        source_sha256,
    };

    // Classes over every frame of the dataset, then labels for every route.
    let mut all_frames = old_frames;
    all_frames.append(&mut new_frames);
    let mut routes = old_routes;
    routes.push(route);
    let class_count = existing.as_ref().map_or(options.classes, |m| m.preset.classes).min(all_frames.len());
    let seed = existing.as_ref().map_or(options.seed, |m| m.seed);
    let all_positions: Vec<MapPoint> = all_frames.iter().map(|f| f.position).collect();
    let classes = kmeans(&all_positions, class_count, seed)?;
    relabel(&mut all_frames, &routes, &classes);

    // Frames table: the existing rows (streamed, relabelled) then the new ones.
    let frames_path = staging.path().join(FRAMES_FILE);
    let mut writer = tables::TableWriter::create(&frames_path, tables::frames_schema())?;
    let by_id: BTreeMap<i64, usize> = all_frames.iter().enumerate().map(|(i, f)| (f.frame_id, i)).collect();
    if existing.is_some() {
        let old_path = options.out.join(FRAMES_FILE);
        for batch in tables::open_reader(&old_path, None)? {
            let batch = batch.map_err(|e| DatasetError::Parquet { path: old_path.clone(), reason: e.to_string() })?;
            let records = tables::frame_records(&old_path, &batch)?;
            let images = tables::Columns::new(&old_path, &batch).image_bytes()?;
            let relabelled: Vec<FrameRecord> =
                records.iter().map(|r| by_id.get(&r.frame_id).map_or(r.clone(), |&i| all_frames[i].clone())).collect();
            let images: Vec<Vec<u8>> = (0..records.len()).map(|i| images.value(i).to_vec()).collect();
            write_batch(&mut writer, &frames_path, &relabelled, &images)?;
        }
    }
    let new_start = all_frames.len() - n;
    let pngs: Vec<Vec<u8>> = converted.into_iter().map(|c| c.png).collect();
    for (records, images) in all_frames[new_start..].chunks(FRAMES_ROW_GROUP).zip(pngs.chunks(FRAMES_ROW_GROUP)) {
        write_batch(&mut writer, &frames_path, records, images)?;
    }
    let frames_entry = writer.close()?;

    let mut class_counts = vec![0i64; classes.len()];
    for f in &all_frames {
        class_counts[f.class_id as usize] += 1;
    }
    let centroid_lat_lons = map.georef.to_wgs84(&classes.centroids)?;
    let class_records = super::classes::class_records(&classes, &centroid_lat_lons, &class_counts);
    tables::write_routes(&staging.path().join(ROUTES_FILE), &routes)?;
    tables::write_classes(&staging.path().join(CLASSES_FILE), &class_records)?;
    let plans: Vec<Vec<MapPoint>> = routes.iter().map(|r| r.plan.clone()).collect();
    super::preview::write_preview(&staging.path().join(PREVIEW_FILE), &map, &plans, &classes.centroids)?;

    let known = BTreeMap::from([(FRAMES_FILE.to_string(), frames_entry)]);
    let files_entries = file_entries_with(staging.path(), &known)?;
    let train_frames = all_frames.iter().filter(|f| f.split == Split::Train).count() as u64;
    let total_frames = all_frames.len() as u64;
    let ingested = IngestedRoute {
        route_id,
        format,
        log: options.log.display().to_string(),
        log_sha256,
        frames_dir: options.frames.display().to_string(),
        frames: n,
        sources: routes[routes.len() - 1]
            .source_files
            .iter()
            .zip(&routes[routes.len() - 1].source_sha256)
            .map(|(path, sha256)| SourceFile { path: path.clone(), sha256: sha256.clone() })
            .collect(),
        cleaning,
    };
    let manifest = match existing {
        Some(mut manifest) => {
            manifest.tool = ToolInfo::current();
            manifest.ingested.push(ingested);
            manifest
        }
        None => new_manifest(options, &map, camera, class_count, ingested)?,
    };
    let manifest = Manifest {
        counts: Counts {
            routes: routes.len() as u64,
            frames: total_frames,
            classes: classes.len() as u64,
            train_frames,
            test_frames: total_frames - train_frames,
        },
        files: files_entries,
        ..manifest
    };
    manifest.write(staging.path())?;
    staging.commit(&options.out, options.append || options.overwrite)?;
    Ok(IngestSummary {
        format,
        matching: (format != LogFormat::Exif).then_some(matching),
        problems,
        log_problems,
        cleaning,
        off_map,
        frame_files: files.len(),
        unmatched_frames,
        unreadable_frames,
        resampled_out,
        route_id,
        frames: n,
        rotated_frames,
        length_m,
        dataset_routes: routes.len(),
        dataset_frames: total_frames,
    })
}

fn write_batch(
    writer: &mut tables::TableWriter,
    path: &Path,
    records: &[FrameRecord],
    images: &[Vec<u8>],
) -> Result<(), DatasetError> {
    let batch = tables::frames_batch(records, images)
        .map_err(|e| DatasetError::Parquet { path: path.to_path_buf(), reason: e.to_string() })?;
    writer.write(&batch)
}

/// Re-labels every frame of every route against `classes` (as the builder labels rendered
/// routes: positions and headings in frame order, towards the route's end).
fn relabel(frames: &mut [FrameRecord], routes: &[RouteRecord], classes: &Classes) {
    let ends: BTreeMap<i32, MapPoint> = routes.iter().map(|r| (r.route_id, r.end)).collect();
    let mut by_route: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
    for (i, f) in frames.iter().enumerate() {
        by_route.entry(f.route_id).or_default().push(i);
    }
    for (route_id, mut members) in by_route {
        members.sort_by_key(|&i| frames[i].frame_index);
        let positions: Vec<MapPoint> = members.iter().map(|&i| frames[i].position).collect();
        let headings: Vec<f64> = members.iter().map(|&i| frames[i].heading_deg).collect();
        let end = ends.get(&route_id).copied().unwrap_or(positions[positions.len() - 1]);
        for (&i, label) in members.iter().zip(label_route(&positions, &headings, end, classes)) {
            let f = &mut frames[i];
            f.class_id = label.class_id;
            f.next_class_id = label.next_class_id;
            f.angle_deg = label.angle_deg;
            f.angle_sin = label.angle_sin;
            f.angle_cos = label.angle_cos;
            f.dx_next_m = label.dx_next_m;
            f.dy_next_m = label.dy_next_m;
        }
    }
}

fn new_manifest(
    options: &IngestOptions,
    map: &Orthophoto,
    camera: Camera,
    classes: usize,
    ingested: IngestedRoute,
) -> Result<Manifest, DatasetError> {
    let (map_sha256, map_bytes) = sha256_file(&options.map)?;
    // A dataset of flights only: the preset records the camera and class count; its route
    // geometry fields describe no rendered route.
    let preset =
        Preset { name: "flight".into(), base_routes: 0, classes, camera, augmented_copies: 0, ..Preset::paper() };
    Ok(Manifest {
        schema_version: super::schema::SCHEMA_VERSION.to_string(),
        tool: ToolInfo::current(),
        source_map: SourceMap::describe(&options.map, map, map_sha256, map_bytes),
        spacing_m: preset.spacing_m(),
        preset,
        seed: options.seed,
        split: SplitRule::Paper,
        image: ImageInfo { width_px: camera.width_px, height_px: camera.height_px, format: "png".into() },
        augmentations: Augmentation::ALL.iter().map(|a| a.as_str().to_string()).collect(),
        counts: Counts { routes: 0, frames: 0, classes: 0, train_frames: 0, test_frames: 0 },
        files: BTreeMap::new(),
        ingested: vec![ingested],
    })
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
        // 64x64: cropped to 64x36, resized to 32x18.
        let image = RgbImage::from_fn(64, 64, |x, _| image::Rgb([(x * 4) as u8, 0, 0]));
        let (out, outside) = convert(&image, &camera, 0.0);
        assert_eq!((out.width(), out.height(), outside), (32, 18, 0));
        // A half turn maps left to right: the red ramp reverses.
        let ramp = RgbImage::from_fn(32, 18, |x, _| image::Rgb([(x * 8) as u8, 0, 0]));
        let (turned, outside) = convert(&ramp, &camera, 180.0);
        assert_eq!(outside, 0);
        assert_eq!(turned.get_pixel(0, 9).0[0], ramp.get_pixel(31, 9).0[0]);
        let (_, outside) = convert(&ramp, &camera, 90.0);
        assert!(outside > 0);
    }
}
