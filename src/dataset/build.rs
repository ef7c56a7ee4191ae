//! Building a dataset from an orthophoto: plan the routes, cluster the frame positions into
//! classes, label every frame, then render and PNG-encode frames in parallel while one thread
//! streams them into the frames table row group by row group (memory stays bounded whatever
//! the route count). Everything is written into a staging directory beside the output, which
//! is renamed into place only when complete: an error or an interruption never leaves a
//! partial dataset under the output name.
//!
//! A build can also be spread over machines: `build_shard` renders every N-th row group of
//! frames into a part of its own (each shard plans the same routes from the seed), and
//! `merge_shards` writes the dataset from the parts, byte for byte the one-machine build.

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
use super::staging::{file_entries_with, Staging};
use super::tables::{self, FRAMES_ROW_GROUP};
use super::{DatasetError, FrameRecord, RouteRecord, Source, Split, CLASSES_FILE, PREVIEW_FILE, ROUTES_FILE};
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

/// What a build refuses before any work: an existing output without `overwrite`, an invalid
/// split rule or preset, an unknown licence.
fn check_options(options: &BuildOptions) -> Result<(), DatasetError> {
    if options.out.exists() && !options.overwrite {
        return Err(DatasetError::OutputExists { path: options.out.clone() });
    }
    options.split.validate()?;
    options.preset.validate()?;
    if let Some(licence) = &options.map_licence {
        super::card::check_licence(licence)?;
    }
    Ok(())
}

/// Builds a dataset as `options` says, reporting progress on `progress` (frames).
///
/// # Errors
/// Bad map, preset that does not fit the map, existing output without `overwrite`, I/O.
pub fn build_dataset(options: &BuildOptions, progress: &ProgressBar) -> Result<BuildSummary, DatasetError> {
    check_options(options)?;
    let pool = pool_for(options)?;
    pool.install(|| build_in_pool(options, progress, pool.current_num_threads()))
}

/// What every machine of a build computes alike from its options: the map, its checksum, the
/// plan of every frame and route, and the effects of the augmented copies.
struct Prepared {
    map: Orthophoto,
    map_sha256: String,
    map_bytes: u64,
    plan: Plan,
    effects: Vec<(Augmentation, Effect)>,
}

fn prepare(options: &BuildOptions) -> Result<Prepared, DatasetError> {
    let map = Orthophoto::open(&options.map, &OpenOptions::with_crs(options.crs_override.clone()))?;
    let (map_sha256, map_bytes) = sha256_file(&options.map)?;
    let mut plan = plan_base_routes(options, &map)?;
    add_augmented_copies(&mut plan, &options.preset);
    let effects = effects_of(options)?;
    Ok(Prepared { map, map_sha256, map_bytes, plan, effects })
}

fn build_in_pool(options: &BuildOptions, progress: &ProgressBar, threads: usize) -> Result<BuildSummary, DatasetError> {
    let started = Instant::now();
    let prepared = prepare(options)?;
    let prepare_s = started.elapsed().as_secs_f64();
    let staging = Staging::create(&options.out)?;
    let chunks: Vec<&[FrameJob]> = prepared.plan.jobs.chunks(FRAMES_ROW_GROUP).collect();
    let sink = FrameSink::Splits(tables::SplitWriters::new(staging.path()));
    let rendered = render_frames(options, &prepared, &chunks, sink, progress)?;
    finish_dataset(options, &prepared, staging, rendered, (started, prepare_s, threads))
}

/// Writes the route tables and the manifest beside the frames of `rendered`, and moves the
/// dataset into place.
fn finish_dataset(
    options: &BuildOptions,
    prepared: &Prepared,
    staging: Staging,
    rendered: RenderedFrames,
    (started, prepare_s, threads): (Instant, f64, usize),
) -> Result<BuildSummary, DatasetError> {
    let Prepared { map, map_sha256, map_bytes, plan, .. } = prepared;
    write_route_tables(staging.path(), map, plan)?;
    let files = file_entries_with(staging.path(), &rendered.entries)?;
    let bytes = files.values().map(|f| f.bytes).sum();
    let manifest = manifest_of(options, map, map_sha256.clone(), *map_bytes, plan, files);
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
        ..rendered.summary(started, prepare_s, threads, map)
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

impl RenderedFrames {
    /// A build's summary with this writing's costs, the build's wall time so far and how the
    /// map was held; the counts at zero, for the caller to fill.
    fn summary(&self, started: Instant, prepare_s: f64, threads: usize, map: &Orthophoto) -> BuildSummary {
        BuildSummary {
            routes: 0,
            frames: 0,
            classes: 0,
            train_frames: 0,
            test_frames: 0,
            bytes: 0,
            wall_s: started.elapsed().as_secs_f64(),
            prepare_s,
            render_cpu_s: self.render_cpu_s,
            encode_cpu_s: self.encode_cpu_s,
            write_s: self.write_s,
            frames_wall_s: self.wall_s,
            threads,
            map_in_memory: map.pixels().in_memory(),
        }
    }
}

/// Where rendered row groups go: the frames table of a dataset (one file per split), or the
/// single frames file of a shard's part.
enum FrameSink {
    Splits(tables::SplitWriters),
    Part(Box<tables::TableWriter>),
}

impl FrameSink {
    fn write(&mut self, records: &[FrameRecord], images: &[Vec<u8>]) -> Result<(), DatasetError> {
        match self {
            FrameSink::Splits(writers) => writers.write_records(records, images),
            FrameSink::Part(writer) => {
                let batch = tables::frames_batch(records, images).map_err(|e| DatasetError::Invalid {
                    path: PathBuf::from(PART_FRAMES_FILE),
                    reason: e.to_string(),
                })?;
                writer.write(&batch)
            }
        }
    }

    fn close(self) -> Result<BTreeMap<String, FileEntry>, DatasetError> {
        match self {
            FrameSink::Splits(writers) => writers.close(),
            FrameSink::Part(writer) => Ok(BTreeMap::from([(PART_FRAMES_FILE.to_string(), writer.close()?)])),
        }
    }
}

/// Stage 3: render, augment and PNG-encode the frames of `chunks` (row groups of the plan's
/// jobs) in parallel, row group by row group, while one thread streams the row groups into
/// `sink`.
fn render_frames(
    options: &BuildOptions,
    prepared: &Prepared,
    chunks: &[&[FrameJob]],
    mut sink: FrameSink,
    progress: &ProgressBar,
) -> Result<RenderedFrames, DatasetError> {
    let effects = &prepared.effects;
    let effect_of = |tag: Augmentation| effects.iter().find(|(k, _)| *k == tag).map(|(_, e)| e);
    let renderer = Renderer::new(&prepared.map);
    progress.set_length(chunks.iter().map(|c| c.len() as u64).sum());
    let frames_started = Instant::now();
    let render_ns = AtomicU64::new(0);
    let encode_ns = AtomicU64::new(0);

    // One thread writes row groups while the pool renders and encodes the next ones. The queue
    // holds up to WRITE_QUEUE row groups (~16 MB each), enough to ride out the stalls of
    // kernel writeback without letting memory grow with the dataset.
    let (sender, receiver) = mpsc::sync_channel::<(Vec<FrameRecord>, Vec<Vec<u8>>)>(WRITE_QUEUE);
    let writer = std::thread::spawn(move || -> Result<(BTreeMap<String, FileEntry>, f64), DatasetError> {
        let mut busy = 0.0;
        for (records, images) in receiver {
            let t = Instant::now();
            sink.write(&records, &images)?;
            busy += t.elapsed().as_secs_f64();
        }
        let t = Instant::now();
        let entries = sink.close()?;
        Ok((entries, busy + t.elapsed().as_secs_f64()))
    });

    let camera = options.preset.camera;
    let mut render_result = Ok(());
    for chunk in chunks {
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
        .map_err(|_| DatasetError::Invalid { path: options.out.clone(), reason: "writer thread panicked".into() })?;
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

/// The frames file of a shard's part: its row groups, in order, all splits together.
pub const PART_FRAMES_FILE: &str = "frames.parquet";
/// The description of a shard's part ([`PartDescription`]).
pub const PART_FILE: &str = "part.json";
/// The version of a part's layout.
const PART_FORMAT: u32 = 1;

/// What a shard's part was rendered from and what it holds. The parts of one build agree on
/// everything but `index` and `frames`; shard `index` of `count` holds the row groups
/// `index`, `index + count`, ... of the build's frames.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartDescription {
    pub format: u32,
    pub index: u32,
    pub count: u32,
    pub map: PathBuf,
    pub map_sha256: String,
    pub preset: Preset,
    pub seed: u64,
    pub split: SplitRule,
    pub crs_override: Option<String>,
    pub map_licence: Option<String>,
    /// The sha256 of the plan: every frame's record and pose, every route.
    pub plan_sha256: String,
    /// Frames of the whole build.
    pub frames_total: u64,
    /// Frames of this part.
    pub frames: u64,
}

/// The sha256 of a plan, over every field of every frame job and route that the frames
/// depend on: shards that agree on it render the same build.
fn plan_sha256(plan: &Plan) -> String {
    use sha2::{Digest, Sha256};
    let mut hasher = Sha256::new();
    for job in &plan.jobs {
        let r = &job.record;
        hasher.update(r.frame_id.to_le_bytes());
        hasher.update(r.route_id.to_le_bytes());
        hasher.update(r.frame_index.to_le_bytes());
        hasher.update([r.split as u8]);
        hasher.update(r.augmentation.as_str().as_bytes());
        for v in [
            r.position.x_m,
            r.position.y_m,
            r.lat_lon.lat_deg,
            r.lat_lon.lon_deg,
            r.altitude_m,
            r.heading_deg,
            r.speed_mps,
            r.angle_sin,
            r.angle_cos,
            r.angle_deg,
            r.dx_next_m,
            r.dy_next_m,
            job.pose.position.x_m,
            job.pose.position.y_m,
            job.pose.altitude_m,
            job.pose.heading_deg,
        ] {
            hasher.update(v.to_le_bytes());
        }
        hasher.update(r.class_id.to_le_bytes());
        hasher.update(r.next_class_id.to_le_bytes());
    }
    for route in &plan.routes {
        hasher.update(route.route_id.to_le_bytes());
        hasher.update(route.first_frame_id.to_le_bytes());
        hasher.update(route.frame_count.to_le_bytes());
        for p in &route.plan {
            hasher.update(p.x_m.to_le_bytes());
            hasher.update(p.y_m.to_le_bytes());
        }
    }
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn pool_for(options: &BuildOptions) -> Result<rayon::ThreadPool, DatasetError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(options.threads.unwrap_or(0))
        .build()
        .map_err(|e| DatasetError::Invalid { path: options.out.clone(), reason: format!("thread pool: {e}") })
}

/// Renders shard `index` of `count` of the build `options` describes into a part at
/// `options.out` ([`PART_FILE`] and [`PART_FRAMES_FILE`]): every shard plans the whole build
/// from the seed, and renders every `count`-th row group of its frames. [`merge_shards`]
/// makes the dataset of the parts. The summary counts this part's frames.
///
/// # Errors
/// As [`build_dataset`]; a shard index not below the count.
pub fn build_shard(
    options: &BuildOptions,
    index: u32,
    count: u32,
    progress: &ProgressBar,
) -> Result<BuildSummary, DatasetError> {
    if count == 0 || index >= count {
        return Err(DatasetError::Invalid {
            path: options.out.clone(),
            reason: format!("shard {index}/{count}: the index must be below the count"),
        });
    }
    check_options(options)?;
    let pool = pool_for(options)?;
    pool.install(|| {
        let started = Instant::now();
        let prepared = prepare(options)?;
        let prepare_s = started.elapsed().as_secs_f64();
        let staging = Staging::create(&options.out)?;
        let chunks: Vec<&[FrameJob]> = prepared
            .plan
            .jobs
            .chunks(FRAMES_ROW_GROUP)
            .enumerate()
            .filter(|(k, _)| *k as u64 % u64::from(count) == u64::from(index))
            .map(|(_, chunk)| chunk)
            .collect();
        let frames_path = staging.path().join(PART_FRAMES_FILE);
        let sink = FrameSink::Part(Box::new(tables::TableWriter::create(&frames_path, tables::frames_schema())?));
        let rendered = render_frames(options, &prepared, &chunks, sink, progress)?;
        let jobs = chunks.iter().flat_map(|c| c.iter());
        let frames = chunks.iter().map(|c| c.len() as u64).sum();
        let train_frames = jobs.filter(|j| j.record.split == Split::Train).count() as u64;
        let description = PartDescription {
            format: PART_FORMAT,
            index,
            count,
            map: options.map.clone(),
            map_sha256: prepared.map_sha256.clone(),
            preset: options.preset.clone(),
            seed: options.seed,
            split: options.split.clone(),
            crs_override: options.crs_override.clone(),
            map_licence: options.map_licence.clone(),
            plan_sha256: plan_sha256(&prepared.plan),
            frames_total: prepared.plan.jobs.len() as u64,
            frames,
        };
        let path = staging.path().join(PART_FILE);
        let text = serde_json::to_string_pretty(&description)
            .map_err(|e| DatasetError::Invalid { path: path.clone(), reason: e.to_string() })?;
        std::fs::write(&path, text + "\n").map_err(DatasetError::io(&path))?;
        let bytes = rendered.entries.values().map(|f| f.bytes).sum();
        staging.commit(&options.out, options.overwrite)?;
        Ok(BuildSummary {
            routes: prepared.plan.routes.len(),
            frames,
            classes: prepared.plan.classes.len(),
            train_frames,
            test_frames: frames - train_frames,
            bytes,
            ..rendered.summary(started, prepare_s, pool.current_num_threads(), &prepared.map)
        })
    })
}

/// The part at `dir`: its description, read and checked.
fn read_part(dir: &Path) -> Result<PartDescription, DatasetError> {
    let path = dir.join(PART_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| DatasetError::Invalid {
        path: path.clone(),
        reason: format!("not a shard's part ({e}); make parts with `uavnav build --shard I/N`"),
    })?;
    let part: PartDescription = serde_json::from_str(&text)
        .map_err(|e| DatasetError::Invalid { path: path.clone(), reason: format!("not a part description: {e}") })?;
    if part.format != PART_FORMAT {
        return Err(DatasetError::Invalid {
            path,
            reason: format!("part format {} (this uavnav reads {PART_FORMAT})", part.format),
        });
    }
    Ok(part)
}

/// The first field (in the order of [`PartDescription`]) in which two parts' descriptions
/// differ, apart from the index and the frames of the part.
fn differing_field(a: &PartDescription, b: &PartDescription) -> Option<&'static str> {
    let fields = |p: &PartDescription| match serde_json::to_value(p) {
        Ok(serde_json::Value::Object(map)) => map,
        _ => serde_json::Map::new(),
    };
    let (a, b) = (fields(a), fields(b));
    const AGREED: [&str; 11] = [
        "format",
        "count",
        "map",
        "map_sha256",
        "preset",
        "seed",
        "split",
        "crs_override",
        "map_licence",
        "plan_sha256",
        "frames_total",
    ];
    AGREED.into_iter().find(|k| a.get(*k) != b.get(*k))
}

/// The rows of a part's frames file, taken row group by row group.
struct PartRows {
    path: PathBuf,
    batches: parquet::arrow::arrow_reader::ParquetRecordBatchReader,
    buffered: std::collections::VecDeque<(FrameRecord, Vec<u8>)>,
}

impl PartRows {
    fn open(dir: &Path) -> Result<PartRows, DatasetError> {
        let path = dir.join(PART_FRAMES_FILE);
        Ok(PartRows { batches: tables::open_reader(&path, None)?, path, buffered: Default::default() })
    }

    /// The next `n` rows.
    fn take(&mut self, n: usize) -> Result<(Vec<FrameRecord>, Vec<Vec<u8>>), DatasetError> {
        while self.buffered.len() < n {
            let Some(batch) = self.batches.next() else {
                return Err(DatasetError::Invalid {
                    path: self.path.clone(),
                    reason: "ends before the frames its description counts".into(),
                });
            };
            let batch = batch.map_err(|e| DatasetError::Invalid { path: self.path.clone(), reason: e.to_string() })?;
            let records = tables::frame_records(&self.path, &batch)?;
            let images = tables::Columns::new(&self.path, &batch).image_bytes()?;
            for (i, record) in records.into_iter().enumerate() {
                self.buffered.push_back((record, images.value(i).to_vec()));
            }
        }
        Ok(self.buffered.drain(..n).unzip())
    }
}

/// Writes the dataset at `out` from the parts of a sharded build ([`build_shard`]), one part
/// per shard: byte for byte the dataset a one-machine build with the same options writes. The
/// routes and classes are planned again here, from the map the parts name (checked by its
/// sha256), and every part's rows are checked against that plan.
///
/// # Errors
/// A missing, repeated or foreign part (named, with what differs), a map that changed, a part
/// whose rows are not the plan's, I/O.
pub fn merge_shards(
    parts: &[PathBuf],
    out: &Path,
    overwrite: bool,
    progress: &ProgressBar,
) -> Result<BuildSummary, DatasetError> {
    let started = Instant::now();
    if out.exists() && !overwrite {
        return Err(DatasetError::OutputExists { path: out.to_path_buf() });
    }
    let Some(first_dir) = parts.first() else {
        return Err(DatasetError::Invalid { path: out.to_path_buf(), reason: "no parts to merge".into() });
    };
    let described: Vec<PartDescription> = parts.iter().map(|p| read_part(p)).collect::<Result<_, _>>()?;
    let first = &described[0];
    for (dir, part) in parts.iter().zip(&described) {
        if let Some(field) = differing_field(first, part) {
            return Err(DatasetError::Invalid {
                path: dir.join(PART_FILE),
                reason: format!("a part of another build than {}: its `{field}` differs", first_dir.display()),
            });
        }
    }
    let mut by_index: Vec<Option<usize>> = vec![None; first.count as usize];
    for (n, part) in described.iter().enumerate() {
        let slot = &mut by_index[part.index as usize];
        if let Some(other) = slot {
            return Err(DatasetError::Invalid {
                path: parts[n].clone(),
                reason: format!(
                    "shard {}/{} is given twice (also {})",
                    part.index,
                    part.count,
                    parts[*other].display()
                ),
            });
        }
        *slot = Some(n);
    }
    if let Some(missing) = by_index.iter().position(Option::is_none) {
        return Err(DatasetError::Invalid {
            path: out.to_path_buf(),
            reason: format!("no part of shard {missing}/{} among the {} given", first.count, parts.len()),
        });
    }
    let options = BuildOptions {
        map: first.map.clone(),
        out: out.to_path_buf(),
        preset: first.preset.clone(),
        seed: first.seed,
        split: first.split.clone(),
        overwrite,
        crs_override: first.crs_override.clone(),
        threads: None,
        map_licence: first.map_licence.clone(),
    };
    let prepared = prepare(&options)?;
    if prepared.map_sha256 != first.map_sha256 {
        return Err(DatasetError::Invalid {
            path: first.map.clone(),
            reason: format!(
                "sha256 {} is not that of the map the parts were rendered from ({})",
                prepared.map_sha256, first.map_sha256
            ),
        });
    }
    if plan_sha256(&prepared.plan) != first.plan_sha256 || prepared.plan.jobs.len() as u64 != first.frames_total {
        return Err(DatasetError::Invalid {
            path: first_dir.join(PART_FILE),
            reason: "the parts' plan is not the one this uavnav makes of their options (another version?)".into(),
        });
    }
    let prepare_s = started.elapsed().as_secs_f64();
    let staging = Staging::create(out)?;
    let mut sink = FrameSink::Splits(tables::SplitWriters::new(staging.path()));
    let mut readers: Vec<PartRows> =
        by_index.iter().map(|n| PartRows::open(&parts[n.unwrap_or(0)])).collect::<Result<_, _>>()?;
    progress.set_length(prepared.plan.jobs.len() as u64);
    let frames_started = Instant::now();
    let mut write_s = 0.0;
    for (k, chunk) in prepared.plan.jobs.chunks(FRAMES_ROW_GROUP).enumerate() {
        let shard = k % readers.len();
        let (records, images) = readers[shard].take(chunk.len())?;
        for (record, job) in records.iter().zip(chunk) {
            let planned = FrameRecord { outside_pixels: record.outside_pixels, ..job.record.clone() };
            if *record != planned {
                return Err(DatasetError::Invalid {
                    path: readers[shard].path.clone(),
                    reason: format!("frame {} is not the plan's frame {}", record.frame_id, job.record.frame_id),
                });
            }
        }
        let t = Instant::now();
        sink.write(&records, &images)?;
        write_s += t.elapsed().as_secs_f64();
        progress.inc(chunk.len() as u64);
    }
    for (shard, reader) in readers.iter_mut().enumerate() {
        if !reader.buffered.is_empty() || reader.batches.next().is_some() {
            return Err(DatasetError::Invalid {
                path: reader.path.clone(),
                reason: format!("shard {shard} holds more frames than the plan gives it"),
            });
        }
    }
    let t = Instant::now();
    let entries = sink.close()?;
    write_s += t.elapsed().as_secs_f64();
    let rendered = RenderedFrames {
        entries,
        render_cpu_s: 0.0,
        encode_cpu_s: 0.0,
        write_s,
        wall_s: frames_started.elapsed().as_secs_f64(),
    };
    finish_dataset(&options, &prepared, staging, rendered, (started, prepare_s, 1))
}
