//! The offline localisation track: every test frame of a dataset, rendered or ingested,
//! scored where it stands rather than flown. Each test route (its augmented copies too) is
//! replayed to the policy as a flight whose frames are the recorded ones: the same briefing
//! as a closed-loop flight, the last K frames with their recorded moves as the dead-reckoned
//! ones, and for a matching policy one candidate set per route, its gallery (a view at every
//! step of the route's plan). The policy's answers do not move anything; each frame's is kept
//! with up to K ranked positions for Recall@K and SDM@K, and a heading answer is compared with
//! the bearing from the frame to the route's end.
//!
//! Routes are independent and run in parallel, each on one policy from start to end (a fresh
//! policy after one failed), so the answers of a deterministic policy do not depend on the
//! thread count.

use std::collections::{BTreeMap, VecDeque};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use indicatif::ProgressBar;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::world::FlightRoute;
use super::{Scenario, SimError, World};
use crate::adapter::{Answer, Briefing, Coordinates, Observation, Policy, PolicyFactory, SeenFrame, Track};
use crate::dataset::{frames_file, tables, FrameRecord, ROUTES_FILE};
use crate::geo::MapPoint;
use crate::seeding::{stream, Purpose};

/// Positions asked of a ranking model per frame: Recall@5 and SDM@5 need five.
pub const RANKED: usize = 5;

/// One test frame's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameScore {
    pub frame_id: i64,
    pub route_id: i32,
    /// The unaugmented route this one is a copy of (itself when unaugmented): the bootstrap's unit.
    pub base_route_id: i32,
    pub frame_index: i32,
    /// The frame's augmentation tag (`none` for the clean frames).
    pub augmentation: String,
    /// Where the frame was taken, map metres.
    pub truth: [f64; 2],
    /// The model's positions, best first (empty for a heading answer or a failed step).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub predictions: Vec<[f64; 2]>,
    /// A heading answer, degrees counter-clockwise from east.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
    /// The bearing from the frame to its route's end.
    pub target_heading_deg: f64,
    /// Why the policy gave no answer (the frame counts as a miss).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The policy's time for the frame (measured).
    pub latency_ms: f64,
}

/// One test route's frames, in frame order, with their encoded pictures.
struct RouteFrames {
    route_id: i32,
    base_route_id: i32,
    frames: Vec<(FrameRecord, Vec<u8>)>,
}

/// Reads the split's frames of `dataset`, grouped by route (in route-id order).
fn read_routes(dataset: &Path, world: &World) -> Result<Vec<RouteFrames>, SimError> {
    let split = world.dataset.routes;
    let bases: BTreeMap<i32, i32> = tables::read_routes(&dataset.join(ROUTES_FILE))?
        .into_iter()
        .filter(|r| r.split == split)
        .map(|r| (r.route_id, r.base_route_id))
        .collect();
    // The split's own frames file; a dataset of one frames file (format 1.0.0) holds every split.
    let all = crate::dataset::frame_parts(dataset)?;
    let own: Vec<_> = all.iter().filter(|p| p.ends_with(frames_file(split))).cloned().collect();
    let parts = if own.is_empty() { all } else { own };
    let mut routes: BTreeMap<i32, RouteFrames> = BTreeMap::new();
    for item in tables::frame_batches(&parts, None) {
        let (path, batch) = item?;
        let records = tables::frame_records(path, &batch)?;
        let images = tables::Columns::new(path, &batch).image_bytes()?;
        for (i, record) in records.into_iter().enumerate() {
            if record.split != split {
                continue;
            }
            let base_route_id = *bases.get(&record.route_id).ok_or_else(|| SimError::Routes {
                dataset: dataset.to_path_buf(),
                reason: format!(
                    "frame {} is of route {}, which the routes table does not hold",
                    record.frame_id, record.route_id
                ),
            })?;
            let route_id = record.route_id;
            routes
                .entry(route_id)
                .or_insert_with(|| RouteFrames { route_id, base_route_id, frames: Vec::new() })
                .frames
                .push((record, images.value(i).to_vec()));
        }
    }
    let mut routes: Vec<RouteFrames> = routes.into_values().collect();
    for route in &mut routes {
        route.frames.sort_by_key(|(r, _)| (r.frame_index, r.frame_id));
    }
    Ok(routes)
}

/// Scores every frame of the world's split (the test split unless `--routes train`) with the
/// factory's policies; `progress` counts frames. Frames come back in route, then frame order.
///
/// # Errors
/// Unreadable tables, a frame whose picture does not decode, a route the world does not hold,
/// a policy that needs a track the scenario does not give, or a policy that cannot be started.
pub fn run_offline(
    world: &World,
    dataset: &Path,
    scenario: &Scenario,
    factory: &dyn PolicyFactory,
    progress: &ProgressBar,
) -> Result<Vec<FrameScore>, SimError> {
    let needs = factory.needs();
    if needs.track > scenario.track {
        return Err(SimError::Track { model: factory.name(), needs: needs.track, track: scenario.track });
    }
    let routes = read_routes(dataset, world)?;
    let bases: BTreeMap<i32, &FlightRoute> = world.routes.iter().map(|r| (r.route_id, r)).collect();
    progress.set_length(routes.iter().map(|r| r.frames.len() as u64).sum());
    let indexed: Vec<(usize, &RouteFrames)> = routes.iter().enumerate().collect();
    let scored: Vec<Result<Vec<FrameScore>, SimError>> = indexed
        .par_iter()
        .map_init(
            || None::<Box<dyn Policy>>,
            |slot, &(index, route)| {
                let base = bases.get(&route.base_route_id).copied().ok_or_else(|| SimError::Routes {
                    dataset: dataset.to_path_buf(),
                    reason: format!(
                        "route {} is a copy of route {}, which is not among the routes flown",
                        route.route_id, route.base_route_id
                    ),
                })?;
                if slot.is_none() {
                    *slot = Some(factory.create().map_err(SimError::Policy)?);
                }
                let policy = slot.as_mut().map(|p| p.as_mut()).ok_or_else(|| SimError::Worker("no policy".into()))?;
                let (scores, failed) = replay(world, scenario, needs, policy, index as u32, route, base, progress)?;
                policy.end_flight();
                if failed {
                    *slot = None;
                }
                Ok(scores)
            },
        )
        .collect();
    let mut frames = Vec::new();
    for route in scored {
        frames.extend(route?);
    }
    Ok(frames)
}

/// One route replayed to `policy`; also whether the policy failed (it is then replaced).
#[allow(clippy::too_many_arguments)]
fn replay(
    world: &World,
    scenario: &Scenario,
    needs: crate::adapter::Needs,
    policy: &mut dyn Policy,
    flight_id: u32,
    route: &RouteFrames,
    base: &FlightRoute,
    progress: &ProgressBar,
) -> Result<(Vec<FrameScore>, bool), SimError> {
    let coordinates = (scenario.track == Track::Full).then(|| Coordinates {
        start: base.start,
        end: base.end,
        route: base.plan.clone(),
        crs: world.crs.clone(),
    });
    let briefing = Briefing {
        flight_id,
        seed: stream(scenario.seed, Purpose::PolicySeed, u64::from(flight_id)).random::<u64>() >> 11,
        route_id: route.route_id,
        track: scenario.track,
        coordinates,
        end_frame: base.end_frame.clone(),
        camera: world.camera,
        nominal_altitude_m: base.altitude_m,
        step_m: scenario.step_m,
        history_frames: scenario.history_frames,
    };
    let gallery = match needs.candidates {
        Some(_) => Some(
            world
                .route_gallery(base, scenario.step_m)
                .map_err(|reason| SimError::Gallery { route_id: base.route_id, reason })?,
        ),
        None => None,
    };
    let mut failure = policy.reset(&briefing).err().map(|e| format!("reset: {e}"));
    let mut window: VecDeque<SeenFrame> = VecDeque::with_capacity(scenario.history_frames + 1);
    let mut scores = Vec::with_capacity(route.frames.len());
    for (step, (record, png)) in route.frames.iter().enumerate() {
        let target_heading_deg = record.position.bearing_to_deg(base.end);
        let mut score = FrameScore {
            frame_id: record.frame_id,
            route_id: route.route_id,
            base_route_id: route.base_route_id,
            frame_index: record.frame_index,
            augmentation: record.augmentation.as_str().to_string(),
            truth: [record.position.x_m, record.position.y_m],
            predictions: Vec::new(),
            heading_deg: None,
            target_heading_deg,
            error: None,
            latency_ms: 0.0,
        };
        if let Some(reason) = &failure {
            score.error = Some(reason.clone());
            scores.push(score);
            progress.inc(1);
            continue;
        }
        let image = image::load_from_memory(png)
            .map_err(|e| SimError::Routes {
                dataset: world.dataset.path.clone().into(),
                reason: format!(
                    "frame {} (route {}): its picture does not decode: {e}",
                    record.frame_id, route.route_id
                ),
            })?
            .to_rgb8();
        let origin = if scenario.track == Track::Full { MapPoint::new(0.0, 0.0) } else { base.start };
        window.push_back(SeenFrame {
            image: Arc::new(image),
            position_dr: MapPoint::new(record.position.x_m - origin.x_m, record.position.y_m - origin.y_m),
            heading_deg: record.heading_deg,
            step: step as u32,
        });
        while window.len() > scenario.history_frames.max(1) {
            window.pop_front();
        }
        let frames: Vec<SeenFrame> = window.iter().cloned().collect();
        let observation = Observation {
            step: step as u32,
            frames: &frames,
            candidates: gallery.as_deref(),
            truth: needs.truth.then_some(record.position),
        };
        let started = Instant::now();
        let answer = policy.step_ranked(&observation, RANKED);
        score.latency_ms = started.elapsed().as_secs_f64() * 1e3;
        match answer {
            Ok(ranked) => {
                score.predictions = ranked.positions.iter().take(RANKED).map(|p| [p.x_m, p.y_m]).collect();
                if let Answer::Heading { heading_deg } = ranked.answer {
                    score.heading_deg = Some(heading_deg);
                }
            }
            Err(e) => {
                let reason = format!("frame {}: {e}", record.frame_index);
                score.error = Some(reason.clone());
                failure = Some(reason);
            }
        }
        scores.push(score);
        progress.inc(1);
    }
    Ok((scores, failure.is_some()))
}
