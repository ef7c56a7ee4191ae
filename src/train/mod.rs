//! Training the navigator on a dataset, on CPU: by default the backbone is frozen and its
//! features come from the cache, so an epoch costs only the transformer; with `fine_tune` the
//! backbone trains with it on the frames' pixels (see [`crate::models::backbone`]). Windows are K
//! consecutive frames of a route (the first ones padded with the route's first frame) plus the route's end frame;
//! displacement guidance comes from the frames' positions. AdamW with cosine warm restarts;
//! a line per epoch (loss, angle error, class accuracy on the test split), a CSV log, and the
//! model (safetensors plus a JSON config, [`crate::models::saved`]) after every epoch. A
//! resume point ([`resume`]) at every epoch's end and every few minutes inside one lets a
//! stopped training continue to the same bytes.

pub mod classifier;
pub mod features;
pub mod resume;
pub mod rollout_cache;
pub mod rollouts;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use self::features::{dataset_frames, DatasetFeatures, FeatureCache};
use self::rollout_cache::RolloutCache;
use self::rollouts::{Pilot, Rollout, RolloutEnd};
use crate::augment::Augmentation;
use crate::dataset::manifest::{sha256_file, Manifest};
use crate::dataset::{tables, FrameRecord, Split, ROUTES_FILE};
use crate::models::angle_robust::{
    fresh, parameter_count, set_input_statistics, trainable, AngleRobust, Config, Variant,
};
use crate::models::backbone::{input_batch, weight_tensors, BackboneKind, Frozen, Trainable};
use crate::models::head::{FlyingHead, HeadError, Input, PackedHead, Targets, Workspace};
use crate::models::saved::{
    displacement_guidance, ModelConfig, BACKBONE_FILE, CONFIG_FILE, MODEL_FORMAT, WEIGHTS_FILE,
};
pub use crate::models::saved::{RolloutOptions, TrainOptions};
use crate::nn::adamw::{AdamW, FlatAdamW};

pub const LOG_FILE: &str = "log.csv";
const LOG_HEADER: &str = "epoch,lr,loss,test_angle_error_deg,test_class_accuracy,seconds\n";
/// Mixed into the seed of a trained backbone's starting weights, so they do not share the
/// navigator's stream.
const BACKBONE_SEED: u64 = 0xB4C4_B0E5;

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Features(#[from] self::features::FeatureError),
    #[error(transparent)]
    Model(#[from] crate::models::mobilenet_v2::ModelError),
    #[error(transparent)]
    Saved(#[from] crate::models::saved::SavedError),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Head(#[from] HeadError),
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::Io { path: path.to_path_buf(), reason: e.to_string() }
}

/// One epoch's figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub lr: f64,
    pub loss: f64,
    pub test_angle_error_deg: f64,
    /// Share of test windows whose current class is right (`None` without that head).
    pub test_class_accuracy: Option<f64>,
    pub seconds: f64,
}

/// How one invocation of [`train`] runs, beside the recipe: whether it continues the training in
/// its directory, how often it leaves an exact resume point, and when it stops early.
#[derive(Debug, Clone, Default)]
pub struct Control {
    /// Continue from `resume.safetensors` (exactly) or, for a model trained before those were
    /// written, from the last epoch's weights with fresh optimiser moments.
    pub resume: bool,
    /// Leave a resume point inside an epoch at least this often (one is always written at the
    /// end of every epoch).
    pub checkpoint_every: Option<Duration>,
    /// Stop after this many batches of this invocation, leaving a resume point.
    pub max_batches: Option<usize>,
}

/// A point in a training: `batch` batches of epoch `epoch` (from 0) done, of `batches`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub epoch: usize,
    pub batch: usize,
    pub batches: usize,
}

/// What an invocation of [`train`] did.
#[derive(Debug, Clone)]
pub struct Trained {
    pub config: ModelConfig,
    /// Where it continued from, and whether exactly (optimiser state and random stream
    /// restored) or from an older checkpoint's weights alone.
    pub resumed: Option<(Point, bool)>,
    /// Where it stopped, if `max_batches` ended it before the last epoch did.
    pub stopped: Option<Point>,
    /// Sets of rollouts flown, and read back from the rollout cache.
    pub rollout_sets: (usize, usize),
}

/// A training window: frame indices (into the features table) oldest first, then the end.
struct Window {
    frames: Vec<usize>,
    end: usize,
    target: usize,
}

/// Windows of every route of a split, and the displacement guidance of each.
fn windows(data: &DatasetFeatures, end_of_base: &BTreeMap<i32, usize>, k: usize, split: Split) -> Vec<Window> {
    let mut by_route: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
    for (i, r) in data.records.iter().enumerate() {
        if r.split == split {
            by_route.entry(r.route_id).or_default().push(i);
        }
    }
    let mut out = Vec::new();
    for members in by_route.values_mut() {
        members.sort_by_key(|&i| data.records[i].frame_index);
        let base = data.records[members[0]].route_id;
        let end = end_of_base.get(&base).copied().unwrap_or(members[members.len() - 1]);
        for t in 0..members.len() {
            let frames: Vec<usize> = (0..k).map(|j| members[(t + j + 1).saturating_sub(k)]).collect();
            out.push(Window { frames, end, target: members[t] });
        }
    }
    out
}

/// A batch as the packed head reads it: each distinct frame's features once, each token's slot
/// among them, the displacement guidance and the targets. Its buffers are kept from batch to
/// batch.
#[derive(Default)]
struct WindowBatch {
    /// Per feature row: its slot in this batch, or `u32::MAX` (reset after every batch).
    slot_of: Vec<u32>,
    frames: Vec<usize>,
    features: Vec<f32>,
    slots: Vec<u32>,
    displacements: Vec<f32>,
    angle: Vec<f32>,
    current: Vec<u32>,
    next: Vec<u32>,
}

impl WindowBatch {
    /// Fills the batch from `windows`; with `noise`, each window's moves are turned by one
    /// random angle within +-`noise_deg` (the targets stay those of the true positions), so the
    /// model cannot simply continue its own past moves: in closed loop those moves are its own,
    /// possibly wrong, output.
    fn fill(
        &mut self,
        data: &DatasetFeatures,
        windows: &[&Window],
        classes: usize,
        mut noise: Option<(&mut ChaCha8Rng, f64)>,
    ) {
        self.slot_of.resize(data.records.len(), u32::MAX);
        for &f in &self.frames {
            self.slot_of[f] = u32::MAX;
        }
        self.frames.clear();
        self.features.clear();
        self.slots.clear();
        self.displacements.clear();
        self.angle.clear();
        self.current.clear();
        self.next.clear();
        for w in windows {
            for &f in w.frames.iter().chain(std::iter::once(&w.end)) {
                if self.slot_of[f] == u32::MAX {
                    self.slot_of[f] = self.frames.len() as u32;
                    self.frames.push(f);
                    self.features.extend_from_slice(data.row(f));
                }
                self.slots.push(self.slot_of[f]);
            }
            let positions: Vec<(f64, f64)> =
                w.frames.iter().map(|&f| (data.records[f].position.x_m, data.records[f].position.y_m)).collect();
            let turn = match noise.as_mut() {
                Some((rng, noise_deg)) if *noise_deg > 0.0 => rng.random_range(-*noise_deg..=*noise_deg).to_radians(),
                _ => 0.0,
            };
            let (sin, cos) = (turn.sin() as f32, turn.cos() as f32);
            for [x, y] in displacement_guidance(&positions) {
                self.displacements.extend([x * cos - y * sin, x * sin + y * cos]);
            }
            let r = &data.records[w.target];
            self.angle.extend([r.angle_sin as f32, r.angle_cos as f32]);
            self.current.push((r.class_id.max(0) as u32).min(classes as u32 - 1));
            self.next.push((r.next_class_id.max(0) as u32).min(classes as u32 - 1));
        }
    }

    fn input(&self) -> Input<'_> {
        Input { features: &self.features, slots: &self.slots, displacements: &self.displacements }
    }

    fn targets(&self) -> Targets<'_> {
        Targets { angle: &self.angle, current: &self.current, next: &self.next }
    }

    /// The batch as the candle model reads it (the fine-tuned backbone's path): features
    /// `[windows, K + 1, width]`, one row per token.
    fn tensors(&self, width: usize) -> Result<Batch, TrainError> {
        let b = self.current.len();
        let tokens = self.slots.len() / b.max(1);
        let features: Vec<f32> = self
            .slots
            .iter()
            .flat_map(|&s| self.features[s as usize * width..(s as usize + 1) * width].iter().copied())
            .collect();
        let device = Device::Cpu;
        Ok(Batch {
            features: Tensor::from_vec(features, (b, tokens, width), &device)?,
            displacements: Tensor::from_vec(self.displacements.clone(), (b, tokens, 2), &device)?,
            angle: Tensor::from_vec(self.angle.clone(), (b, 2), &device)?,
            current: Tensor::from_vec(self.current.clone(), b, &device)?,
            next: Tensor::from_vec(self.next.clone(), b, &device)?,
        })
    }
}

struct Batch {
    features: Tensor,
    displacements: Tensor,
    angle: Tensor,
    current: Tensor,
    next: Tensor,
}

/// Route ids of rollouts start here, far above any dataset's.
const ROLLOUT_ROUTE_BASE: i32 = 100_000_000;

/// Stream bases of the rollouts' seeds: the expert's at 0, the n-th DAgger navigator's at
/// (n + 1) times this, far above any route's block of 1,000 streams.
const PILOT_STREAMS: u64 = 1 << 40;

/// Each route's end frame, as an index into `records` (a dataset's frames in frame-id order):
/// the last frame of its un-augmented copy (the loop renders the end point clean).
fn end_frames(dataset: &Path, records: &[FrameRecord]) -> Result<BTreeMap<i32, usize>, TrainError> {
    let routes = tables::read_routes(&dataset.join(ROUTES_FILE))?;
    let mut last_frame: BTreeMap<i32, usize> = BTreeMap::new();
    for (i, r) in records.iter().enumerate() {
        let entry = last_frame.entry(r.route_id).or_insert(i);
        if records[*entry].frame_index < r.frame_index {
            *entry = i;
        }
    }
    let clean_of_base: BTreeMap<i32, i32> =
        routes.iter().filter(|r| r.augmentation == Augmentation::None).map(|r| (r.base_route_id, r.route_id)).collect();
    Ok(routes
        .iter()
        .filter_map(|r| {
            let clean = clean_of_base.get(&r.base_route_id).copied().unwrap_or(r.route_id);
            last_frame.get(&clean).map(|&i| (r.route_id, i))
        })
        .collect())
}

/// One pilot's set of rollouts over the train routes: flown, or read back from the rollout cache.
pub struct RolloutSet {
    /// `expert`, or the navigator's model directory.
    pub pilot: String,
    pub rollouts: Vec<Rollout>,
    /// Read back from the cache rather than flown.
    pub kept: bool,
    /// The time it took, seconds.
    pub seconds: f64,
}

/// A DAgger navigator to fly: its packed head and the sha256 of its model files.
pub struct DaggerPilot {
    pub dir: String,
    pub head: FlyingHead,
    pub files: BTreeMap<String, String>,
}

/// What a set of rollouts is flown with: the key of its file in the rollout cache.
#[derive(Serialize)]
struct SetDescription<'a> {
    format: u32,
    pilot: &'a str,
    model_files: Option<&'a BTreeMap<String, String>>,
    backbone_sha256: &'a str,
    dataset_manifest_sha256: &'a str,
    options: RolloutOptions,
    flights_per_route: usize,
    seed: u64,
    stream_base: u64,
}

/// Flies the sets of rollouts `options` asks for over the train routes (the noisy expert's,
/// then each DAgger navigator's), or reads them back from the rollout cache beside `cache`;
/// a set flown is kept there. `end_features` holds each route's end-frame features.
#[allow(clippy::too_many_arguments)]
fn rollout_sets(
    dataset: &Path,
    end_features: &BTreeMap<i32, Vec<f32>>,
    backbone: &Frozen,
    navigators: &[DaggerPilot],
    cache: &FeatureCache,
    (backbone_sha256, manifest_sha256): (&str, &str),
    (options, seed): (&RolloutOptions, u64),
    progress: &indicatif::ProgressBar,
) -> Result<Vec<RolloutSet>, TrainError> {
    let kept = RolloutCache::new(cache.dir(), backbone.width());
    // The parts of the options a set's flights depend on; the pilots and counts are its own.
    let flown_with =
        RolloutOptions { per_route: 0, dagger: Vec::new(), dagger_per_route: 0, map: None, ..options.clone() };
    // The simulator is opened for the first set to fly, or at once for a map given by name, so
    // that a wrong one is refused even when every set is read back.
    let open_world = || {
        let map = options.map.as_ref().map(PathBuf::from);
        crate::sim::world::World::open_split(dataset, map.as_deref(), None, Split::Train, true)
            .map_err(|e| TrainError::Invalid(format!("rollouts: {e}")))
    };
    let mut world = options.map.is_some().then(open_world).transpose()?;
    let mut classes = None;
    let end_features = |route_id: i32| end_features.get(&route_id).cloned();
    // Each pilot with its model files, flights per route and stream base: the expert's streams
    // start at 0, the n-th navigator's (from 0) at n + 1 times PILOT_STREAMS.
    type Files<'f> = Option<&'f BTreeMap<String, String>>;
    let mut pilots: Vec<(String, Pilot<'_>, Files<'_>, usize, u64)> = Vec::new();
    if options.per_route > 0 {
        pilots.push(("expert".into(), Pilot::Expert, None, options.per_route, 0));
    }
    for (n, navigator) in navigators.iter().enumerate() {
        let pilot = Pilot::Navigator { model: &navigator.head, beta: options.dagger_beta };
        let base = (n as u64 + 1) * PILOT_STREAMS;
        pilots.push((navigator.dir.clone(), pilot, Some(&navigator.files), options.dagger_per_route, base));
    }
    let mut sets = Vec::with_capacity(pilots.len());
    for (name, pilot, files, per_route, stream_base) in pilots {
        let description = serde_json::to_string(&SetDescription {
            format: rollout_cache::FORMAT,
            pilot: if files.is_some() { "navigator" } else { "expert" },
            model_files: files,
            backbone_sha256,
            dataset_manifest_sha256: manifest_sha256,
            options: flown_with.clone(),
            flights_per_route: per_route,
            seed,
            stream_base,
        })
        .map_err(|e| TrainError::Invalid(format!("rollouts of {name}: {e}")))?;
        let started = Instant::now();
        if let Some(rollouts) = kept.read(&description) {
            sets.push(RolloutSet { pilot: name, rollouts, kept: true, seconds: started.elapsed().as_secs_f64() });
            continue;
        }
        if world.is_none() {
            world = Some(open_world()?);
        }
        if classes.is_none() {
            classes = Some(crate::dataset::classes::Classes {
                centroids: tables::read_classes(&dataset.join(crate::dataset::CLASSES_FILE))?
                    .into_iter()
                    .map(|c| c.centroid)
                    .collect(),
            });
        }
        let (Some(world), Some(classes)) = (&world, &classes) else {
            return Err(TrainError::Invalid("rollouts: the simulator was not opened".into()));
        };
        let what = if files.is_some() { format!("DAgger rollouts of {name}") } else { "expert rollouts".to_string() };
        progress.reset();
        progress.set_message(what.clone());
        let rollouts = rollouts::rollouts(
            world,
            classes,
            backbone,
            options,
            pilot,
            per_route,
            &end_features,
            (seed, stream_base),
            progress,
        )
        .map_err(|e| TrainError::Invalid(format!("{what}: {e}")))?;
        progress.finish_and_clear();
        kept.write(&description, &rollouts).map_err(|e| TrainError::Invalid(format!("rollout cache: {e}")))?;
        sets.push(RolloutSet { pilot: name, rollouts, kept: false, seconds: started.elapsed().as_secs_f64() });
    }
    Ok(sets)
}

/// How one pilot's rollouts ended: a closed-loop score of it alone over the train routes.
#[derive(Debug, Clone, Serialize)]
pub struct PilotOutcome {
    pub pilot: String,
    pub flights: usize,
    pub frames: usize,
    /// Flights that came within one step (`step_m`) of the end, where a rollout stops.
    pub reached: usize,
    /// Flights whose closest approach was within 25 m (the benchmark's SR@25 criterion).
    pub within_25_m: usize,
    /// Flights by how they ended.
    pub ends: BTreeMap<String, usize>,
    /// Median closest approach to the end, metres.
    pub closest_m_median: Option<f64>,
    /// [`rollout_cache::digest`] of the set: equal, the same flights and frames.
    pub sha256: String,
    /// [`rollout_cache::flights_digest`]: the flights without the frames' features.
    pub flights_sha256: String,
}

impl PilotOutcome {
    pub fn of(set: &RolloutSet) -> PilotOutcome {
        let rollouts = &set.rollouts;
        let mut closest: Vec<f64> = rollouts.iter().map(|r| r.closest_m).collect();
        closest.sort_by(f64::total_cmp);
        let ends = RolloutEnd::ALL
            .into_iter()
            .map(|end| (end.name().to_string(), rollouts.iter().filter(|r| r.end == end).count()))
            .collect();
        PilotOutcome {
            pilot: set.pilot.clone(),
            flights: rollouts.len(),
            frames: rollouts.iter().map(|r| r.frames.len()).sum(),
            reached: rollouts.iter().filter(|r| r.end == RolloutEnd::Reached).count(),
            within_25_m: closest.iter().filter(|d| **d <= 25.0).count(),
            ends,
            closest_m_median: match closest.len() {
                0 => None,
                n if n % 2 == 1 => Some(closest[n / 2]),
                n => Some((closest[n / 2 - 1] + closest[n / 2]) / 2.0),
            },
            sha256: rollout_cache::digest(rollouts),
            flights_sha256: rollout_cache::flights_digest(rollouts),
        }
    }
}

/// DAgger's choice of iteration without the test routes: of `navigators` (each iteration's
/// own rollouts over the train routes), the one whose flights reached the end most often; of
/// equals, the one with the smaller median closest approach, then the earlier. `None` when
/// there is none.
pub fn chosen_navigator(navigators: &[PilotOutcome]) -> Option<usize> {
    let closest = |o: &PilotOutcome| o.closest_m_median.unwrap_or(f64::INFINITY);
    (0..navigators.len()).reduce(|best, i| {
        let (a, b) = (&navigators[best], &navigators[i]);
        let better = b.reached > a.reached || (b.reached == a.reached && closest(b) < closest(a));
        if better {
            i
        } else {
            best
        }
    })
}

/// The rollouts `options` asks for over the train routes of `dataset`, exactly as a training
/// with these options and `seed` flies them (the same streams, the same rollout cache beside
/// the features in `cache_dir`): read back where a training or an earlier call flew them,
/// flown and kept otherwise. Their outcomes ([`PilotOutcome`]) score each navigator there.
///
/// # Errors
/// Unreadable dataset, backbone weights or navigators (or navigators of other backbone
/// features); a cache or simulator failure.
pub fn rollout_outcomes(
    dataset: &Path,
    backbone_weights: &Path,
    options: &RolloutOptions,
    seed: u64,
    cache_dir: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<Vec<RolloutSet>, TrainError> {
    if options.per_route == 0 && options.dagger.is_empty() {
        return Err(TrainError::Invalid("no rollouts asked for: give navigators to fly, or expert rollouts".into()));
    }
    let (backbone_sha256, _) = sha256_file(backbone_weights)?;
    let backbone = Frozen::open(BackboneKind::MobilenetV2, backbone_weights)?;
    let navigators = options
        .dagger
        .iter()
        .map(|dir| dagger_navigator(Path::new(dir), &backbone_sha256, backbone.width()))
        .collect::<Result<Vec<_>, _>>()?;
    let (manifest_sha256, _) = sha256_file(&dataset.join(crate::dataset::MANIFEST_FILE))?;
    let cache = FeatureCache::open(cache_dir, backbone.width(), &backbone_sha256)?;
    // Only the end frames' features are needed: the flights render their own views.
    let records = tables::read_frame_records_in(dataset)?;
    let end_of_route = end_frames(dataset, &records)?;
    let wanted = end_of_route.values().map(|&i| records[i].frame_id).collect();
    let by_frame = self::features::frames_features(dataset, &backbone, &cache, &wanted)?;
    let end_features = end_of_route
        .iter()
        .filter_map(|(&route, &i)| Some((route, by_frame.get(&records[i].frame_id)?.clone())))
        .collect();
    rollout_sets(
        dataset,
        &end_features,
        &backbone,
        &navigators,
        &cache,
        (&backbone_sha256, &manifest_sha256),
        (options, seed),
        progress,
    )
}

/// Appends the frames of the rollout sets to `data` as train-split routes of their own
/// (positions dead-reckoned, labels the oracle's headings), each ending on its base route's
/// end frame. The sets are consumed: each rollout's features are dropped once copied, so that a
/// training over many rollouts does not hold them twice. Returns (sets flown, sets read back).
fn add_rollouts(
    data: &mut DatasetFeatures,
    end_of_route: &mut BTreeMap<i32, usize>,
    sets: Vec<RolloutSet>,
) -> (usize, usize) {
    let kept = sets.iter().filter(|set| set.kept).count();
    let tally = (sets.len() - kept, kept);
    let template_of: BTreeMap<i32, usize> =
        data.records.iter().enumerate().rev().map(|(i, r)| (r.route_id, i)).collect();
    let frames: usize = sets.iter().flat_map(|set| &set.rollouts).map(|r| r.frames.len()).sum();
    data.records.reserve(frames);
    data.features.reserve(frames.saturating_mul(data.width));
    let mut next_frame_id = -1i64;
    for (n, rollout) in sets.into_iter().flat_map(|set| set.rollouts).enumerate() {
        let (Some(&template), Some(&end)) = (template_of.get(&rollout.route_id), end_of_route.get(&rollout.route_id))
        else {
            continue;
        };
        let route_id = ROLLOUT_ROUTE_BASE + n as i32;
        end_of_route.insert(route_id, end);
        for (step, frame) in rollout.frames.into_iter().enumerate() {
            let mut record = data.records[template].clone();
            let (sin, cos) = frame.expert_heading_deg.to_radians().sin_cos();
            record.frame_id = next_frame_id;
            record.route_id = route_id;
            record.frame_index = step as i32;
            record.split = Split::Train;
            record.augmentation = Augmentation::None;
            record.position = frame.position_dr;
            record.heading_deg = frame.expert_heading_deg;
            record.angle_sin = sin;
            record.angle_cos = cos;
            record.angle_deg = frame.expert_heading_deg;
            record.class_id = frame.class_id;
            record.next_class_id = frame.next_class_id;
            data.records.push(record);
            data.features.extend_from_slice(&frame.features);
            next_frame_id -= 1;
        }
    }
    tally
}

/// A navigator to fly for DAgger rollouts: it must read the features this training caches (the
/// same frozen backbone weights, the same width).
fn dagger_navigator(dir: &Path, backbone_sha256: &str, width: usize) -> Result<DaggerPilot, TrainError> {
    let loaded = crate::models::saved::load(dir)
        .map_err(|e| TrainError::Invalid(format!("DAgger navigator {}: {e}", dir.display())))?;
    let saved = &loaded.config;
    if saved.backbone_trained || saved.backbone_sha256 != backbone_sha256 || saved.config.feature_dim != width {
        return Err(TrainError::Invalid(format!(
            "DAgger navigator {}: trained on other backbone features than this training's frozen backbone",
            dir.display()
        )));
    }
    Ok(DaggerPilot { dir: dir.display().to_string(), head: loaded.flying, files: loaded.files })
}

/// The weights of the navigator `--init` names, read once, and their sha256, once it is known
/// to be of `config` over the same frozen backbone.
fn init_weights(
    dir: &Path,
    config: &Config,
    backbone_sha256: &str,
) -> Result<(HashMap<String, Tensor>, String), TrainError> {
    let invalid = |e: crate::models::saved::SavedError| TrainError::Invalid(format!("--init {}: {e}", dir.display()));
    let (saved, _) = crate::models::saved::read_config(dir).map_err(invalid)?;
    if saved.config != *config || saved.backbone_sha256 != backbone_sha256 || saved.backbone_trained {
        return Err(TrainError::Invalid(format!(
            "--init {}: a navigator of another configuration or backbone than this training's",
            dir.display()
        )));
    }
    let (tensors, sha256) = crate::models::saved::read_weights(&dir.join(WEIGHTS_FILE)).map_err(invalid)?;
    // That the tensors fit the network is checked here too, before any work, on a network
    // thrown away after.
    let check = candle_nn::VarMap::new();
    AngleRobust::new(
        config.clone(),
        candle_nn::VarBuilder::from_varmap(&check, candle_core::DType::F32, &Device::Cpu),
    )?;
    crate::models::saved::assign(&check, &tensors)
        .map_err(|reason| TrainError::Invalid(format!("--init {}: {reason}", dir.display())))?;
    Ok((tensors, sha256))
}

/// The frames a set of windows reads (their frames and end frames), each once, in order of
/// first use.
fn frames_of(windows: &[&Window]) -> Vec<usize> {
    let mut seen = std::collections::BTreeSet::new();
    windows
        .iter()
        .flat_map(|w| w.frames.iter().chain(std::iter::once(&w.end)))
        .copied()
        .filter(|&f| seen.insert(f))
        .collect()
}

/// A frame's image, decoded.
fn decode(data: &DatasetFeatures, images: &[Vec<u8>], frame: usize) -> Result<image::RgbImage, TrainError> {
    let encoded = images.get(frame).ok_or_else(|| TrainError::Invalid(format!("no image for frame row {frame}")))?;
    image::load_from_memory(encoded)
        .map(|i| i.to_rgb8())
        .map_err(|e| TrainError::Invalid(format!("frame {}: undecodable image: {e}", data.records[frame].frame_id)))
}

/// Token features `[windows, K + 1, width]` of a batch from the trained backbone, each distinct
/// frame passed once (batch-norm in training mode when `train`).
fn backbone_tokens(
    backbone: &Trainable,
    data: &DatasetFeatures,
    images: &[Vec<u8>],
    windows: &[&Window],
    train: bool,
) -> Result<Tensor, TrainError> {
    let frames = frames_of(windows);
    let slot: BTreeMap<usize, u32> = frames.iter().enumerate().map(|(i, &f)| (f, i as u32)).collect();
    let decoded: Vec<image::RgbImage> =
        frames.par_iter().map(|&f| decode(data, images, f)).collect::<Result<_, _>>()?;
    let features = backbone.forward(&input_batch(&decoded)?, train)?;
    let index: Vec<u32> =
        windows.iter().flat_map(|w| w.frames.iter().chain(std::iter::once(&w.end)).map(|f| slot[f])).collect();
    let tokens = windows[0].frames.len() + 1;
    let index = Tensor::from_vec(index, windows.len() * tokens, &Device::Cpu)?;
    Ok(features.index_select(&index, 0)?.reshape((windows.len(), tokens, data.width))?)
}

/// Recomputes the cached-feature rows of `frames` with the backbone's current weights.
fn refresh_features(
    data: &mut DatasetFeatures,
    images: &[Vec<u8>],
    frames: &[usize],
    backbone: &Frozen,
) -> Result<(), TrainError> {
    let rows: Vec<Vec<f32>> = frames
        .par_iter()
        .map(|&f| Ok(backbone.features(&decode(data, images, f)?)?))
        .collect::<Result<_, TrainError>>()?;
    let width = data.width;
    for (&f, row) in frames.iter().zip(rows) {
        data.features[f * width..(f + 1) * width].copy_from_slice(&row);
    }
    Ok(())
}

fn cosine_lr(options: &TrainOptions, epoch_position: f64) -> f64 {
    let (mut start, mut period) = (0.0, options.t0.max(1) as f64);
    while epoch_position >= start + period {
        start += period;
        period *= options.t_mult.max(1) as f64;
    }
    let t = (epoch_position - start) / period;
    0.5 * options.lr * (1.0 + (std::f64::consts::PI * t).cos())
}

/// How a batch moves the navigator's weights: on the packed head with hand-written gradients
/// (features from the frozen backbone's cache, the usual training), or through candle's graph,
/// which also reaches a fine-tuned backbone.
// One per training, so the packed variant's size costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
enum Stepper {
    Packed { head: PackedHead, workspace: Workspace, grads: Vec<f32>, optimiser: FlatAdamW },
    Graph(AdamW),
}

impl Stepper {
    fn set_learning_rate(&mut self, lr: f64) {
        match self {
            Stepper::Packed { optimiser, .. } => optimiser.set_learning_rate(lr),
            Stepper::Graph(optimiser) => optimiser.set_learning_rate(lr),
        }
    }

    fn steps(&self) -> usize {
        match self {
            Stepper::Packed { optimiser, .. } => optimiser.steps(),
            Stepper::Graph(optimiser) => optimiser.steps(),
        }
    }

    fn state(&self) -> Result<HashMap<String, Tensor>, TrainError> {
        Ok(match self {
            Stepper::Packed { optimiser, .. } => optimiser.state()?,
            Stepper::Graph(optimiser) => optimiser.state()?,
        })
    }

    fn restore(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> Result<(), TrainError> {
        match self {
            Stepper::Packed { optimiser, .. } => optimiser.restore(state, steps)?,
            Stepper::Graph(optimiser) => optimiser.restore(state, steps)?,
        }
        Ok(())
    }

    /// Makes the variable map hold the weights as they stand (the graph steps them in place).
    fn sync(&self, varmap: &candle_nn::VarMap) -> Result<(), TrainError> {
        if let Stepper::Packed { head, .. } = self {
            head.write_to(varmap)?;
        }
        Ok(())
    }
}

/// Mean angle error (degrees) and current-class accuracy of a navigator on windows, on the
/// packed head (each chunk's frames projected once).
fn evaluate(head: &PackedHead, data: &DatasetFeatures, windows: &[Window], classes: usize) -> (f64, Option<f64>) {
    let (mut error_sum, mut correct, mut n) = (0.0, 0usize, 0usize);
    let (mut ws, mut batch) = (Workspace::default(), WindowBatch::default());
    for chunk in windows.chunks(256) {
        let refs: Vec<&Window> = chunk.iter().collect();
        batch.fill(data, &refs, classes, None);
        head.forward(&mut ws, &batch.input(), None);
        for (p, t) in ws.angle().chunks_exact(2).zip(batch.angle.chunks_exact(2)) {
            let d = (p[0] as f64).atan2(p[1] as f64) - (t[0] as f64).atan2(t[1] as f64);
            error_sum += d.sin().atan2(d.cos()).abs().to_degrees();
        }
        let logits = ws.current_logits();
        if !logits.is_empty() {
            for (row, &want) in logits.chunks_exact(classes).zip(&batch.current) {
                // The first of equal maxima, as argmax takes it.
                let best = row.iter().enumerate().fold(0, |best, (j, v)| if *v > row[best] { j } else { best });
                correct += usize::from(best == want as usize);
            }
        }
        n += chunk.len();
    }
    let n = n.max(1) as f64;
    (error_sum / n, head.config.variant_has_current().then_some(correct as f64 / n))
}

impl Config {
    fn variant_has_current(&self) -> bool {
        !matches!(self.variant, Variant::NoCph | Variant::NoHeads)
    }
}

/// An epoch's checkpoint: the weights, then the config that names them (each through a
/// temporary file, so a crash leaves the previous epoch's pair), then its line in the log.
fn save_checkpoint(
    out: &Path,
    varmap: &candle_nn::VarMap,
    config: &impl Serialize,
    epoch: usize,
    log_line: &str,
) -> Result<(), TrainError> {
    let partial = out.join("model.partial.safetensors");
    varmap.save(&partial)?;
    std::fs::rename(&partial, out.join(WEIGHTS_FILE)).map_err(io(out))?;
    let text = serde_json::to_string_pretty(config).map_err(|e| TrainError::Invalid(e.to_string()))?;
    write_atomic(&out.join(CONFIG_FILE), text.as_bytes())?;
    // The log (its header written when the training started) keeps the lines of the epochs
    // before this one: an epoch trained again after an interruption replaces its line rather
    // than adding a second.
    let log_path = out.join(LOG_FILE);
    let old = std::fs::read_to_string(&log_path).map_err(io(&log_path))?;
    let mut lines = old.lines();
    let mut text = lines.next().map_or(String::new(), |header| format!("{header}\n"));
    for line in lines {
        if line.split(',').next().and_then(|e| e.parse::<usize>().ok()).is_some_and(|e| e < epoch) {
            text.push_str(line);
            text.push('\n');
        }
    }
    text.push_str(log_line);
    text.push('\n');
    write_atomic(&log_path, text.as_bytes())
}

/// Writes `bytes` to `path` through a temporary name.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let partial = path.with_extension("partial");
    std::fs::write(&partial, bytes).map_err(io(&partial))?;
    std::fs::rename(&partial, path).map_err(io(path))
}

/// Trains (or resumes) a navigator into `out`, calling `on_epoch` after each epoch.
///
/// # Errors
/// Unreadable dataset or weights; a resume point of another recipe or inputs; candle errors;
/// I/O.
pub fn train(
    dataset: &Path,
    out: &Path,
    options: &TrainOptions,
    control: &Control,
    cache_dir: &Path,
    progress: &indicatif::ProgressBar,
    on_epoch: &mut dyn FnMut(&EpochReport),
) -> Result<Trained, TrainError> {
    if options.batch == 0 || options.epochs == 0 {
        return Err(TrainError::Invalid("epochs and batch must be at least 1".into()));
    }
    let manifest = Manifest::read(dataset)?;
    let classes = manifest.counts.classes.max(1) as usize;
    let kind = options.backbone;
    let weights = options.backbone_weights.as_ref().map(PathBuf::from);
    if options.fine_tune
        && (options.rollouts.per_route > 0 || !options.rollouts.dagger.is_empty() || options.init.is_some())
    {
        return Err(TrainError::Invalid(
            "rollouts are rendered with a frozen backbone's cached features, and --init continues a navigator over \
             one; they cannot be combined with fine-tuning"
                .into(),
        ));
    }
    if weights.is_none() && !options.fine_tune {
        return Err(TrainError::Invalid(format!(
            "{} has no weights to freeze: give backbone weights, or fine-tune to train it from scratch",
            kind.title()
        )));
    }
    let backbone_sha256 = match &weights {
        Some(path) => sha256_file(path)?.0,
        None => String::new(),
    };
    let config = match kind {
        BackboneKind::MobilenetV2 => Config::paper(options.variant, classes),
        BackboneKind::MobilenetV3Small => Config::paper_mobilenet_v3_small(options.variant, classes),
    };
    // The models this training reads are checked before any work.
    let navigators = options
        .rollouts
        .dagger
        .iter()
        .map(|dir| dagger_navigator(Path::new(dir), &backbone_sha256, config.feature_dim))
        .collect::<Result<Vec<_>, _>>()?;
    let init = options.init.as_ref().map(|dir| init_weights(Path::new(dir), &config, &backbone_sha256)).transpose()?;
    let (manifest_sha256, _) = sha256_file(&dataset.join(crate::dataset::MANIFEST_FILE))?;
    // The files whose bytes the batches depend on, beyond the recipe's own values; a resume
    // point of another recipe or inputs is refused here, before the features and rollouts.
    let mut inputs = BTreeMap::from([("dataset manifest".to_string(), manifest_sha256.clone())]);
    if !backbone_sha256.is_empty() {
        inputs.insert("backbone weights".into(), backbone_sha256.clone());
    }
    if let Some((_, sha256)) = &init {
        inputs.insert("--init weights".into(), sha256.clone());
    }
    for navigator in &navigators {
        let sha256 = navigator.files.get(WEIGHTS_FILE).cloned().unwrap_or_default();
        inputs.insert(format!("--dagger {} weights", navigator.dir), sha256);
    }
    let checkpoint = if control.resume { resume::read(out)? } else { None };
    if let Some(checkpoint) = &checkpoint {
        checkpoint.state.check(options, &inputs)?;
    }
    // The starting backbone, frozen: it gives the cached features (all of training when the
    // backbone is frozen, the input statistics when it is fine-tuned).
    let frozen = weights.as_deref().map(|path| Frozen::open(kind, path)).transpose()?;
    let cache = match &frozen {
        Some(f) => Some(FeatureCache::open(cache_dir, f.width(), &backbone_sha256)?),
        None => None,
    };
    let mut data = match (&frozen, &cache) {
        (Some(f), Some(c)) => self::features::dataset_features(dataset, f, c, progress)?,
        _ => dataset_frames(dataset, kind.width())?.0,
    };
    progress.finish_and_clear();
    let images = if options.fine_tune { Some(dataset_frames(dataset, kind.width())?.1) } else { None };

    let mut end_of_route = end_frames(dataset, &data.records)?;
    let dataset_frames = data.records.len();
    let any_rollouts = options.rollouts.per_route > 0 || !options.rollouts.dagger.is_empty();
    let mut rollout_tally = (0, 0);
    if let (true, Some(frozen), Some(cache)) = (any_rollouts, &frozen, &cache) {
        let end_features = end_of_route.iter().map(|(&route, &i)| (route, data.row(i).to_vec())).collect();
        let sets = rollout_sets(
            dataset,
            &end_features,
            frozen,
            &navigators,
            cache,
            (&backbone_sha256, &manifest_sha256),
            (&options.rollouts, options.seed),
            progress,
        )?;
        rollout_tally = add_rollouts(&mut data, &mut end_of_route, sets);
    }
    let rollout_frames = data.records.len() - dataset_frames;

    let train_windows = windows(&data, &end_of_route, config.frames, Split::Train);
    let test_windows = windows(&data, &end_of_route, config.frames, Split::Test);
    if train_windows.is_empty() {
        return Err(TrainError::Invalid(format!("{}: no train-split frames", dataset.display())));
    }

    std::fs::create_dir_all(out).map_err(io(out))?;
    let (model, mut varmap) = fresh(config.clone(), options.seed)?;
    let mut trained_backbone = match options.fine_tune {
        true => Some(Trainable::new(kind, weights.as_deref(), options.seed ^ BACKBONE_SEED)?),
        false => None,
    };
    let batches_per_epoch = train_windows.len().div_ceil(options.batch);
    let mut epochs_done = 0;
    let mut resumed = None;
    if let Some(checkpoint) = &checkpoint {
        crate::models::saved::assign(&varmap, &checkpoint.model)
            .map_err(|reason| TrainError::Invalid(format!("{}: {reason}", resume::RESUME_FILE)))?;
        if let Some(backbone) = trained_backbone.as_mut() {
            backbone.load(&checkpoint.backbone)?;
        }
        epochs_done = checkpoint.state.epoch;
    } else if control.resume && out.join(WEIGHTS_FILE).exists() {
        // Read within the bound and checked for this version's format, as a loaded model is.
        let (saved, _) = crate::models::saved::read_config(out)?;
        if saved.config != config || saved.options.backbone != kind || saved.backbone_trained != options.fine_tune {
            return Err(TrainError::Invalid("the checkpoint in --out was trained with another configuration".into()));
        }
        varmap.load(out.join(WEIGHTS_FILE))?;
        if let Some(backbone) = trained_backbone.as_mut() {
            backbone.load(&weight_tensors(kind, &out.join(BACKBONE_FILE))?)?;
        }
        epochs_done = saved.epochs_done;
        resumed = Some((Point { epoch: epochs_done, batch: 0, batches: batches_per_epoch }, false));
    } else if let Some((tensors, _)) = &init {
        // Input statistics included: they are part of the weights.
        crate::models::saved::assign(&varmap, tensors).map_err(|reason| {
            TrainError::Invalid(format!("--init {}: {reason}", options.init.as_deref().unwrap_or_default()))
        })?;
    } else if frozen.is_some() {
        // A backbone trained from scratch has no features to measure: its inputs stay unscaled.
        let rows = data.records.iter().enumerate().filter(|(_, r)| r.split == Split::Train).map(|(i, _)| data.row(i));
        set_input_statistics(&varmap, rows, data.width)?;
    }
    let mut model_config = ModelConfig {
        format: MODEL_FORMAT.into(),
        config: config.clone(),
        options: options.clone(),
        backbone: kind.name().replace('-', "_"),
        backbone_sha256,
        backbone_trained: options.fine_tune,
        backbone_parameters: trained_backbone.as_ref().map(Trainable::parameter_count).transpose()?.unwrap_or(0),
        dataset: dataset.display().to_string(),
        dataset_manifest_sha256: manifest_sha256,
        epochs_done,
        parameters: parameter_count(&varmap),
        rollout_frames,
    };
    let params = ParamsAdamW { lr: options.lr, weight_decay: options.weight_decay, ..Default::default() };
    let mut stepper = match &trained_backbone {
        None => {
            let head = PackedHead::from_varmap(&config, &varmap)?;
            let optimiser = FlatAdamW::new(head.lengths(), params);
            Stepper::Packed { grads: vec![0.0; head.values.len()], head, workspace: Workspace::default(), optimiser }
        }
        Some(backbone) => {
            let mut variables = trainable(&varmap)?;
            variables.extend(backbone.trainable()?);
            Stepper::Graph(AdamW::new(variables, params)?)
        }
    };
    let test_frames = frames_of(&test_windows.iter().collect::<Vec<_>>());
    // Inside an epoch: batches done, stream position, loss sum, seconds spent.
    let mut within = None;
    if let Some(checkpoint) = checkpoint {
        let state = &checkpoint.state;
        if state.batches_done >= batches_per_epoch.max(1) {
            return Err(TrainError::Invalid(format!(
                "{}: {} batches done of an epoch of {batches_per_epoch}",
                out.join(resume::RESUME_FILE).display(),
                state.batches_done
            )));
        }
        stepper.restore(&checkpoint.optimiser, state.optimiser_steps)?;
        resumed = Some((Point { epoch: state.epoch, batch: state.batches_done, batches: batches_per_epoch }, true));
        if state.batches_done > 0 {
            within = Some((state.batches_done, state.word_pos()?, state.loss_sum(), state.epoch_seconds));
        }
    }
    let log_path = out.join(LOG_FILE);
    if epochs_done == 0 || !log_path.exists() {
        write_atomic(&log_path, LOG_HEADER.as_bytes())?;
    }
    let (mut batches_run, mut last_checkpoint) = (0usize, Instant::now());
    let mut windows_batch = WindowBatch::default();
    let stop_now = |run: usize| control.max_batches.is_some_and(|n| run >= n);
    for epoch in epochs_done..options.epochs {
        let started = Instant::now();
        let mut order: Vec<&Window> = train_windows.iter().collect();
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        order.shuffle(&mut rng);
        let (mut loss_sum, mut done, mut earlier_s) = (0.0, 0usize, 0.0);
        if let Some((batches_done, word_pos, sum, seconds)) = within.take() {
            rng.set_word_pos(word_pos);
            (loss_sum, done, earlier_s) = (sum, batches_done, seconds);
        }
        let mut lr = options.lr;
        progress.reset();
        progress.set_length(batches_per_epoch as u64);
        progress.set_position(done as u64);
        let resumed_at = if done > 0 { format!(", resumed after batch {done}") } else { String::new() };
        progress.set_message(format!("epoch {}/{}{resumed_at}", epoch + 1, options.epochs));
        for (i, chunk) in order.chunks(options.batch).enumerate().skip(done) {
            lr = cosine_lr(options, epoch as f64 + i as f64 / batches_per_epoch as f64);
            stepper.set_learning_rate(lr);
            windows_batch.fill(&data, chunk, classes, Some((&mut rng, options.displacement_noise_deg)));
            loss_sum += match &mut stepper {
                Stepper::Packed { head, workspace, grads, optimiser } => {
                    head.forward(workspace, &windows_batch.input(), Some(&mut rng));
                    let losses = head.backward(workspace, &windows_batch.input(), &windows_batch.targets(), grads);
                    optimiser.step(&mut head.values, grads);
                    losses.total as f64
                }
                Stepper::Graph(optimiser) => {
                    let mut b = windows_batch.tensors(data.width)?;
                    if let (Some(backbone), Some(images)) = (&trained_backbone, &images) {
                        b.features = backbone_tokens(backbone, &data, images, chunk, true)?;
                    }
                    let outputs = model.forward(&b.features, &b.displacements, Some(&mut rng))?;
                    let (loss, _) = model.loss(&outputs, &b.angle, &b.current, &b.next)?;
                    optimiser.backward_step(&loss)?;
                    loss.to_scalar::<f32>()? as f64
                }
            };
            done = i + 1;
            batches_run += 1;
            progress.inc(1);
            let due = control.checkpoint_every.is_some_and(|every| last_checkpoint.elapsed() >= every);
            if done < batches_per_epoch && (due || stop_now(batches_run)) {
                let seconds = earlier_s + started.elapsed().as_secs_f64();
                let at = resume::Progress {
                    epoch,
                    batches_done: done,
                    rng_word_pos: rng.get_word_pos(),
                    loss_sum,
                    optimiser_steps: stepper.steps(),
                    epoch_seconds: seconds,
                };
                let state = resume::State::new(options, &inputs, at);
                stepper.sync(&varmap)?;
                resume::write(out, &state, &varmap, trained_backbone.as_ref(), &stepper.state()?)?;
                last_checkpoint = Instant::now();
                if stop_now(batches_run) {
                    progress.finish_and_clear();
                    let stopped = Point { epoch, batch: done, batches: batches_per_epoch };
                    return Ok(Trained {
                        config: model_config,
                        resumed,
                        stopped: Some(stopped),
                        rollout_sets: rollout_tally,
                    });
                }
            }
        }
        progress.finish_and_clear();
        if let (Some(backbone), Some(images)) = (&trained_backbone, &images) {
            refresh_features(&mut data, images, &test_frames, &backbone.frozen()?)?;
        }
        stepper.sync(&varmap)?;
        let (angle_error, accuracy) = match &stepper {
            Stepper::Packed { head, .. } => evaluate(head, &data, &test_windows, classes),
            Stepper::Graph(_) => evaluate(&PackedHead::from_varmap(&config, &varmap)?, &data, &test_windows, classes),
        };
        let report = EpochReport {
            epoch: epoch + 1,
            lr,
            loss: loss_sum / done.max(1) as f64,
            test_angle_error_deg: angle_error,
            test_class_accuracy: accuracy,
            seconds: earlier_s + started.elapsed().as_secs_f64(),
        };
        // Checkpoint: weights, then the config that names them, each through a temporary file.
        if let Some(backbone) = &trained_backbone {
            backbone.save(&out.join(BACKBONE_FILE))?;
        }
        model_config.epochs_done = epoch + 1;
        let line = format!(
            "{},{:.6e},{:.6},{:.4},{},{:.2}",
            report.epoch,
            report.lr,
            report.loss,
            report.test_angle_error_deg,
            report.test_class_accuracy.map_or(String::new(), |a| format!("{a:.4}")),
            report.seconds
        );
        save_checkpoint(out, &varmap, &model_config, epoch + 1, &line)?;
        // Then the resume point at the epoch's end, so that the next epoch starts as it would
        // have without a stop. (Stopped between the two writes, a resume trains the epoch again
        // from the older point and replaces the model and its log line with the same ones.)
        let next = resume::Progress {
            epoch: epoch + 1,
            batches_done: 0,
            rng_word_pos: 0,
            loss_sum: 0.0,
            optimiser_steps: stepper.steps(),
            epoch_seconds: 0.0,
        };
        let state = resume::State::new(options, &inputs, next);
        resume::write(out, &state, &varmap, trained_backbone.as_ref(), &stepper.state()?)?;
        last_checkpoint = Instant::now();
        on_epoch(&report);
        if stop_now(batches_run) && epoch + 1 < options.epochs {
            let stopped = Point { epoch: epoch + 1, batch: 0, batches: batches_per_epoch };
            return Ok(Trained { config: model_config, resumed, stopped: Some(stopped), rollout_sets: rollout_tally });
        }
    }
    Ok(Trained { config: model_config, resumed, stopped: None, rollout_sets: rollout_tally })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_warm_restarts_follow_t0_and_t_mult() {
        let options = TrainOptions {
            variant: Variant::AngleRobust,
            epochs: 20,
            batch: 128,
            lr: 1e-3,
            weight_decay: 0.1,
            t0: 5,
            t_mult: 2,
            seed: 0,
            backbone: BackboneKind::MobilenetV2,
            backbone_weights: None,
            fine_tune: false,
            displacement_noise_deg: 0.0,
            rollouts: RolloutOptions::default(),
            init: None,
        };
        assert!((cosine_lr(&options, 0.0) - 1e-3).abs() < 1e-12);
        assert!((cosine_lr(&options, 2.5) - 5e-4).abs() < 1e-12);
        assert!((cosine_lr(&options, 5.0) - 1e-3).abs() < 1e-12); // restart
        assert!((cosine_lr(&options, 10.0) - 5e-4).abs() < 1e-12); // middle of the 10-epoch period
        assert!((cosine_lr(&options, 15.0) - 1e-3).abs() < 1e-12);
    }

    #[test]
    fn the_chosen_navigator_reached_most_then_came_closest_then_is_the_earlier() {
        let outcome = |reached: usize, closest: Option<f64>| PilotOutcome {
            pilot: format!("{reached} {closest:?}"),
            flights: 10,
            frames: 0,
            reached,
            within_25_m: 0,
            ends: BTreeMap::new(),
            closest_m_median: closest,
            sha256: String::new(),
            flights_sha256: String::new(),
        };
        assert_eq!(chosen_navigator(&[]), None);
        let most = [outcome(3, Some(9.0)), outcome(7, Some(40.0)), outcome(5, Some(1.0))];
        assert_eq!(chosen_navigator(&most), Some(1));
        let closer = [outcome(7, Some(40.0)), outcome(7, None), outcome(7, Some(12.0))];
        assert_eq!(chosen_navigator(&closer), Some(2));
        let equal = [outcome(0, None), outcome(4, Some(12.0)), outcome(4, Some(12.0))];
        assert_eq!(chosen_navigator(&equal), Some(1));
    }
}
