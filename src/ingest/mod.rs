//! Ingesting a real flight: a flight log plus its camera frames become a route of the same
//! tables as rendered routes. Frames are matched to log records (by name or by time), the track
//! is cleaned, positions are projected into the map's CRS, frames are centre-cropped to 16:9,
//! resized to the dataset's frame size and turned to face the direction of travel, and the
//! route is labelled like a rendered one. A new dataset gets its own classes; `append` adds
//! the route to an existing dataset and re-runs class assignment over all its frames.
//! Everything is written through a staging directory: a failure changes nothing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

mod frames;
pub mod lens;
pub mod log;
pub mod video;
mod write;

use self::frames::{convert, match_frames, wrap_deg, Clocks, Converted, Matched, Matches};
use self::lens::{lens, scaled_size, Lens, LensTags, LensUsed};
use self::log::clean::{clean, CleanOptions, CleanReport};
use self::log::csv::CsvOptions;
use self::log::exif::{image_files, read_exif};
use self::log::{LineProblem, LogFormat, LogRecord};
use self::write::{new_manifest, relabel};
use crate::augment::Augmentation;
use crate::camera::Camera;
use crate::dataset::build::encode_png;
use crate::dataset::classes::{kmeans, Classes};
use crate::dataset::manifest::{sha256_file, Counts, Manifest, ToolInfo};
use crate::dataset::staging::{file_entries_with, Staging};
use crate::dataset::tables::{self, FRAMES_ROW_GROUP};
use crate::dataset::{
    DatasetError, FrameRecord, RouteRecord, Source, Split, CLASSES_FILE, MANIFEST_FILE, PREVIEW_FILE, ROUTES_FILE,
};
use crate::geo::{LatLon, MapPoint, OpenOptions, Orthophoto};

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
    /// The frames' folder (for EXIF folders, the log folder itself; for a video, the video).
    pub frames: PathBuf,
    /// A video whose frames the log's SRT blocks name by `FrameCnt`, instead of a folder.
    pub video: Option<PathBuf>,
    /// From a video: one frame every this many seconds of flight (`None`: the dataset's
    /// capture interval).
    pub every_s: Option<f64>,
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
    /// The ground's height above sea level, metres: subtracted from a log's sea-level heights
    /// where it has no height above take-off.
    pub ground_elevation_m: Option<f64>,
    /// The frames' horizontal field of view, degrees, over what their EXIF says.
    pub hfov_deg: Option<f64>,
    /// Hours the camera's local clock is ahead of UTC (for EXIF times without an offset matched
    /// to a UTC log).
    pub utc_offset_h: Option<f64>,
    /// What a UAV-VisLoc table's `height` is measured from.
    pub height_datum: log::visloc::HeightDatum,
    pub split: Split,
    /// Classes of a new dataset (at most one per frame).
    pub classes: usize,
    /// Camera of a new dataset (its frame size is what frames are resized to).
    pub camera: Camera,
    pub seed: u64,
}

impl IngestOptions {
    /// `--altitude-m`, when it is a usable height above ground.
    fn default_altitude_m(&self) -> Option<f64> {
        self.altitude_m.filter(|a| a.is_finite() && *a > 0.0)
    }
}

pub use crate::dataset::provenance::{IngestedRoute, SourceFile};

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
    /// From a video: what it and its track held, and the frames taken.
    pub video: Option<video::VideoReport>,
    /// How the latitude/longitude order was decided, when the log's text did not say.
    #[serde(default)]
    pub order_note: Option<String>,
    /// Frames dropped because the camera looked more than [`OBLIQUE_LIMIT_DEG`] away from
    /// straight down.
    #[serde(default)]
    pub oblique_frames: usize,
    /// Frames dropped because their photo does not hold the dataset camera's footprint.
    #[serde(default)]
    pub uncovered_frames: usize,
    /// The lens the frames were sized by.
    #[serde(default)]
    pub lens: Option<LensUsed>,
    /// Where the heights came from, when they were not the log's heights above take-off.
    #[serde(default)]
    pub height_note: Option<String>,
    /// Where the map's georeference came from, when not from the map file.
    #[serde(default)]
    pub map_note: Option<String>,
    /// From a video over a CSV log: which of the log's recordings it is.
    #[serde(default)]
    pub recording_note: Option<String>,
}

/// The farthest a frame's camera may look from straight down (pitch -90), degrees.
pub const OBLIQUE_LIMIT_DEG: f64 = 10.0;

fn invalid(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Invalid { path: path.to_path_buf(), reason: reason.into() }
}

/// Ingests a flight as `options` says.
///
/// # Errors
/// Unreadable log, map or dataset; a log off the map; no frame matched; an existing output
/// without `overwrite` (or a missing one with `append`); I/O.
pub fn ingest(options: &IngestOptions, progress: &ProgressBar) -> Result<IngestSummary, DatasetError> {
    check_options(options)?;
    let existing = if options.append { Some(Manifest::read(&options.out)?) } else { None };
    let given = existing.as_ref().and_then(|m| m.source_map.given_georef.clone());
    let mut track = read_track(options, given)?;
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
    let every_s = options.every_s.unwrap_or_else(|| {
        existing.as_ref().map_or(crate::route::Preset::paper().capture_interval_s, |m| m.preset.capture_interval_s)
    });
    let frames = match &options.video {
        Some(path) => load_video(options, path, every_s, camera, &mut track, progress)?,
        None => load_frames(options, camera, &mut track, progress)?,
    };
    let motion = Motion::of(&frames.frames);
    let converted = convert_frames(&frames.frames, &frames.lenses, &motion, camera, options.default_altitude_m())?;
    let lens_used = LensUsed {
        hfov_deg_min: frames.lenses.iter().map(|l| l.hfov_deg).fold(f64::INFINITY, f64::min),
        hfov_deg_max: frames.lenses.iter().map(|l| l.hfov_deg).fold(f64::NEG_INFINITY, f64::max),
        source: frames.lenses[0].source,
    };
    let rotated_frames = converted.iter().filter(|c| c.rotated).count();

    let staging = Staging::create(&options.out)?;
    let (old_frames, old_routes) = match &existing {
        Some(_) => (tables::read_frame_records_in(&options.out)?, tables::read_routes(&options.out.join(ROUTES_FILE))?),
        None => (Vec::new(), Vec::new()),
    };
    let (new_frames, route, log_sha256) =
        new_route(options, &track.map, &frames.frames, &motion, &converted, &old_frames, &old_routes)?;
    let route_id = route.route_id;
    let n = new_frames.len();
    let length_m = route.length_m;

    // Classes over every frame of the dataset, then labels for every route.
    let mut all_frames = old_frames;
    all_frames.extend(new_frames);
    let mut routes = old_routes;
    routes.push(route);
    let class_count = existing.as_ref().map_or(options.classes, |m| m.preset.classes).min(all_frames.len());
    let seed = existing.as_ref().map_or(options.seed, |m| m.seed);
    let all_positions: Vec<MapPoint> = all_frames.iter().map(|f| f.position).collect();
    let classes = kmeans(&all_positions, class_count, seed)?;
    relabel(&mut all_frames, &routes, &classes);

    let pngs: Vec<Vec<u8>> = converted.into_iter().map(|c| c.png).collect();
    let known = write_frames(options, existing.is_some(), staging.path(), &all_frames, &pngs)?;
    write_side_tables(staging.path(), &track.map, &all_frames, &routes, &classes)?;

    let files_entries = file_entries_with(staging.path(), &known)?;
    let train_frames = all_frames.iter().filter(|f| f.split == Split::Train).count() as u64;
    let total_frames = all_frames.len() as u64;
    let last = &routes[routes.len() - 1];
    let ingested = IngestedRoute {
        route_id,
        format: track.format,
        log: options.log.display().to_string(),
        log_sha256,
        frames_dir: options.frames.display().to_string(),
        frames: n,
        sources: last
            .source_files
            .iter()
            .zip(&last.source_sha256)
            .map(|(path, sha256)| SourceFile { path: path.clone(), sha256: sha256.clone() })
            .collect(),
        cleaning: track.cleaning,
        video: frames.video.clone(),
        lens: Some(lens_used),
    };
    let manifest = match existing {
        Some(mut manifest) => {
            manifest.tool = ToolInfo::current();
            // Rewritten in the current layout, whatever the dataset's was.
            manifest.schema_version = crate::dataset::schema::SCHEMA_VERSION.to_string();
            manifest.ingested.push(ingested);
            manifest
        }
        None => new_manifest(options, &track.map, camera, class_count, ingested)?,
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
        format: track.format,
        matching: (track.format != LogFormat::Exif).then_some(frames.matching),
        problems: track.problems,
        log_problems: track.log_problems,
        cleaning: track.cleaning,
        off_map: track.off_map,
        frame_files: frames.files,
        unmatched_frames: frames.unmatched,
        unreadable_frames: frames.unreadable,
        resampled_out: frames.resampled_out,
        route_id,
        frames: n,
        rotated_frames,
        length_m,
        dataset_routes: routes.len(),
        dataset_frames: total_frames,
        video: frames.video,
        order_note: track.order_note,
        oblique_frames: frames.oblique,
        uncovered_frames: frames.uncovered,
        lens: Some(lens_used),
        height_note: track.height_note,
        map_note: track.map_note,
        recording_note: track.recording_note,
    })
}

/// The checks that need no file.
fn check_options(options: &IngestOptions) -> Result<(), DatasetError> {
    if options.append && !options.out.join(MANIFEST_FILE).exists() {
        return Err(invalid(&options.out, "--append needs an existing dataset here"));
    }
    if !options.append && options.out.exists() && !options.overwrite {
        return Err(DatasetError::OutputExists { path: options.out.clone() });
    }
    if !(options.tolerance_s.is_finite() && options.tolerance_s >= 0.0) {
        return Err(invalid(&options.log, "the time tolerance must be >= 0 s"));
    }
    if let Some(every) = options.every_s {
        if !(every.is_finite() && every > 0.0) {
            return Err(invalid(&options.log, format!("--every-s {every}: must be a positive number of seconds")));
        }
    }
    if let Some(hfov) = options.hfov_deg.filter(|v| !(v.is_finite() && *v > 0.0 && *v < 180.0)) {
        return Err(invalid(&options.log, format!("--hfov-deg {hfov}: must be between 0 and 180 degrees")));
    }
    if let Some(ground) = options.ground_elevation_m.filter(|v| !v.is_finite()) {
        return Err(invalid(&options.log, format!("--ground-elevation-m {ground}: must be a number of metres")));
    }
    let hfov = options.camera.hfov_deg;
    if !(hfov.is_finite() && hfov > 1.0 && hfov < 170.0) {
        return Err(invalid(&options.log, format!("--camera-hfov-deg {hfov}: must be between 1 and 170 degrees")));
    }
    if let Some(hours) = options.utc_offset_h.filter(|v| !(v.is_finite() && v.abs() <= 14.0)) {
        return Err(invalid(&options.log, format!("--utc-offset-h {hours}: must be between -14 and 14 hours")));
    }
    if options.video.is_some() && options.format.is_some_and(|f| !matches!(f, LogFormat::Srt | LogFormat::Csv)) {
        return Err(invalid(&options.log, "a video's track must be its SRT, or a CSV log that says when it records"));
    }
    Ok(())
}

/// The flight's track: the log's records, cleaned, shifted by the time offset, and projected
/// into the map; only records that fall on the map are kept.
struct Track {
    format: LogFormat,
    map: Orthophoto,
    on_map: Vec<(LogRecord, MapPoint)>,
    off_map: usize,
    cleaning: CleanReport,
    /// Every problem so far (the log's unparseable lines first); later stages add theirs.
    problems: Vec<LineProblem>,
    log_problems: usize,
    /// The CSV column the times came from.
    time_column: Option<String>,
    /// How an unsure latitude/longitude order was decided.
    order_note: Option<String>,
    /// Where heights came from when the log had no height above take-off.
    height_note: Option<String>,
    /// What the log's clock is on.
    clock: log::ClockZone,
    /// Where the map's georeference came from, when not from the map file.
    map_note: Option<String>,
    /// Which of a CSV log's recordings a video is, and what was dropped.
    recording_note: Option<String>,
}

/// A UAV-VisLoc flight folder's files, or a refusal saying what the folder lacks.
fn visloc_flight(options: &IngestOptions) -> Result<log::visloc::Flight, DatasetError> {
    log::visloc::Flight::of(&options.log).ok_or_else(|| {
        let name = options.log.file_name().map_or("NN".into(), |n| n.to_string_lossy().into_owned());
        invalid(
            &options.log,
            format!("not a UAV-VisLoc flight folder: it needs {name}.csv and a drone/ folder of photos"),
        )
    })
}

/// The map, georeferenced as the file says; or, for a UAV-VisLoc flight's satellite image that
/// carries no georeference, by its row in the corners table beside the flight folder. `given`
/// (an appended-to dataset's record) is used as it is. The note says where a georeference from
/// outside the file came from.
fn open_map(
    options: &IngestOptions,
    format: LogFormat,
    given: Option<crate::geo::GivenGeoref>,
) -> Result<(Orthophoto, Option<String>), DatasetError> {
    use crate::geo::{GeoError, GivenGeoref};
    if let Some(given) = given {
        let map = Orthophoto::open(&options.map, &OpenOptions { crs_override: None, given: Some(given) })?;
        return Ok((map, None));
    }
    let error = match Orthophoto::open(&options.map, &OpenOptions::with_crs(options.crs_override.clone())) {
        Ok(map) => return Ok((map, None)),
        Err(error @ (GeoError::NoCrs { .. } | GeoError::NoGeotransform { .. })) if format == LogFormat::VisLoc => error,
        Err(error) => return Err(error.into()),
    };
    let flight = visloc_flight(options)?;
    let Some(table) = flight.corners else {
        return Err(invalid(
            &options.map,
            format!(
                "{error}; and there is no {:?} beside the flight folder to georeference it by its corners",
                log::visloc::CORNERS_FILES[0]
            ),
        ));
    };
    let file_name = options.map.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let (left_top, right_bottom) =
        log::visloc::read_corners(&table, &file_name).map_err(|e| invalid(&table, e.to_string()))?;
    let (width, height) = crate::geo::raster_size(&options.map)?;
    let given = GivenGeoref::from_corners(left_top, right_bottom, width, height, &table.display().to_string())
        .map_err(|reason| invalid(&table, format!("{file_name}: {reason}")))?;
    let map = Orthophoto::open(&options.map, &OpenOptions { crs_override: None, given: Some(given) })?;
    let note = format!(
        "{file_name} carries no georeference: read as EPSG:4326 by its corners in {} (latitude {} to {}, \
         longitude {} to {})",
        table.display(),
        left_top.lat_deg,
        right_bottom.lat_deg,
        left_top.lon_deg,
        right_bottom.lon_deg
    );
    Ok((map, Some(note)))
}

/// Stage 1: read, clean and project the log.
fn read_track(options: &IngestOptions, given: Option<crate::geo::GivenGeoref>) -> Result<Track, DatasetError> {
    let format = options.format.unwrap_or_else(|| LogFormat::detect(&options.log));
    let csv = log::csv::CsvOptions {
        match_by_time: options.csv.match_by_time || options.matching == Some(Matching::Time),
        ..options.csv.clone()
    };
    let parsed = match format {
        LogFormat::Csv => log::csv::read(&options.log, &csv),
        LogFormat::Srt => log::srt::read(&options.log),
        LogFormat::Exif => log::exif::read(&options.log),
        LogFormat::VisLoc => log::visloc::read(&visloc_flight(options)?.table, options.height_datum),
    }
    .map_err(|e| invalid(&options.log, e.to_string()))?;
    let order_unsure = parsed.order_unsure;
    let unit_note = parsed.height_note;
    let clock = parsed.clock;
    let problems = parsed.problems;
    let time_column = parsed.time_column;
    let log_problems = problems.len();
    let (mut records, cleaning) = clean(parsed.records, &options.clean);
    for record in &mut records {
        if let Some(t) = record.time_s.as_mut() {
            *t += options.time_offset_s;
        }
    }
    let height_note = match (unit_note, from_sea_level(&mut records, options.ground_elevation_m)) {
        (Some(a), Some(b)) => Some(format!("{a}; {b}")),
        (a, b) => a.or(b),
    };

    let (map, map_note) = open_map(options, format, given)?;
    let project = |records: &[LogRecord]| -> Result<Vec<MapPoint>, DatasetError> {
        let lat_lons: Vec<LatLon> = records.iter().map(|r| LatLon { lat_deg: r.lat_deg, lon_deg: r.lon_deg }).collect();
        Ok(map.georef.from_wgs84(&lat_lons)?)
    };
    let landing =
        |positions: &[MapPoint]| positions.iter().filter(|p| p.is_finite() && map.georef.contains(**p)).count();
    let mut positions = project(&records)?;
    let mut order_note = None;
    if order_unsure && !records.is_empty() {
        // The text does not say which value is the latitude: the order that lands on the map.
        let swapped: Vec<LogRecord> = records.iter().map(LogRecord::swapped).collect();
        let swapped_positions = project(&swapped)?;
        let (as_read, other) = (landing(&positions), landing(&swapped_positions));
        let n = records.len();
        let chosen = if other > as_read {
            records = swapped;
            positions = swapped_positions;
            "exchanged"
        } else {
            "as the form writes them"
        };
        order_note = Some(format!(
            "the log's GPS(...) pairs do not say which value is the latitude: read {chosen}, the order that puts \
             the track on the map ({} of {n} fixes on it that way, {} the other way)",
            as_read.max(other),
            as_read.min(other)
        ));
    }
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
                "no usable record falls on the map {} ({off_map} off the map, {} dropped by cleaning){}",
                options.map.display(),
                cleaning.input - cleaning.kept,
                first_problems(&problems)
            ),
        ));
    }
    Ok(Track {
        format,
        map,
        on_map,
        off_map,
        cleaning,
        problems,
        log_problems,
        time_column,
        order_note,
        height_note,
        clock,
        map_note,
        recording_note: None,
    })
}

/// Gives records that have only a sea-level height their height above ground, the ground being
/// `ground_m` above sea level; says what it did.
fn from_sea_level(records: &mut [LogRecord], ground_m: Option<f64>) -> Option<String> {
    let ground_m = ground_m?;
    let mut tags = std::collections::BTreeSet::new();
    let mut count = 0;
    for record in records.iter_mut().filter(|r| r.altitude_m.is_none()) {
        if let Some(sea_level) = record.sea_level {
            record.altitude_m = Some(sea_level.metres - ground_m);
            tags.insert(sea_level.tag);
            count += 1;
        }
    }
    (count > 0).then(|| {
        let tags: Vec<&str> = tags.into_iter().collect();
        format!("{count} heights above sea level ({}) less --ground-elevation-m {ground_m} m", tags.join(", "))
    })
}

/// How many entries could not be read, and the first few with their reasons, for an error
/// that would otherwise leave the user guessing; empty when there were none.
fn first_problems(problems: &[LineProblem]) -> String {
    const SHOWN: usize = 3;
    if problems.is_empty() {
        return String::new();
    }
    let first: Vec<String> = problems.iter().take(SHOWN).map(LineProblem::to_string).collect();
    let more = if problems.len() > SHOWN { format!("; and {} more", problems.len() - SHOWN) } else { String::new() };
    format!(
        "; {} entr{} unreadable: {}{more}",
        problems.len(),
        if problems.len() == 1 { "y" } else { "ies" },
        first.join("; ")
    )
}

/// The frames that made it through matching, resampling and decoding, in time order.
struct LoadedFrames {
    frames: Vec<(Matched, RgbImage)>,
    matching: Matching,
    files: usize,
    unmatched: usize,
    unreadable: usize,
    resampled_out: usize,
    video: Option<video::VideoReport>,
    /// Each frame's lens.
    lenses: Vec<Lens>,
    oblique: usize,
    uncovered: usize,
}

/// `items` thinned to those at least `spacing` metres from the previous one kept; and how
/// many were dropped.
fn resample<T>(items: Vec<T>, position: impl Fn(&T) -> MapPoint, spacing: Option<f64>) -> (Vec<T>, usize) {
    let Some(spacing) = spacing else { return (items, 0) };
    let mut kept: Vec<T> = Vec::with_capacity(items.len());
    let mut dropped = 0;
    for item in items {
        if kept.last().is_none_or(|last| position(last).distance_to(position(&item)) >= spacing) {
            kept.push(item);
        } else {
            dropped += 1;
        }
    }
    (kept, dropped)
}

/// Refuses frames whose records carry no positive height above ground when there is no
/// `--altitude-m` to stand in, naming the sea-level tag a log has instead.
fn check_altitudes<'a>(
    options: &IngestOptions,
    mut records: impl Iterator<Item = &'a LogRecord>,
) -> Result<(), DatasetError> {
    if options.default_altitude_m().is_some() {
        return Ok(());
    }
    let Some(record) = records.find(|r| r.altitude_m.is_none_or(|a| a <= 0.0)) else { return Ok(()) };
    let reason = match (record.altitude_m, record.sea_level) {
        (None, Some(sea_level)) => format!(
            "the log gives only heights above sea level ({} {:.1} m at entry {}) and no height above take-off; \
             pass --ground-elevation-m (the ground's height above sea level) or --altitude-m",
            sea_level.tag, sea_level.metres, record.line
        ),
        (Some(height), _) => format!(
            "entry {} has a height above ground of {height:.1} m{}; pass --altitude-m, or a --ground-elevation-m \
             below the flight",
            record.line,
            if record.sea_level.is_some() { " after --ground-elevation-m" } else { "" }
        ),
        (None, None) => {
            format!("entry {} carries no altitude above ground; pass --altitude-m", record.line)
        }
    };
    Err(invalid(&options.log, reason))
}

/// A record's height above ground, `--altitude-m` where it has none (as the frames table
/// records it).
fn height_of(record: &LogRecord, default_altitude: Option<f64>) -> f64 {
    record.altitude_m.filter(|a| *a > 0.0).or(default_altitude).unwrap_or(1.0)
}

/// Drops frames whose camera looks more than [`OBLIQUE_LIMIT_DEG`] from straight down, each
/// named in `problems`; returns how many.
fn drop_oblique(matched: &mut Vec<Matched>, problems: &mut Vec<LineProblem>) -> usize {
    let before = matched.len();
    matched.retain(|m| match m.record.pitch_deg {
        Some(pitch) if (pitch + 90.0).abs() > OBLIQUE_LIMIT_DEG => {
            problems.push(LineProblem {
                file: m.file.display().to_string(),
                line: 0,
                reason: format!(
                    "oblique: the gimbal's pitch is {pitch:.1} deg, {:.1} deg from straight down (-90), more than \
                     {OBLIQUE_LIMIT_DEG}",
                    (pitch + 90.0).abs()
                ),
            });
            false
        }
        _ => true,
    });
    before - matched.len()
}

/// Stage 2 for a video: its SRT blocks thinned to one every `every_s` seconds (and to
/// `resample_m`), then only their frames decoded and fitted to the camera. Defects of the pair
/// (missing, repeated or surplus blocks, a variable frame rate) are counted in the report and
/// named in the track's problems.
fn load_video(
    options: &IngestOptions,
    path: &Path,
    every_s: f64,
    camera: Camera,
    track: &mut Track,
    progress: &ProgressBar,
) -> Result<LoadedFrames, DatasetError> {
    let info = video::probe(path).map_err(|reason| invalid(path, reason))?;
    match track.format {
        LogFormat::Srt => {}
        LogFormat::Csv => track.recording_note = Some(place_recording(options, track, &info)?),
        _ => {
            return Err(invalid(
                &options.log,
                "a video's track must be an SRT file (one block per video frame), or a CSV log with isVideo",
            ))
        }
    }
    let track_file = options.log.display().to_string();
    let (taken, mut report) = video::select(&track.on_map, &info, every_s, &track_file, &mut track.problems);
    let (taken, resampled_out) = resample(taken, |(i, _)| track.on_map[*i].1, options.resample_m);
    let mut matched: Vec<Matched> = taken
        .iter()
        .map(|(i, f)| {
            let (record, position) = track.on_map[*i].clone();
            Matched { file: PathBuf::from(format!("{}#frame={}", path.display(), f.frame_count)), record, position }
        })
        .collect();
    // Frames the log says the gimbal took looking away from straight down.
    let files: Vec<PathBuf> = matched.iter().map(|m| m.file.clone()).collect();
    let oblique = drop_oblique(&mut matched, &mut track.problems);
    let kept: std::collections::BTreeSet<&PathBuf> = matched.iter().map(|m| &m.file).collect();
    let taken: Vec<(usize, video::TakenFrame)> =
        taken.into_iter().zip(&files).filter(|(_, file)| kept.contains(file)).map(|(t, _)| t).collect();
    if matched.len() < 2 {
        return Err(invalid(
            path,
            format!(
                "{} usable frame(s) from {} video frames and {} track blocks; a route needs at least 2{}",
                matched.len(),
                info.frame_times_s.len(),
                track.on_map.len(),
                first_problems(&track.problems[track.log_problems..])
            ),
        ));
    }
    check_altitudes(options, matched.iter().map(|m| &m.record))?;
    // A video's frames have no lens tags: `--hfov-deg` or the dataset camera's. They share
    // the lens, so one frame's footprint tells for all.
    let lens = lens(&LensTags::default(), info.width, info.height, options.hfov_deg, &camera);
    let altitude = height_of(&matched[0].record, options.default_altitude_m());
    if let Err(uncovered) = scaled_size(info.width, info.height, lens.hfov_deg, &camera, altitude) {
        return Err(invalid(path, uncovered.describe(&lens, &camera, altitude)));
    }
    let wanted: Vec<u64> = taken.iter().map(|(_, f)| f.frame_count - 1).collect();
    report.taken = taken.into_iter().map(|(_, f)| f).collect();
    progress.set_length(wanted.len() as u64);
    let images = video::decode(path, &info, &wanted, &camera, lens.hfov_deg, progress)
        .map_err(|reason| invalid(path, reason))?;
    report.video = path.display().to_string();
    report.video_sha256 = sha256_file(path)?.0;
    Ok(LoadedFrames {
        lenses: vec![lens; images.len()],
        frames: matched.into_iter().zip(images).collect(),
        matching: Matching::Name,
        files: info.frame_times_s.len(),
        unmatched: 0,
        unreadable: 0,
        resampled_out,
        video: Some(report),
        oblique,
        uncovered: 0,
    })
}

/// Places a CSV log's rows on a video's frames: the log's recordings are its runs of rows with
/// `isVideo` set, and the video is the one whose length is nearest its own (a log holds every
/// recording of the flight); its first row is the video's first frame, and every row of it is
/// numbered as the frame at its time since then. The rows outside it are dropped. Returns what
/// was done, for the summary.
fn place_recording(
    options: &IngestOptions,
    track: &mut Track,
    info: &video::VideoInfo,
) -> Result<String, DatasetError> {
    if track.on_map.iter().all(|(r, _)| r.recording.is_none()) {
        return Err(invalid(
            &options.log,
            "the log does not say when the camera recorded (no isVideo or CAMERA.isVideo column): its rows cannot be \
             placed on the video's frames",
        ));
    }
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for (i, (record, _)) in track.on_map.iter().enumerate() {
        if record.recording == Some(true) {
            match runs.last_mut() {
                Some((_, end)) if *end == i => *end = i + 1,
                _ => runs.push((i, i + 1)),
            }
        }
    }
    let time = |i: usize| track.on_map[i].0.time_s.unwrap_or(0.0);
    let frame_s = if info.fps > 0.0 { 1.0 / info.fps } else { 0.0 };
    let video_s = info.frame_times_s.last().map_or(0.0, |t| t + frame_s);
    let length = |&(a, b): &(usize, usize)| time(b - 1) - time(a) + frame_s;
    let Some((chosen, &(first, end))) =
        runs.iter().enumerate().min_by(|a, b| (length(a.1) - video_s).abs().total_cmp(&(length(b.1) - video_s).abs()))
    else {
        return Err(invalid(&options.log, "the log never says the camera recorded (isVideo is never set)"));
    };
    let run_s = length(&(first, end));
    if (run_s - video_s).abs() > (0.1 * video_s).max(2.0) {
        return Err(invalid(
            &options.log,
            format!(
                "no recording in the log is as long as the video ({video_s:.1} s): the nearest, recording {} of {}, \
                 lasts {run_s:.1} s (a video of another flight, or one cut after it was recorded?)",
                chosen + 1,
                runs.len()
            ),
        ));
    }
    let t0 = time(first);
    let dropped = track.on_map.len() - (end - first);
    let mut kept: Vec<(LogRecord, MapPoint)> = track.on_map.drain(first..end).collect();
    track.on_map.clear();
    for (record, _) in &mut kept {
        let since = record.time_s.unwrap_or(t0) - t0;
        let at = info.frame_times_s.partition_point(|t| *t < since);
        let nearest = match at {
            0 => 0,
            _ if at >= info.frame_times_s.len() => at - 1,
            _ if since - info.frame_times_s[at - 1] <= info.frame_times_s[at] - since => at - 1,
            _ => at,
        };
        record.frame = Some(log::FrameKey::Number(nearest as u64 + 1));
    }
    track.on_map = kept;
    Ok(format!(
        "the video ({video_s:.1} s) is the log's recording {} of {} ({run_s:.1} s, from entry {}), placed from its \
         first row; {dropped} rows outside it dropped",
        chosen + 1,
        runs.len(),
        track.on_map.first().map_or(0, |(r, _)| r.line)
    ))
}

/// Stage 2: pair the frame files with the track's records, thin them to `resample_m`, and
/// decode them in parallel; unreadable ones are reported in the track's problems and dropped.
fn load_frames(
    options: &IngestOptions,
    camera: Camera,
    track: &mut Track,
    progress: &ProgressBar,
) -> Result<LoadedFrames, DatasetError> {
    let files = image_files(&options.frames).map_err(|e| invalid(&options.frames, e.to_string()))?;
    let names_frames = track.on_map.iter().any(|(r, _)| r.frame.is_some());
    let matching = match track.format {
        LogFormat::Exif => Matching::Name,
        _ => options.matching.unwrap_or(if names_frames { Matching::Name } else { Matching::Time }),
    };
    let clocks = Clocks { log: track.clock, utc_offset_h: options.utc_offset_h };
    let Matches { mut matched, unmatched, nearest_gap_s, zoneless } =
        match_frames(&files, &track.on_map, matching, options.tolerance_s, clocks, &mut track.problems);
    if zoneless > 0 && matched.len() < 2 {
        let column = track.time_column.as_ref().map_or(String::new(), |c| format!(" ({c})"));
        return Err(invalid(
            &options.frames,
            format!(
                "the log's clock{column} is UTC and {zoneless} frames' EXIF times are the camera's local clock \
                 (DateTimeOriginal without OffsetTimeOriginal): the two disagree by the camera's time zone; pass \
                 --utc-offset-h H, the hours local time was ahead of UTC (0 if the camera kept UTC)"
            ),
        ));
    }
    let oblique = drop_oblique(&mut matched, &mut track.problems);
    let resampled_out;
    (matched, resampled_out) = resample(matched, |m| m.position, options.resample_m);

    progress.set_length(matched.len() as u64);
    let decoded: Vec<Result<(RgbImage, LensTags), String>> = matched
        .par_iter()
        .map(|m| {
            let image = image::open(&m.file).map(|i| i.to_rgb8()).map_err(|e| format!("unreadable image: {e}"));
            // A frame without readable EXIF has no lens tags; its lens is `--hfov-deg` or the
            // dataset camera's.
            let tags = match read_exif(&m.file) {
                Ok(Some(exif)) => LensTags::of(&exif),
                _ => LensTags::default(),
            };
            progress.inc(1);
            image.map(|image| (image, tags))
        })
        .collect();
    let (mut unreadable, mut uncovered) = (0, 0);
    let default_altitude = options.default_altitude_m();
    let mut frames: Vec<(Matched, RgbImage)> = Vec::with_capacity(matched.len());
    let mut lenses = Vec::with_capacity(matched.len());
    for (m, image) in matched.into_iter().zip(decoded) {
        match image {
            Ok((image, tags)) if image.width() > 0 && image.height() > 0 => {
                let lens = lens(&tags, image.width(), image.height(), options.hfov_deg, &camera);
                let altitude = height_of(&m.record, default_altitude);
                match scaled_size(image.width(), image.height(), lens.hfov_deg, &camera, altitude) {
                    Ok(_) => {
                        frames.push((m, image));
                        lenses.push(lens);
                    }
                    Err(short) => {
                        uncovered += 1;
                        track.problems.push(LineProblem {
                            file: m.file.display().to_string(),
                            line: 0,
                            reason: short.describe(&lens, &camera, altitude),
                        });
                    }
                }
            }
            Ok(_) | Err(_) => {
                unreadable += 1;
                track.problems.push(LineProblem {
                    file: m.file.display().to_string(),
                    line: 0,
                    reason: "unreadable or empty image".into(),
                });
            }
        }
    }
    if frames.len() < 2 {
        // By time, a log whose clock is not the frames' matches nothing: say which flags
        // set the clock, as well as why the first files went unmatched.
        let hint = if matching == Matching::Time && unmatched > 0 {
            let column = track.time_column.as_ref().map_or(String::new(), |c| format!(" (column {c:?})"));
            let gap = nearest_gap_s.map_or(String::new(), |g| {
                format!(
                    "; the closest frame is {g:.3} s from a log time, so --time-offset-s {:.3} would align it",
                    options.time_offset_s + g
                )
            });
            format!(
                "; frames were matched by EXIF time to the log's times{column} (shifted by --time-offset-s {} s, \
                 within --tolerance-s {} s){gap}: pick the log's time column with --time-column, shift it with \
                 --time-offset-s, or match by name with --match name",
                options.time_offset_s, options.tolerance_s
            )
        } else {
            String::new()
        };
        return Err(invalid(
            &options.frames,
            format!(
                "{} usable frame(s) after matching ({} of {} files unmatched, {unreadable} unreadable, {oblique} oblique, \
                 {uncovered} not holding the footprint); a route needs at least 2{hint}{}",
                frames.len(),
                unmatched,
                files.len(),
                first_problems(&track.problems[track.log_problems..])
            ),
        ));
    }
    check_altitudes(options, frames.iter().map(|(m, _)| &m.record))?;
    Ok(LoadedFrames {
        frames,
        matching,
        files: files.len(),
        unmatched,
        unreadable,
        resampled_out,
        video: None,
        lenses,
        oblique,
        uncovered,
    })
}

/// Where each frame was, when, and how it moved: the heading and speed of the leg that
/// starts at it (the last frame takes the last leg's).
struct Motion {
    positions: Vec<MapPoint>,
    times: Vec<f64>,
    headings: Vec<f64>,
    speeds: Vec<f64>,
}

impl Motion {
    fn of(frames: &[(Matched, RgbImage)]) -> Motion {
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
        Motion { positions, times, headings, speeds }
    }
}

/// Stage 3: each frame as the dataset stores it (the camera's footprint through its lens),
/// turned to face its leg, PNG-encoded.
fn convert_frames(
    frames: &[(Matched, RgbImage)],
    lenses: &[Lens],
    motion: &Motion,
    camera: Camera,
    default_altitude: Option<f64>,
) -> Result<Vec<Converted>, DatasetError> {
    frames
        .par_iter()
        .zip(lenses)
        .enumerate()
        .map(|(i, ((m, image), lens))| {
            let turn = m.record.yaw_deg.map_or(0.0, |yaw| wrap_deg(motion.headings[i] - (90.0 - yaw)));
            let altitude = height_of(&m.record, default_altitude);
            let (frame, outside) = convert(image, &camera, lens.hfov_deg, altitude, turn).map_err(|short| {
                DatasetError::Encode { frame_id: i as i64, reason: short.describe(lens, &camera, altitude) }
            })?;
            let mut png = Vec::new();
            encode_png(frame.as_raw(), &camera, &mut png)
                .map_err(|e| DatasetError::Encode { frame_id: i as i64, reason: e.to_string() })?;
            Ok(Converted { png, outside_pixels: outside, rotated: turn.abs() >= 0.5 })
        })
        .collect()
}

/// Stage 4: the new route's frame records (labelled later, with the classes) and its route
/// record, numbered after the existing ones; also the log's sha256.
fn new_route(
    options: &IngestOptions,
    map: &Orthophoto,
    frames: &[(Matched, RgbImage)],
    motion: &Motion,
    converted: &[Converted],
    old_frames: &[FrameRecord],
    old_routes: &[RouteRecord],
) -> Result<(Vec<FrameRecord>, RouteRecord, String), DatasetError> {
    let n = frames.len();
    let Motion { positions, times, headings, speeds } = motion;
    let default_altitude = options.default_altitude_m();
    let route_id = old_routes.iter().map(|r| r.route_id + 1).max().unwrap_or(0);
    let base_route_id = old_routes.iter().map(|r| r.base_route_id + 1).max().unwrap_or(0);
    let first_frame_id = old_frames.iter().map(|f| f.frame_id + 1).max().unwrap_or(0);
    let lat_lons = map.georef.to_wgs84(positions)?;
    let new_frames: Vec<FrameRecord> = (0..n)
        .map(|i| FrameRecord {
            frame_id: first_frame_id + i as i64,
            route_id,
            frame_index: i as i32,
            split: options.split,
            source: Source::Flight,
            augmentation: Augmentation::None,
            position: positions[i],
            lat_lon: lat_lons[i],
            altitude_m: height_of(&frames[i].0.record, default_altitude),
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
    // A video's frames are named `VIDEO#frame=N`, each with the video's sha256.
    let video_sha256 = match &options.video {
        Some(path) => Some(sha256_file(path)?.0),
        None => None,
    };
    for (m, _) in frames {
        source_files.push(m.file.display().to_string());
        source_sha256.push(match &video_sha256 {
            Some(sha) => sha.clone(),
            None => sha256_file(&m.file)?.0,
        });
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
    Ok((new_frames, route, log_sha256))
}

/// Stage 5: the frames table, one file per split: the existing rows (streamed, relabelled)
/// then the new ones, whose images are `pngs`.
fn write_frames(
    options: &IngestOptions,
    append: bool,
    dir: &Path,
    all_frames: &[FrameRecord],
    pngs: &[Vec<u8>],
) -> Result<BTreeMap<String, crate::dataset::manifest::FileEntry>, DatasetError> {
    let mut writers = tables::SplitWriters::new(dir);
    let by_id: BTreeMap<i64, usize> = all_frames.iter().enumerate().map(|(i, f)| (f.frame_id, i)).collect();
    if append {
        let parts = crate::dataset::frame_parts(&options.out)?;
        for item in tables::frame_batches(&parts, None) {
            let (old_path, batch) = item?;
            let records = tables::frame_records(old_path, &batch)?;
            let images = tables::Columns::new(old_path, &batch).image_bytes()?;
            let relabelled: Vec<FrameRecord> =
                records.iter().map(|r| by_id.get(&r.frame_id).map_or(r.clone(), |&i| all_frames[i].clone())).collect();
            let images: Vec<Vec<u8>> = (0..records.len()).map(|i| images.value(i).to_vec()).collect();
            writers.write_records(&relabelled, &images)?;
        }
    }
    let new_start = all_frames.len() - pngs.len();
    for (records, images) in all_frames[new_start..].chunks(FRAMES_ROW_GROUP).zip(pngs.chunks(FRAMES_ROW_GROUP)) {
        writers.write_records(records, images)?;
    }
    writers.close()
}

/// Stage 6: the routes and classes tables and the route preview.
fn write_side_tables(
    dir: &Path,
    map: &Orthophoto,
    all_frames: &[FrameRecord],
    routes: &[RouteRecord],
    classes: &Classes,
) -> Result<(), DatasetError> {
    let mut class_counts = vec![0i64; classes.len()];
    for f in all_frames {
        class_counts[f.class_id as usize] += 1;
    }
    let centroid_lat_lons = map.georef.to_wgs84(&classes.centroids)?;
    let class_records = crate::dataset::classes::class_records(classes, &centroid_lat_lons, &class_counts);
    tables::write_routes(&dir.join(ROUTES_FILE), routes)?;
    tables::write_classes(&dir.join(CLASSES_FILE), &class_records)?;
    let plans: Vec<Vec<MapPoint>> = routes.iter().map(|r| r.plan.clone()).collect();
    crate::dataset::preview::write_preview(&dir.join(PREVIEW_FILE), map, &plans, &classes.centroids)
}
