//! Dataset integrity checks, the ones a maintainer runs in CI. The dataset is read once into a
//! [`Context`] (every table, and every image decoded in parallel without being kept), then each
//! check, one file each under `checks/`, looks at it and reports offenders by row and file.

pub mod checks;

use std::path::{Path, PathBuf};

use arrow_array::Array;
use arrow_schema::SchemaRef;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::dataset::manifest::Manifest;
use crate::dataset::schema::Table;
use crate::dataset::{tables, ClassRecord, DatasetError, FrameRecord, RouteRecord, Split, CLASSES_FILE, ROUTES_FILE};

/// How many offenders a check lists (all are counted).
pub const MAX_LISTED: usize = 20;

/// What decoding one frame's image found.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedImage {
    /// `(width, height)` of an RGB8 PNG, or why it is not one.
    pub result: Result<(u32, u32), String>,
    /// Hash of the decoded pixels (equal pictures, however encoded, hash alike).
    pub pixel_hash: [u8; 16],
}

/// A table as far as it could be read.
pub type Loaded<T> = Result<T, String>;

/// How much of the dataset the checks look at.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ValidateOptions {
    /// Compare only this many frames' pictures with the map (a seeded sample); all when `None`.
    pub sample: Option<usize>,
    /// Seed of that sample.
    pub sample_seed: u64,
    /// The dataset's map, if it is no longer where the manifest says.
    pub map: Option<PathBuf>,
    /// Where to write every flight frame's registration against the map (V011), as CSV.
    pub registration: Option<PathBuf>,
}

/// Side of the grey thumbnail a picture is compared at: the frame shrunk by this factor.
pub const THUMBNAIL_FACTOR: u32 = 4;

/// A frame's picture as the pose check compares it: grey, shrunk by [`THUMBNAIL_FACTOR`].
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    pub width: u32,
    pub height: u32,
    pub grey: Vec<f32>,
}

impl Thumbnail {
    /// Box-filtered grey (Rec. 601 weights) of an RGB8 buffer.
    pub fn of_rgb(rgb: &[u8], width: u32, height: u32) -> Thumbnail {
        let f = THUMBNAIL_FACTOR;
        let (w, h) = (width / f, height / f);
        let mut grey = vec![0f32; (w * h) as usize];
        for ty in 0..h {
            for tx in 0..w {
                let mut sum = 0f32;
                for y in ty * f..(ty + 1) * f {
                    let row = (y * width) as usize * 3;
                    for x in tx * f..(tx + 1) * f {
                        let p = row + x as usize * 3;
                        sum +=
                            0.299 * f32::from(rgb[p]) + 0.587 * f32::from(rgb[p + 1]) + 0.114 * f32::from(rgb[p + 2]);
                    }
                }
                grey[(ty * w + tx) as usize] = sum / (f * f) as f32;
            }
        }
        Thumbnail { width: w, height: h, grey }
    }
}

/// Everything the checks look at.
pub struct Context {
    pub options: ValidateOptions,
    pub dir: PathBuf,
    pub manifest: Loaded<Manifest>,
    /// Each table's files (the frames table: one per split) by name, with their Arrow schemas.
    pub schemas: Vec<(Table, String, Loaded<SchemaRef>)>,
    pub frames: Loaded<Vec<FrameRecord>>,
    /// One per frame, in the order of `frames`.
    pub images: Loaded<Vec<DecodedImage>>,
    /// The thumbnails of the frames the pose check samples (`None` for the others), in the
    /// order of `frames`.
    pub thumbnails: Loaded<Vec<Option<Thumbnail>>>,
    pub routes: Loaded<Vec<RouteRecord>>,
    pub classes: Loaded<Vec<ClassRecord>>,
    /// `(frame_id, route_id, augmentation)` read as plain strings, so an unknown tag is
    /// reported by its own check rather than making the whole table unreadable.
    pub frame_tags: Loaded<Vec<(i64, i32, String)>>,
    /// `(route_id, augmentation)` of the routes table, likewise.
    pub route_tags: Loaded<Vec<(i32, String)>>,
    /// Frames found in a split's frames file with another split, one line each.
    pub misplaced_frames: Vec<String>,
}

impl Context {
    /// Reads a dataset directory; what cannot be read is recorded, not returned as an error.
    pub fn load(dir: &Path, options: &ValidateOptions, progress: &ProgressBar) -> Context {
        let manifest = Manifest::read(dir).map_err(|e| e.to_string());
        // The frames files, listed once (from the manifest) for every reader below.
        let parts = crate::dataset::frame_parts(dir).map_err(|e| e.to_string());
        let mut schemas = Vec::new();
        for table in Table::ALL {
            let files = match table {
                Table::Frames => parts.clone(),
                _ => table.files(dir).map_err(|e| e.to_string()),
            };
            match files {
                Ok(files) => schemas.extend(files.iter().map(|f| {
                    let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    (table, name, tables::file_schema(f).map_err(|e| e.to_string()))
                })),
                Err(e) => schemas.push((table, format!("{} table", table.name()), Err(e))),
            }
        }
        let (frames, images, thumbnails, misplaced_frames) = match parts
            .clone()
            .and_then(|parts| read_frames_and_images(&parts, options, progress).map_err(|e| e.to_string()))
        {
            Ok((f, i, t, m)) => (Ok(f), Ok(i), Ok(t), m),
            Err(e) => (Err(e.clone()), Err(e.clone()), Err(e), Vec::new()),
        };
        let frame_tags = parts.and_then(|parts| {
            let mut rows = Vec::new();
            for part in parts {
                rows.extend(read_tags(&part, &["frame_id", "route_id", "augmentation"]).map_err(|e| e.to_string())?);
            }
            Ok(rows)
        });
        Context {
            options: options.clone(),
            thumbnails,
            dir: dir.to_path_buf(),
            manifest,
            schemas,
            frames,
            images,
            routes: tables::read_routes(&dir.join(ROUTES_FILE)).map_err(|e| e.to_string()),
            classes: tables::read_classes(&dir.join(CLASSES_FILE)).map_err(|e| e.to_string()),
            frame_tags: frame_tags
                .map(|rows| rows.into_iter().map(|(ids, tag)| (ids[0], ids[1] as i32, tag)).collect()),
            misplaced_frames,
            route_tags: read_tags(&dir.join(ROUTES_FILE), &["route_id", "augmentation"])
                .map(|rows| rows.into_iter().map(|(ids, tag)| (ids[0] as i32, tag)).collect())
                .map_err(|e| e.to_string()),
        }
    }
}

/// Integer id columns (all but the last name) and the string column (the last) of a table.
fn read_tags(path: &Path, columns: &[&str]) -> Result<Vec<(Vec<i64>, String)>, DatasetError> {
    let mut rows = Vec::new();
    let (ids, tag) = columns.split_at(columns.len() - 1);
    for batch in tables::open_reader(path, Some(columns))? {
        let batch = batch.map_err(|e| DatasetError::Parquet { path: path.to_path_buf(), reason: e.to_string() })?;
        let c = tables::Columns::new(path, &batch);
        let tags = c.str(tag[0])?;
        let mut id_columns: Vec<Vec<i64>> = Vec::new();
        for name in ids {
            let values = match c.i64(name) {
                Ok(a) => a.values().to_vec(),
                Err(_) => c.i32(name)?.values().iter().map(|v| *v as i64).collect(),
            };
            id_columns.push(values);
        }
        for row in 0..batch.num_rows() {
            rows.push((id_columns.iter().map(|col| col[row]).collect(), tags.value(row).to_string()));
        }
    }
    Ok(rows)
}

fn decode(bytes: &[u8], thumbnail: bool) -> (DecodedImage, Option<Thumbnail>) {
    match image::load_from_memory_with_format(bytes, image::ImageFormat::Png) {
        Err(e) => (DecodedImage { result: Err(format!("not a decodable PNG: {e}")), pixel_hash: [0; 16] }, None),
        Ok(img) => {
            let mut hasher = Sha256::new();
            hasher.update(img.width().to_le_bytes());
            hasher.update(img.height().to_le_bytes());
            hasher.update(img.as_bytes());
            let mut pixel_hash = [0u8; 16];
            pixel_hash.copy_from_slice(&hasher.finalize()[..16]);
            let result = match img.color() {
                image::ColorType::Rgb8 => Ok((img.width(), img.height())),
                other => Err(format!("colour type {other:?}, not RGB8")),
            };
            let thumb =
                (thumbnail && result.is_ok()).then(|| Thumbnail::of_rgb(img.as_bytes(), img.width(), img.height()));
            (DecodedImage { result, pixel_hash }, thumb)
        }
    }
}

/// Which rows of a table of `rows` the pose check samples: all, or `n` drawn without
/// replacement from the seeded stream.
fn sample_rows(rows: usize, options: &ValidateOptions) -> Vec<bool> {
    match options.sample {
        None => vec![true; rows],
        Some(n) if n >= rows => vec![true; rows],
        Some(n) => {
            use rand::Rng;
            let mut order: Vec<usize> = (0..rows).collect();
            let mut rng = crate::seeding::stream(options.sample_seed, crate::seeding::Purpose::ValidateSample, 0);
            for i in 0..n {
                let j = rng.random_range(i..rows);
                order.swap(i, j);
            }
            let mut chosen = vec![false; rows];
            for &row in &order[..n] {
                chosen[row] = true;
            }
            chosen
        }
    }
}

type FramesAndImages = (Vec<FrameRecord>, Vec<DecodedImage>, Vec<Option<Thumbnail>>, Vec<String>);

/// Every frame of the frames files `parts` (in their order), its image decoded, and the frames
/// whose split is not their file's.
fn read_frames_and_images(
    parts: &[PathBuf],
    options: &ValidateOptions,
    progress: &ProgressBar,
) -> Result<FramesAndImages, DatasetError> {
    let mut rows = 0;
    for part in parts {
        rows += tables::row_count(part)?;
    }
    progress.set_length(rows);
    let sampled = sample_rows(rows as usize, options);
    let (mut frames, mut images, mut thumbnails, mut misplaced) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for item in tables::frame_batches(parts, None) {
        let (path, batch) = item?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let file_split = Split::ALL.into_iter().find(|s| name == crate::dataset::frames_file(*s));
        let first = frames.len();
        let records = tables::frame_records(path, &batch)?;
        if let Some(split) = file_split {
            misplaced.extend(records.iter().filter(|f| f.split != split).map(|f| {
                format!("{name}: frame_id {} (route {}) has split {}", f.frame_id, f.route_id, f.split.as_str())
            }));
        }
        frames.extend(records);
        let bytes = tables::Columns::new(path, &batch).image_bytes()?;
        let decoded: Vec<(DecodedImage, Option<Thumbnail>)> = (0..bytes.len())
            .into_par_iter()
            .map(|i| decode(bytes.value(i), sampled.get(first + i).copied().unwrap_or(false)))
            .collect();
        for (image, thumb) in decoded {
            images.push(image);
            thumbnails.push(thumb);
        }
        progress.inc(batch.num_rows() as u64);
    }
    Ok((frames, images, thumbnails, misplaced))
}

/// What one check concluded.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Pass(String),
    /// A summary and every offender (rows or files), one line each.
    Fail(String, Vec<String>),
    /// The check could not run (what it needs is unreadable; another check reports that).
    Skip(String),
}

/// An integrity check.
pub trait Check: Sync {
    /// Stable code, `V` and three digits.
    fn code(&self) -> &'static str;
    /// Short kebab-case name.
    fn name(&self) -> &'static str;
    fn run(&self, context: &Context) -> Outcome;
}

/// Status of a check in a report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Pass,
    Fail,
    Skip,
}

/// One check's line of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckReport {
    pub code: &'static str,
    pub name: &'static str,
    pub status: Status,
    pub message: String,
    pub offender_count: usize,
    /// The first [`MAX_LISTED`] offenders.
    pub offenders: Vec<String>,
}

/// The report of a validation run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub dataset: String,
    pub passed: bool,
    pub checks: Vec<CheckReport>,
}

impl Report {
    /// Human-readable report: one line per check, offenders indented below failures.
    pub fn to_text(&self) -> String {
        let mut out = format!("validate {}\n", self.dataset);
        for c in &self.checks {
            let tag = match c.status {
                Status::Pass => "ok  ",
                Status::Fail => "FAIL",
                Status::Skip => "skip",
            };
            out.push_str(&format!("{tag} {} {:<18} {}\n", c.code, c.name, c.message));
            for o in &c.offenders {
                out.push_str(&format!("       {o}\n"));
            }
            if c.offender_count > c.offenders.len() {
                out.push_str(&format!("       ... and {} more\n", c.offender_count - c.offenders.len()));
            }
        }
        let count = |s: Status| self.checks.iter().filter(|c| c.status == s).count();
        out.push_str(&format!(
            "checks: {} ok, {} failed, {} skipped -> {}\n",
            count(Status::Pass),
            count(Status::Fail),
            count(Status::Skip),
            if self.passed { "dataset is valid" } else { "dataset is NOT valid" }
        ));
        out
    }

    /// Codes of the failed checks.
    pub fn failed_codes(&self) -> Vec<&'static str> {
        self.checks.iter().filter(|c| c.status == Status::Fail).map(|c| c.code).collect()
    }
}

/// Runs every check on a dataset directory. A skipped check fails the run too: something it
/// needs could not be read.
pub fn validate(dir: &Path, progress: &ProgressBar) -> Report {
    validate_with(dir, &ValidateOptions::default(), progress)
}

/// [`validate`] with a sample size for the pose check, or another map.
pub fn validate_with(dir: &Path, options: &ValidateOptions, progress: &ProgressBar) -> Report {
    let context = Context::load(dir, options, progress);
    let checks = checks::all();
    let results: Vec<CheckReport> = checks
        .par_iter()
        .map(|check| {
            let (status, message, offenders) = match check.run(&context) {
                Outcome::Pass(m) => (Status::Pass, m, Vec::new()),
                Outcome::Fail(m, o) => (Status::Fail, m, o),
                Outcome::Skip(m) => (Status::Skip, m, Vec::new()),
            };
            CheckReport {
                code: check.code(),
                name: check.name(),
                status,
                message,
                offender_count: offenders.len(),
                offenders: offenders.into_iter().take(MAX_LISTED).collect(),
            }
        })
        .collect();
    let passed = results.iter().all(|c| c.status == Status::Pass);
    Report { dataset: dir.display().to_string(), passed, checks: results }
}

/// Describes a frame for an offender line.
pub fn frame_label(f: &FrameRecord) -> String {
    let file = crate::dataset::frames_file(f.split);
    format!("{file} frame_id {} (route {} frame {})", f.frame_id, f.route_id, f.frame_index)
}

/// `Pass` with `ok` when there are no offenders, else `Fail` with a count and `what`.
pub fn conclude(offenders: Vec<String>, ok: String, what: &str) -> Outcome {
    if offenders.is_empty() {
        Outcome::Pass(ok)
    } else {
        let first = offenders.first().cloned().unwrap_or_default();
        Outcome::Fail(format!("{} {what}; first: {first}", offenders.len()), offenders)
    }
}
