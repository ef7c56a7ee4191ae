//! Building a dataset from an orthophoto: plan the routes, cluster the frame positions into
//! classes, label every frame, then render and PNG-encode frames in parallel while one thread
//! streams them into the frames table row group by row group (memory stays bounded whatever
//! the route count). Everything is written into a staging directory beside the output, which
//! is renamed into place only when complete: an error or an interruption never leaves a
//! partial dataset under the output name.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use indicatif::ProgressBar;
use rayon::prelude::*;

use super::classes::{kmeans, Classes};
use super::labels::label_route;
use super::manifest::{sha256_file, Counts, FileEntry, ImageInfo, Manifest, SourceMap, ToolInfo};
use super::split::SplitRule;
use super::tables::{self, FRAMES_ROW_GROUP};
use super::{
    DatasetError, FrameRecord, RouteRecord, Source, Split, CARD_FILE, CLASSES_FILE, MANIFEST_FILE, PREVIEW_FILE,
    ROUTES_FILE,
};
use crate::augment::{Augmentation, Effect};
use crate::camera::{Camera, Pose, Renderer};
use crate::geo::{LatLon, OpenOptions, Orthophoto};
use crate::route::{plan_routes, Preset};
use crate::seeding::{stream, Purpose};

/// Row groups rendered ahead of the writer at most.
const WRITE_QUEUE: usize = 8;

/// What to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub map: PathBuf,
    pub out: PathBuf,
    pub preset: Preset,
    pub seed: u64,
    pub split: SplitRule,
    pub overwrite: bool,
    /// CRS for rasters that carry none.
    pub crs_override: Option<String>,
    /// Worker threads; `None` uses every core.
    pub threads: Option<usize>,
    /// The map's licence for the dataset card; `None`: known by the map's sha256, else unknown.
    pub map_licence: Option<String>,
}

/// What a build did and how long each stage took.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildSummary {
    pub routes: usize,
    pub frames: u64,
    pub classes: usize,
    pub train_frames: u64,
    pub test_frames: u64,
    pub bytes: u64,
    pub wall_s: f64,
    /// Planning, clustering and labelling (before the first frame is rendered).
    pub prepare_s: f64,
    /// Time spent rendering (and augmenting the augmented half), summed over threads.
    pub render_cpu_s: f64,
    /// Time spent PNG-encoding, summed over threads.
    pub encode_cpu_s: f64,
    /// Time the writer thread spent building batches and writing Parquet.
    pub write_s: f64,
    /// Wall time from the first render to the closed frames table.
    pub frames_wall_s: f64,
    pub threads: usize,
    /// Whether the map was held in memory (or read by windows through the tile cache).
    pub map_in_memory: bool,
}

impl BuildSummary {
    pub fn frames_per_s(&self) -> f64 {
        self.frames as f64 / self.frames_wall_s.max(1e-9)
    }
}

/// A directory beside the target that becomes the target when complete, and is removed if
/// dropped before that.
pub(crate) struct Staging {
    path: PathBuf,
    committed: bool,
}

fn sibling(target: &Path, tag: &str) -> Result<PathBuf, DatasetError> {
    let name = target.file_name().ok_or_else(|| DatasetError::Invalid {
        path: target.to_path_buf(),
        reason: "output path has no directory name".into(),
    })?;
    let parent = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    Ok(parent.join(format!(".{}.{tag}-{}", name.to_string_lossy(), std::process::id())))
}

impl Staging {
    /// Creates the staging directory of `target`, removing stale ones of builds that died.
    pub(crate) fn create(target: &Path) -> Result<Staging, DatasetError> {
        let path = sibling(target, "partial")?;
        let parent = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        std::fs::create_dir_all(&parent).map_err(DatasetError::io(&parent))?;
        remove_stale_siblings(target, &parent);
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(DatasetError::io(&path))?;
        }
        std::fs::create_dir(&path).map_err(DatasetError::io(&path))?;
        Ok(Staging { path, committed: false })
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Moves the staging directory to `target`; an existing target is replaced only with
    /// `overwrite`, and is kept until the new one is in place.
    pub(crate) fn commit(mut self, target: &Path, overwrite: bool) -> Result<(), DatasetError> {
        if target.exists() {
            if !overwrite {
                return Err(DatasetError::OutputExists { path: target.to_path_buf() });
            }
            let old = sibling(target, "old")?;
            std::fs::rename(target, &old).map_err(DatasetError::io(target))?;
            if let Err(e) = std::fs::rename(&self.path, target) {
                // Put the old dataset back before reporting.
                let _ = std::fs::rename(&old, target);
                return Err(DatasetError::Io { path: target.to_path_buf(), source: e });
            }
            std::fs::remove_dir_all(&old).map_err(DatasetError::io(&old))?;
        } else {
            std::fs::rename(&self.path, target).map_err(DatasetError::io(target))?;
        }
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Removes `.NAME.partial-PID` / `.NAME.old-PID` siblings whose process is gone.
fn remove_stale_siblings(target: &Path, parent: &Path) {
    let Some(name) = target.file_name().map(|n| n.to_string_lossy().to_string()) else { return };
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().to_string();
        for tag in ["partial", "old"] {
            let prefix = format!(".{name}.{tag}-");
            if let Some(pid) = file_name.strip_prefix(&prefix).and_then(|p| p.parse::<u32>().ok()) {
                let alive = Path::new(&format!("/proc/{pid}")).exists();
                if !alive || pid == std::process::id() {
                    let _ = std::fs::remove_dir_all(entry.path());
                }
            }
        }
    }
}

/// Manifest entries (sha256, size, rows) of every file in a dataset directory but the
/// manifest; `known` entries are taken as given instead of re-reading the file.
pub(crate) fn file_entries_with(
    dir: &Path,
    known: &BTreeMap<String, FileEntry>,
) -> Result<BTreeMap<String, FileEntry>, DatasetError> {
    let mut entries = BTreeMap::new();
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(DatasetError::io(dir))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n != MANIFEST_FILE && n != CARD_FILE)
        .collect();
    names.sort();
    for name in names {
        if let Some(entry) = known.get(&name) {
            entries.insert(name, entry.clone());
            continue;
        }
        let path = dir.join(&name);
        let (sha256, bytes) = sha256_file(&path)?;
        let rows = if name.ends_with(".parquet") { Some(tables::row_count(&path)?) } else { None };
        entries.insert(name, FileEntry { sha256, bytes, rows });
    }
    Ok(entries)
}

/// Encodes an RGB frame as PNG with the fast deflate settings.
///
/// # Errors
/// Encoder failure.
pub fn encode_png(rgb: &[u8], camera: &Camera, out: &mut Vec<u8>) -> Result<(), image::ImageError> {
    out.clear();
    PngEncoder::new_with_quality(&mut *out, CompressionType::Fast, FilterType::Avg).write_image(
        rgb,
        camera.width_px,
        camera.height_px,
        image::ExtendedColorType::Rgb8,
    )
}

/// A frame to render: its record and the camera pose.
struct FrameJob {
    record: FrameRecord,
    pose: Pose,
}

/// Builds a dataset as `options` says, reporting progress on `progress` (frames).
///
/// # Errors
/// Bad map, preset that does not fit the map, existing output without `overwrite`, I/O.
pub fn build_dataset(options: &BuildOptions, progress: &ProgressBar) -> Result<BuildSummary, DatasetError> {
    if options.out.exists() && !options.overwrite {
        return Err(DatasetError::OutputExists { path: options.out.clone() });
    }
    options.split.validate()?;
    options.preset.validate()?;
    if let Some(licence) = &options.map_licence {
        super::card::check_licence(licence)?;
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(options.threads.unwrap_or(0))
        .build()
        .map_err(|e| DatasetError::Invalid { path: options.out.clone(), reason: format!("thread pool: {e}") })?;
    pool.install(|| build_in_pool(options, progress, pool.current_num_threads()))
}

fn build_in_pool(options: &BuildOptions, progress: &ProgressBar, threads: usize) -> Result<BuildSummary, DatasetError> {
    let started = Instant::now();
    let map = Orthophoto::open(&options.map, &OpenOptions::with_crs(options.crs_override.clone()))?;
    let (map_sha256, map_bytes) = sha256_file(&options.map)?;
    let mut plan = plan_base_routes(options, &map)?;
    add_augmented_copies(&mut plan, &options.preset);
    let effects = effects_of(options)?;
    let prepare_s = started.elapsed().as_secs_f64();

    let staging = Staging::create(&options.out)?;
    let rendered = render_frames(options, &map, &plan.jobs, &effects, staging.path(), progress)?;
    write_route_tables(staging.path(), &map, &plan)?;

    let files = file_entries_with(staging.path(), &rendered.entries)?;
    let bytes = files.values().map(|f| f.bytes).sum();
    let manifest = manifest_of(options, &map, map_sha256, map_bytes, &plan, files);
    let counts = manifest.counts.clone();
    manifest.write(staging.path())?;
    staging.commit(&options.out, options.overwrite)?;
    Ok(BuildSummary {
        routes: counts.routes as usize,
        frames: counts.frames,
        classes: counts.classes as usize,
        train_frames: counts.train_frames,
        test_frames: counts.test_frames,
        bytes,
        wall_s: started.elapsed().as_secs_f64(),
        prepare_s,
        render_cpu_s: rendered.render_cpu_s,
        encode_cpu_s: rendered.encode_cpu_s,
        write_s: rendered.write_s,
        frames_wall_s: rendered.wall_s,
        threads,
        map_in_memory: map.pixels().in_memory(),
    })
}

/// Every frame to render and every route record, with the classes they are labelled by.
struct Plan {
    jobs: Vec<FrameJob>,
    routes: Vec<RouteRecord>,
    classes: Classes,
    centroid_lat_lons: Vec<LatLon>,
    class_counts: Vec<i64>,
}

/// Stage 1: plan the base routes, cluster all their frame positions into classes, split the
/// routes, and label every frame.
fn plan_base_routes(options: &BuildOptions, map: &Orthophoto) -> Result<Plan, DatasetError> {
    let preset = &options.preset;
    let plans = plan_routes(preset, &map.georef, options.seed)?;

    // Frame positions of every route, then classes over all of them.
    let planned: Vec<Vec<crate::route::PlannedFrame>> = plans.iter().map(|p| p.frames()).collect();
    let positions: Vec<_> = planned.iter().flatten().map(|f| f.position).collect();
    let classes = kmeans(&positions, preset.classes, options.seed)?;
    let lat_lons = map.georef.to_wgs84(&positions)?;
    let centroid_lat_lons = map.georef.to_wgs84(&classes.centroids)?;

    let sites = plans.iter().map(|p| (p.base_route_id as i32, p.path.at(p.path.length_m() / 2.0).0)).collect();
    let split_of = options.split.assign(&sites);

    let mut jobs = Vec::with_capacity(positions.len());
    let mut routes = Vec::with_capacity(plans.len());
    let mut class_counts = vec![0i64; classes.len()];
    for (route_index, (plan, frames)) in plans.iter().zip(&planned).enumerate() {
        let route_id = route_index as i32;
        let split = split_of.get(&(plan.base_route_id as i32)).copied().unwrap_or(Split::Train);
        let route_positions: Vec<_> = frames.iter().map(|f| f.position).collect();
        let headings: Vec<f64> = frames.iter().map(|f| f.heading_deg).collect();
        let labels = label_route(&route_positions, &headings, plan.end, &classes);
        let first_frame_id = jobs.len() as i64;
        for (frame_index, (frame, label)) in frames.iter().zip(labels).enumerate() {
            class_counts[label.class_id as usize] += 1;
            let frame_id = jobs.len() as i64;
            jobs.push(FrameJob {
                record: FrameRecord {
                    frame_id,
                    route_id,
                    frame_index: frame_index as i32,
                    split,
                    source: Source::Rendered,
                    augmentation: Augmentation::None,
                    position: frame.position,
                    lat_lon: lat_lons[frame_id as usize],
                    altitude_m: plan.altitude_m,
                    heading_deg: frame.heading_deg,
                    speed_mps: plan.speed_mps,
                    class_id: label.class_id,
                    next_class_id: label.next_class_id,
                    angle_sin: label.angle_sin,
                    angle_cos: label.angle_cos,
                    angle_deg: label.angle_deg,
                    dx_next_m: label.dx_next_m,
                    dy_next_m: label.dy_next_m,
                    outside_pixels: 0,
                },
                pose: Pose { position: frame.position, altitude_m: plan.altitude_m, heading_deg: frame.heading_deg },
            });
        }
        routes.push(RouteRecord {
            route_id,
            base_route_id: plan.base_route_id as i32,
            split,
            source: Source::Rendered,
            augmentation: Augmentation::None,
            mode: preset.mode.as_str().to_string(),
            start: plan.start,
            end: plan.end,
            altitude_m: plan.altitude_m,
            speed_mps: plan.speed_mps,
            capture_interval_s: plan.capture_interval_s,
            length_m: plan.path.length_m(),
            frame_count: frames.len() as i32,
            first_frame_id,
            plan: plan.path.vertices().to_vec(),
            source_files: Vec::new(),
            source_sha256: Vec::new(),
        });
    }
    Ok(Plan { jobs, routes, classes, centroid_lat_lons, class_counts })
}

/// Stage 2: the augmented half, copies of the base routes with one effect each, round-robin
/// over the preset's kinds.
fn add_augmented_copies(plan: &mut Plan, preset: &Preset) {
    let base_routes = plan.routes.len();
    for copy in 1..=preset.augmented_copies as usize {
        for base in 0..base_routes {
            let kind = preset.augment_kinds[(base + copy - 1) % preset.augment_kinds.len()];
            let mut route = plan.routes[base].clone();
            route.route_id = plan.routes.len() as i32;
            route.augmentation = kind;
            route.first_frame_id = plan.jobs.len() as i64;
            let first = plan.routes[base].first_frame_id as usize;
            for i in first..first + plan.routes[base].frame_count as usize {
                let mut job = FrameJob { record: plan.jobs[i].record.clone(), pose: plan.jobs[i].pose };
                job.record.frame_id = plan.jobs.len() as i64;
                job.record.route_id = route.route_id;
                job.record.augmentation = kind;
                plan.class_counts[job.record.class_id as usize] += 1;
                plan.jobs.push(job);
            }
            plan.routes.push(route);
        }
    }
}

/// The effect of each augmentation tag the preset uses, with imgaug's default parameters.
fn effects_of(options: &BuildOptions) -> Result<Vec<(Augmentation, Effect)>, DatasetError> {
    options
        .preset
        .augment_kinds
        .iter()
        .map(|k| Effect::default_for(k.as_str()).map(|e| (*k, e)))
        .collect::<Result<_, _>>()
        .map_err(|e| DatasetError::Invalid { path: options.out.clone(), reason: e.to_string() })
}

/// What writing the frames table produced and what it cost.
struct RenderedFrames {
    entries: BTreeMap<String, FileEntry>,
    render_cpu_s: f64,
    encode_cpu_s: f64,
    write_s: f64,
    wall_s: f64,
}

/// Stage 3: render, augment and PNG-encode every frame in parallel, row group by row group,
/// while one thread streams the row groups into the frames table, one file per split in `dir`.
fn render_frames(
    options: &BuildOptions,
    map: &Orthophoto,
    jobs: &[FrameJob],
    effects: &[(Augmentation, Effect)],
    dir: &Path,
    progress: &ProgressBar,
) -> Result<RenderedFrames, DatasetError> {
    let effect_of = |tag: Augmentation| effects.iter().find(|(k, _)| *k == tag).map(|(_, e)| e);
    let renderer = Renderer::new(map);
    progress.set_length(jobs.len() as u64);
    let frames_started = Instant::now();
    let render_ns = AtomicU64::new(0);
    let encode_ns = AtomicU64::new(0);

    // One thread writes row groups while the pool renders and encodes the next ones. The queue
    // holds up to WRITE_QUEUE row groups (~16 MB each), enough to ride out the stalls of
    // kernel writeback without letting memory grow with the dataset.
    let (sender, receiver) = mpsc::sync_channel::<(Vec<FrameRecord>, Vec<Vec<u8>>)>(WRITE_QUEUE);
    let mut table = tables::SplitWriters::new(dir);
    let writer = std::thread::spawn(move || -> Result<(BTreeMap<String, FileEntry>, f64), DatasetError> {
        let mut busy = 0.0;
        for (records, images) in receiver {
            let t = Instant::now();
            table.write_records(&records, &images)?;
            busy += t.elapsed().as_secs_f64();
        }
        let t = Instant::now();
        let entries = table.close()?;
        Ok((entries, busy + t.elapsed().as_secs_f64()))
    });

    let camera = options.preset.camera;
    let mut render_result = Ok(());
    for chunk in jobs.chunks(FRAMES_ROW_GROUP) {
        let encoded: Result<Vec<(FrameRecord, Vec<u8>)>, DatasetError> = chunk
            .par_iter()
            .map_init(
                || vec![0u8; camera.buffer_len()],
                |rgb, job| {
                    let t0 = Instant::now();
                    let stats =
                        renderer.render_into(&camera, &job.pose, rgb).map_err(|source| DatasetError::Render {
                            route_id: job.record.route_id,
                            frame_index: job.record.frame_index,
                            source,
                        })?;
                    if let Some(effect) = effect_of(job.record.augmentation) {
                        let raw = std::mem::take(rgb);
                        let mut image = image::RgbImage::from_raw(camera.width_px, camera.height_px, raw).ok_or(
                            DatasetError::Encode { frame_id: job.record.frame_id, reason: "frame buffer size".into() },
                        )?;
                        let mut rng = stream(options.seed, Purpose::Augment, job.record.frame_id as u64);
                        effect
                            .apply(&mut image, &mut rng)
                            .map_err(|source| DatasetError::Augment { frame_id: job.record.frame_id, source })?;
                        *rgb = image.into_raw();
                    }
                    let t1 = Instant::now();
                    // Room for an incompressible frame, so the buffer never regrows.
                    let mut png = Vec::with_capacity(camera.buffer_len() + 4096);
                    encode_png(rgb, &camera, &mut png)
                        .map_err(|e| DatasetError::Encode { frame_id: job.record.frame_id, reason: e.to_string() })?;
                    let t2 = Instant::now();
                    render_ns.fetch_add((t1 - t0).as_nanos() as u64, Ordering::Relaxed);
                    encode_ns.fetch_add((t2 - t1).as_nanos() as u64, Ordering::Relaxed);
                    let mut record = job.record.clone();
                    record.outside_pixels = stats.outside_pixels as i32;
                    Ok((record, png))
                },
            )
            .collect();
        match encoded {
            Ok(items) => {
                let (records, images): (Vec<_>, Vec<_>) = items.into_iter().unzip();
                if sender.send((records, images)).is_err() {
                    break; // the writer failed; its error is reported below
                }
                progress.inc(chunk.len() as u64);
            }
            Err(e) => {
                render_result = Err(e);
                break;
            }
        }
    }
    drop(sender);
    let written = writer
        .join()
        .map_err(|_| DatasetError::Invalid { path: dir.to_path_buf(), reason: "writer thread panicked".into() })?;
    render_result?;
    let (entries, write_s) = written?;
    Ok(RenderedFrames {
        entries,
        render_cpu_s: render_ns.into_inner() as f64 * 1e-9,
        encode_cpu_s: encode_ns.into_inner() as f64 * 1e-9,
        write_s,
        wall_s: frames_started.elapsed().as_secs_f64(),
    })
}

/// Stage 4: the routes and classes tables and the route preview, beside the frames table.
fn write_route_tables(dir: &Path, map: &Orthophoto, plan: &Plan) -> Result<(), DatasetError> {
    let class_records = super::classes::class_records(&plan.classes, &plan.centroid_lat_lons, &plan.class_counts);
    tables::write_routes(&dir.join(ROUTES_FILE), &plan.routes)?;
    tables::write_classes(&dir.join(CLASSES_FILE), &class_records)?;
    let plan_lines: Vec<_> = plan.routes.iter().map(|r| r.plan.clone()).collect();
    super::preview::write_preview(&dir.join(PREVIEW_FILE), map, &plan_lines, &plan.classes.centroids)
}

/// Stage 5: the manifest, listing `files` with their checksums.
fn manifest_of(
    options: &BuildOptions,
    map: &Orthophoto,
    map_sha256: String,
    map_bytes: u64,
    plan: &Plan,
    files: BTreeMap<String, FileEntry>,
) -> Manifest {
    let preset = &options.preset;
    let camera = preset.camera;
    let train_frames = plan.jobs.iter().filter(|j| j.record.split == Split::Train).count() as u64;
    let frames = plan.jobs.len() as u64;
    Manifest {
        schema_version: super::schema::SCHEMA_VERSION.to_string(),
        tool: ToolInfo::current(),
        source_map: SourceMap {
            licence: options.map_licence.clone().or_else(|| super::card::known_licence(&map_sha256)),
            ..SourceMap::describe(&options.map, map, map_sha256, map_bytes)
        },
        preset: preset.clone(),
        seed: options.seed,
        split: options.split.clone(),
        image: ImageInfo { width_px: camera.width_px, height_px: camera.height_px, format: "png".into() },
        spacing_m: preset.spacing_m(),
        augmentations: Augmentation::ALL.iter().map(|a| a.as_str().to_string()).collect(),
        counts: Counts {
            routes: plan.routes.len() as u64,
            frames,
            classes: plan.classes.len() as u64,
            train_frames,
            test_frames: frames - train_frames,
        },
        files,
        ingested: Vec::new(),
        release_of: None,
    }
}
