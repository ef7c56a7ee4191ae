//! The one model adapter: what a policy observes at each step, what it may answer, and the
//! backends behind the trait (built-in `oracle` and `dead-reckoning`, trained `candle`, model
//! files `onnx`, external `process`).
//!
//! A policy sees only what a GNSS-free UAV knows, and of that what the scenario's [`Track`]
//! gives: on the `paper` track, the current frame, the last K frames with their dead-reckoned
//! moves (the commanded moves from the start, no wind) and commanded headings, the frame at
//! the end point and, for matching policies, the candidate images of the step; on the `full`
//! track also the start and end coordinates, the planned route and the map CRS
//! ([`Briefing::coordinates`]). True positions reach only a policy that declares
//! [`Needs::truth`], which only the built-in `oracle` does.

pub mod builtin;
pub mod candle;
pub mod gallery;
pub mod gallery_nav;
pub mod homing;
pub mod matching;
pub mod onnx;
pub mod process;
pub mod sandbox;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::geo::MapPoint;
use crate::route::Polyline;

/// Why a policy could not answer; the flight fails with this reason, the run goes on.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum PolicyError {
    #[error("cannot start the policy: {0}")]
    Start(String),
    #[error("no answer within {seconds} s")]
    Timeout { seconds: f64 },
    #[error("not ready within {seconds} s of starting")]
    StartTimeout { seconds: f64 },
    #[error("policy process exited: {0}")]
    Exited(String),
    #[error("unparseable answer {line:?}: {reason}")]
    Garbage { line: String, reason: String },
    #[error("wrong answer shape {line:?}: {reason}")]
    WrongShape { line: String, reason: String },
    #[error("policy I/O failed: {0}")]
    Io(String),
    #[error("answer line longer than {limit_bytes} bytes")]
    AnswerTooLong { limit_bytes: usize },
}

/// What a policy observes, declared by the scenario and recorded in the results. The order
/// is by what they give: `Paper` < `Full`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Track {
    /// Frames, the end frame, dead-reckoned moves and headings (what the paper's model uses),
    /// and the step's candidate set for matching policies. Positions in frames are relative
    /// to the start.
    #[default]
    Paper,
    /// Also the start and end coordinates, the planned route and the map CRS.
    Full,
}

impl Track {
    pub fn name(self) -> &'static str {
        match self {
            Track::Paper => "paper",
            Track::Full => "full",
        }
    }

    /// # Errors
    /// A name other than `paper` or `full`.
    pub fn parse(text: &str) -> Result<Track, String> {
        match text {
            "paper" => Ok(Track::Paper),
            "full" => Ok(Track::Full),
            other => Err(format!("unknown track {other:?}: expected paper or full")),
        }
    }
}

/// What a policy needs the runner to prepare.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Needs {
    /// Candidate images per step (N = 1 + 4k, k >= 1), for matching policies.
    pub candidates: Option<usize>,
    /// The true position (the `oracle` only; never offered to external policies).
    pub truth: bool,
    /// The least track that gives what the policy reads; a run on a lesser one is refused.
    #[serde(default)]
    pub track: Track,
}

/// One frame seen in flight, with what the UAV believes about where it was taken.
#[derive(Debug, Clone)]
pub struct SeenFrame {
    pub image: Arc<RgbImage>,
    /// Start plus the commanded moves so far, map metres; on the `paper` track the start is
    /// the origin (the moves alone).
    pub position_dr: MapPoint,
    /// The commanded heading the camera faced, degrees counter-clockwise from east.
    pub heading_deg: f64,
    pub step: u32,
}

/// A candidate image of a matching policy: a view rendered at a known map position.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub image: Arc<RgbImage>,
    pub position: MapPoint,
    pub heading_deg: f64,
}

/// The candidate set of one route step, shared by every flight of the route.
#[derive(Debug, Clone)]
pub struct CandidateSet {
    pub route_id: i32,
    /// Index of the route step (the ideal route point at `index x step`).
    pub index: u32,
    pub candidates: Vec<Candidate>,
}

/// Where a flight is on the map: what the `full` track adds.
#[derive(Debug, Clone)]
pub struct Coordinates {
    /// The nominal (un-jittered) start, map metres.
    pub start: MapPoint,
    pub end: MapPoint,
    /// The planned route from start to end.
    pub route: Arc<Polyline>,
    /// Map CRS, as WKT or authority code, for policies that convert coordinates.
    pub crs: String,
}

/// What a policy knows before the first step of a flight.
#[derive(Debug, Clone)]
pub struct Briefing {
    pub flight_id: u32,
    /// A seed for the policy's own random draws, if it makes any: fixed per flight, different
    /// for every repeat (`bench --repeats`).
    pub seed: u64,
    pub route_id: i32,
    pub track: Track,
    /// The start, end, route and CRS: on the `full` track only.
    pub coordinates: Option<Coordinates>,
    /// The view at the end point (nominal altitude, heading of the route's last leg).
    pub end_frame: Arc<RgbImage>,
    pub camera: Camera,
    pub nominal_altitude_m: f64,
    pub step_m: f64,
    pub history_frames: usize,
}

impl Briefing {
    /// The coordinates, for a policy that declared it needs the `full` track.
    ///
    /// # Errors
    /// A briefing of the `paper` track (the runner refuses such a run before any flight, so
    /// this is a policy's own inconsistency).
    pub fn full(&self) -> Result<&Coordinates, PolicyError> {
        self.coordinates.as_ref().ok_or_else(|| {
            PolicyError::Io("the policy needs the start, end and route, which the paper track does not give".into())
        })
    }
}

/// What a policy sees at one step.
#[derive(Debug, Clone)]
pub struct Observation<'a> {
    pub step: u32,
    /// The last frames, oldest first; the last one is the current frame.
    pub frames: &'a [SeenFrame],
    pub candidates: Option<&'a CandidateSet>,
    /// The true position, only for policies that declare [`Needs::truth`].
    pub truth: Option<MapPoint>,
}

impl Observation<'_> {
    /// The current frame.
    pub fn current(&self) -> Option<&SeenFrame> {
        self.frames.last()
    }
}

/// A policy's answer at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Answer {
    /// Fly this way, degrees counter-clockwise from east.
    Heading { heading_deg: f64 },
    /// "I am here": the runner heads for the ideal route point one step ahead of it.
    Position { position: MapPoint },
}

/// An answer with the model's further guesses of where the frame was taken, for the offline
/// track's Recall@K and SDM@K: `positions` best first, the answer's own position first (empty
/// for a heading answer).
#[derive(Debug, Clone, PartialEq)]
pub struct Ranked {
    pub answer: Answer,
    pub positions: Vec<MapPoint>,
}

impl Ranked {
    /// An answer without further guesses: its position alone, or none for a heading.
    pub fn single(answer: Answer) -> Ranked {
        let positions = match answer {
            Answer::Position { position } => vec![position],
            Answer::Heading { .. } => Vec::new(),
        };
        Ranked { answer, positions }
    }
}

/// A navigation policy for one flight at a time. `reset` starts a flight.
pub trait Policy: Send {
    /// # Errors
    /// The policy failed; the flight fails with the reason.
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError>;
    /// # Errors
    /// The policy failed; the flight fails with the reason.
    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError>;
    /// A step answered with up to `k` positions, best first (the offline track). Models that
    /// rank positions (class logits, candidate or gallery similarities) give their `k` best;
    /// the default gives the step's one answer.
    ///
    /// # Errors
    /// As [`Policy::step`].
    fn step_ranked(&mut self, observation: &Observation, _k: usize) -> Result<Ranked, PolicyError> {
        self.step(observation).map(Ranked::single)
    }
    /// The flight is over (however it ended); a policy may release what it held for it.
    fn end_flight(&mut self) {}
}

/// A policy that answers the steps of several flights in one call, each flight in a slot of
/// its own: what each flight needs alone (its frame's backbone pass) is spread over the
/// threads, and the network's pass over every flight's window is one call, whose weights are
/// read once for all of them. Its answers must not depend on which flights share a call.
pub trait BatchPolicy: Send {
    /// Starts the flight in `slot`.
    ///
    /// # Errors
    /// The policy failed; that flight fails with the reason.
    fn reset(&mut self, slot: usize, briefing: &Briefing) -> Result<(), PolicyError>;
    /// One step of each listed flight, by slot: an answer per entry, in order.
    fn step(&mut self, steps: &[(usize, Observation<'_>)]) -> Vec<Result<Answer, PolicyError>>;
}

/// Makes policies: one per worker thread, a fresh one after a policy failed.
pub trait PolicyFactory: Sync {
    /// The model's name in reports.
    fn name(&self) -> String;
    fn needs(&self) -> Needs;
    /// The runtime and version that run the model, for models run by one (`onnx:`).
    fn runtime(&self) -> Option<String> {
        None
    }
    /// How an external policy is contained (`process:` models), for the results.
    fn containment(&self) -> Option<sandbox::Containment> {
        None
    }
    /// The sha256 of each file the model was read from, by name: a `candle:` directory's
    /// files, an `onnx:` file, the files a `process:` command names. A name says which model
    /// ran; these say which bytes, so results identify them and a run resumes only over the
    /// same ones. Empty for the built-in models, which are functions of the code and dataset.
    fn model_files(&self) -> BTreeMap<String, String> {
        BTreeMap::new()
    }
    /// # Errors
    /// The policy cannot be started.
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError>;
    /// A policy for `slots` flights stepped together, for models that gain from it; `None`
    /// (the default) flies each flight alone through [`PolicyFactory::create`].
    fn create_batch(&self, _slots: usize) -> Option<Result<Box<dyn BatchPolicy>, PolicyError>> {
        None
    }
}

/// The sha256 of each file, keyed by `name` (for [`PolicyFactory::model_files`]).
///
/// # Errors
/// A file that cannot be read, named with the reason.
pub fn file_digests(
    files: impl IntoIterator<Item = (String, PathBuf)>,
) -> Result<BTreeMap<String, String>, PolicyError> {
    files
        .into_iter()
        .map(|(name, path)| {
            crate::dataset::manifest::sha256_file(&path)
                .map(|(sha, _)| (name, sha))
                .map_err(|e| PolicyError::Start(format!("hashing the model file {}: {e}", path.display())))
        })
        .collect()
}

/// The position estimate of a classification model: the centroid of the class with the
/// largest logit (the lowest index on ties).
///
/// # Errors
/// No logits, a non-finite one, or a class without a centroid.
pub fn class_centroid(logits: &[f32], centroids: &[MapPoint]) -> Result<MapPoint, PolicyError> {
    Ok(class_centroids(logits, centroids, 1)?[0])
}

/// The centroids of the `k` classes with the largest logits, best first (as [`top_k`]).
///
/// # Errors
/// As [`class_centroid`].
pub fn class_centroids(logits: &[f32], centroids: &[MapPoint], k: usize) -> Result<Vec<MapPoint>, PolicyError> {
    if logits.iter().any(|v| !v.is_finite()) {
        return Err(PolicyError::Io("model: class logits are not finite".into()));
    }
    if logits.is_empty() {
        return Err(PolicyError::Io("model: no class logits".into()));
    }
    top_k(logits, k.max(1))
        .into_iter()
        .map(|i| centroids.get(i).copied().ok_or_else(|| PolicyError::Io(format!("model: class {i} has no centroid"))))
        .collect()
}

/// Indices of the `k` largest scores, largest first; equal scores in index order, so the first
/// is the index a strict "greater than" scan keeps. NaN scores come last.
pub fn top_k(scores: &[f32], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    let key = |i: usize| if scores[i].is_nan() { f32::NEG_INFINITY } else { scores[i] };
    order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
    order.truncate(k);
    order
}

/// Pure pursuit along the planned route: the heading from `position` to the route point one
/// step beyond `position`'s closest route point, or straight to the end once within a step
/// of it. This is how a position estimate becomes a heading (PAPER.md: classification and
/// matching methods head for the next ideal route point).
pub fn steer_along(route: &Polyline, end: MapPoint, position: MapPoint, step_m: f64) -> f64 {
    let target = if position.distance_to(end) <= step_m {
        end
    } else {
        let (_, along) = route.project(position);
        route.at(along + step_m).0
    };
    position.bearing_to_deg(target)
}

/// The `N = 1 + 4k` candidate positions around an ideal route point: the point itself, then
/// for j = 1..k the four diagonal offsets (+-j x spacing east, +-j x spacing north).
pub fn candidate_offsets(count: usize, spacing_m: f64) -> Vec<(f64, f64)> {
    let mut offsets = vec![(0.0, 0.0)];
    let rings = count.saturating_sub(1) / 4;
    for j in 1..=rings {
        let d = j as f64 * spacing_m;
        offsets.extend([(d, d), (-d, d), (-d, -d), (d, -d)]);
    }
    offsets
}

/// Checks a candidate count: 1 + 4k with k >= 1.
///
/// # Errors
/// A count not of the form 1 + 4k.
pub fn check_candidate_count(count: usize) -> Result<(), String> {
    if count >= 5 && (count - 1) % 4 == 0 {
        Ok(())
    } else {
        Err(format!("candidate count must be 1 + 4k (5, 9, 17, ...), got {count}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steering_follows_the_route_and_ends_at_the_end() {
        let route =
            Polyline::new(vec![MapPoint::new(0.0, 0.0), MapPoint::new(300.0, 0.0), MapPoint::new(300.0, 300.0)]);
        let end = MapPoint::new(300.0, 300.0);
        // On the first leg, aim 30 m ahead along it.
        assert!((steer_along(&route, end, MapPoint::new(100.0, 0.0), 30.0) - 0.0).abs() < 1e-9);
        // 30 m left of the route: back towards the point 30 m ahead (south-east).
        assert!((steer_along(&route, end, MapPoint::new(100.0, 30.0), 30.0) + 45.0).abs() < 1e-9);
        // Near the end: straight at it.
        let h = steer_along(&route, end, MapPoint::new(280.0, 290.0), 30.0);
        assert!((h - MapPoint::new(280.0, 290.0).bearing_to_deg(end)).abs() < 1e-9);
    }

    #[test]
    fn the_k_best_classes_come_best_first_and_ties_in_index_order() {
        let centroids: Vec<MapPoint> = (0..5).map(|i| MapPoint::new(f64::from(i), 0.0)).collect();
        let logits = [0.5, 2.0, -1.0, 2.0, 1.0];
        assert_eq!(top_k(&logits, 3), vec![1, 3, 4]);
        assert_eq!(top_k(&logits, 9), vec![1, 3, 4, 0, 2]);
        assert_eq!(class_centroid(&logits, &centroids).unwrap(), centroids[1]);
        let ranked = class_centroids(&logits, &centroids, 2).unwrap();
        assert_eq!(ranked, vec![centroids[1], centroids[3]]);
        assert_eq!(top_k(&[f32::NAN, 0.0], 2), vec![1, 0]);
        assert!(class_centroids(&[f32::NAN], &centroids, 1).is_err());
        assert!(class_centroids(&[], &centroids, 1).is_err());
        assert!(class_centroids(&[0.0; 6], &centroids, 6).is_err(), "a class without a centroid");
    }

    #[test]
    fn candidate_sets_have_the_papers_sizes() {
        for count in [9, 17, 25, 33, 41] {
            check_candidate_count(count).unwrap();
            let offsets = candidate_offsets(count, 50.0);
            assert_eq!(offsets.len(), count);
            assert!(offsets.contains(&(((count - 1) / 4) as f64 * 50.0, -(((count - 1) / 4) as f64) * 50.0)));
        }
        assert!(check_candidate_count(10).is_err() && check_candidate_count(1).is_err());
    }
}
