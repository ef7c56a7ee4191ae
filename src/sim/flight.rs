//! One closed-loop flight, step by step, with every draw from the flight's own seeded streams.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::runner::FlightSpec;
use super::scenario::Scenario;
use super::world::World;
use crate::adapter::{steer_along, Answer, Briefing, Coordinates, Needs, Observation, Policy, SeenFrame, Track};
use crate::augment::Effect;
use crate::camera::Pose;
use crate::geo::MapPoint;
use crate::metrics::Termination;
use crate::seeding::{stream, Purpose};

/// Everything recorded of one flight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightRecord {
    pub flight_id: u32,
    /// Which repeat of its conditions the flight is (`bench --repeats`); 0 when not repeated.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub repeat: u32,
    pub set: String,
    /// Index of the flight within its set.
    pub trial: u32,
    pub route_id: i32,
    pub termination: Termination,
    /// Moves flown.
    pub steps: u32,
    /// The image effect of the flight, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub effect: Option<String>,
    pub end: [f64; 2],
    /// True positions, map metres, from the jittered start: `steps + 1` points.
    pub track_true: Vec<[f64; 2]>,
    /// Dead-reckoned positions (start plus commanded moves).
    pub track_dr: Vec<[f64; 2]>,
    /// Commanded heading of each move, degrees counter-clockwise from east.
    pub headings_deg: Vec<f64>,
    /// Altitude of each frame the policy saw, metres.
    pub altitudes_m: Vec<f64>,
    /// Encoded size of the candidate images of the route, for matching policies, MB.
    pub storage_mb: f64,
    /// Milliseconds of each policy call, timed by the runner (the only non-deterministic field).
    pub latencies_ms: Vec<f64>,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

impl FlightRecord {
    pub fn positions(&self) -> Vec<MapPoint> {
        self.track_true.iter().map(|p| MapPoint::new(p[0], p[1])).collect()
    }
}

/// Where the simulator's time went, summed over steps (not part of the results' identity).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StepTiming {
    pub steps: u64,
    pub render_s: f64,
    pub disturbance_s: f64,
    pub observation_s: f64,
    pub policy_s: f64,
    /// Everything else of a step: history, bookkeeping, moves.
    pub other_s: f64,
}

impl StepTiming {
    pub fn add(&mut self, other: &StepTiming) {
        self.steps += other.steps;
        self.render_s += other.render_s;
        self.disturbance_s += other.disturbance_s;
        self.observation_s += other.observation_s;
        self.policy_s += other.policy_s;
        self.other_s += other.other_s;
    }

    /// Simulator time per step without the policy, milliseconds.
    pub fn overhead_ms_per_step(&self) -> f64 {
        1e3 * (self.render_s + self.disturbance_s + self.observation_s + self.other_s) / self.steps.max(1) as f64
    }
}

fn point(p: MapPoint) -> [f64; 2] {
    [p.x_m, p.y_m]
}

/// Wraps a heading into (-180, 180].
pub fn wrap_deg(heading: f64) -> f64 {
    let h = heading.rem_euclid(360.0);
    if h > 180.0 {
        h - 360.0
    } else {
        h
    }
}

/// Flies one flight. A policy failure ends the flight (recorded), never the run; the caller
/// discards a policy whose flight ended in [`Termination::PolicyFailed`].
pub fn fly(
    world: &World,
    scenario: &Scenario,
    spec: &FlightSpec,
    effects: &[Effect],
    needs: Needs,
    policy: &mut dyn Policy,
) -> (FlightRecord, StepTiming) {
    let set = &scenario.sets[spec.set_index];
    let route = &world.routes[spec.route_index];
    let mut rng = stream(scenario.seed, Purpose::Flight, spec.conditions_id as u64);
    let mut image_rng = stream(scenario.seed, Purpose::FlightImage, spec.conditions_id as u64);
    let jitter = scenario.start_jitter_m;
    let mut position = MapPoint::new(
        route.start.x_m + rng.random_range(-jitter..=jitter),
        route.start.y_m + rng.random_range(-jitter..=jitter),
    );
    let wind_signs = [if rng.random_bool(0.5) { 1.0 } else { -1.0 }, if rng.random_bool(0.5) { 1.0 } else { -1.0 }];
    let effect = (!effects.is_empty()).then(|| &effects[rng.random_range(0..effects.len())]);
    let mut position_dr = route.start;
    let mut heading = route.plan.at(0.0).1;

    let mut record = FlightRecord {
        flight_id: spec.flight_id,
        repeat: spec.repeat,
        set: set.name.clone(),
        trial: spec.trial,
        route_id: route.route_id,
        termination: Termination::StepLimit,
        steps: 0,
        effect: effect.map(|e| e.tag().as_str().to_string()),
        end: point(route.end),
        track_true: vec![point(position)],
        track_dr: vec![point(position_dr)],
        headings_deg: Vec::new(),
        altitudes_m: Vec::new(),
        storage_mb: 0.0,
        latencies_ms: Vec::new(),
    };
    let mut timing = StepTiming::default();

    let track = scenario.track;
    let briefing = Briefing {
        flight_id: spec.flight_id,
        // 53 bits, so that a JSON reader that parses numbers as doubles gets it exactly.
        seed: stream(scenario.seed, Purpose::PolicySeed, spec.flight_id as u64).random::<u64>() >> 11,
        route_id: route.route_id,
        track,
        coordinates: (track == Track::Full).then(|| Coordinates {
            start: route.start,
            end: route.end,
            route: route.plan.clone(),
            crs: world.crs.clone(),
        }),
        end_frame: route.end_frame.clone(),
        camera: world.camera,
        nominal_altitude_m: route.altitude_m,
        step_m: scenario.step_m,
        history_frames: scenario.history_frames,
    };
    // On the paper track a policy knows its moves, not where it started: dead-reckoned
    // positions are seen relative to the start.
    let origin = if track == Track::Full { MapPoint::new(0.0, 0.0) } else { route.start };
    if let Err(e) = policy.reset(&briefing) {
        record.termination = Termination::PolicyFailed { reason: format!("reset: {e}") };
        return (record, timing);
    }

    let mut history: VecDeque<SeenFrame> = VecDeque::with_capacity(scenario.history_frames + 1);
    let mut step: u32 = 0;
    record.termination = loop {
        if position.distance_to(route.end) <= scenario.arrival_m {
            break Termination::Arrived;
        }
        if step >= scenario.max_steps {
            break Termination::StepLimit;
        }
        if !world.map.georef.contains(position) {
            break Termination::LeftMap;
        }
        let started = Instant::now();
        let altitude_m = match set.altitude {
            Some(a) => route.altitude_m * (1.0 + rng.random_range(-a.max_fraction..=a.max_fraction)),
            None => route.altitude_m,
        };
        let pose = Pose { position, altitude_m, heading_deg: heading };
        let mut frame = match world.renderer.render(&world.camera, &pose) {
            Ok((image, _)) => image,
            Err(_) => break Termination::LeftMap,
        };
        let rendered = Instant::now();
        if let Some(effect) = effect {
            if let Err(e) = effect.apply(&mut frame, &mut image_rng) {
                break Termination::PolicyFailed { reason: format!("step {step}: image effect: {e}") };
            }
        }
        let disturbed = Instant::now();
        let seen_dr = MapPoint::new(position_dr.x_m - origin.x_m, position_dr.y_m - origin.y_m);
        history.push_back(SeenFrame { image: Arc::new(frame), position_dr: seen_dr, heading_deg: heading, step });
        while history.len() > scenario.history_frames {
            history.pop_front();
        }
        record.altitudes_m.push(altitude_m);
        let candidates = match needs.candidates {
            Some(count) => match world.candidates(route, step, count, scenario.candidate_spacing_m, scenario.step_m) {
                Ok(set) => Some(set),
                Err(reason) => break Termination::PolicyFailed { reason: format!("candidates: {reason}") },
            },
            None => None,
        };
        let prepared = Instant::now();
        let observation = Observation {
            step,
            frames: history.make_contiguous(),
            candidates: candidates.as_deref(),
            truth: needs.truth.then_some(position),
        };
        let answer = policy.step(&observation);
        let answered = Instant::now();
        record.latencies_ms.push(1e3 * (answered - prepared).as_secs_f64());
        let command = match answer {
            Ok(Answer::Heading { heading_deg }) if heading_deg.is_finite() => heading_deg,
            Ok(Answer::Position { position: estimate }) if estimate.is_finite() => {
                steer_along(&route.plan, route.end, estimate, scenario.step_m)
            }
            Ok(other) => {
                break Termination::PolicyFailed { reason: format!("step {step}: non-finite answer {other:?}") }
            }
            Err(e) => break Termination::PolicyFailed { reason: format!("step {step}: {e}") },
        };
        let heading_cmd = wrap_deg(command);
        let (wind_x, wind_y) = set.wind.map_or((0.0, 0.0), |wind| wind.step(wind_signs, &mut rng));
        let moved = position.offset(heading_cmd, scenario.step_m);
        position = MapPoint::new(moved.x_m + wind_x, moved.y_m + wind_y);
        position_dr = position_dr.offset(heading_cmd, scenario.step_m);
        heading = heading_cmd;
        step += 1;
        record.headings_deg.push(heading_cmd);
        record.track_true.push(point(position));
        record.track_dr.push(point(position_dr));
        let done = Instant::now();
        timing.steps += 1;
        timing.render_s += (rendered - started).as_secs_f64();
        timing.disturbance_s += (disturbed - rendered).as_secs_f64();
        timing.observation_s += (prepared - disturbed).as_secs_f64();
        timing.policy_s += (answered - prepared).as_secs_f64();
        timing.other_s += (done - answered).as_secs_f64();
    };
    record.steps = step;
    (record, timing)
}

#[cfg(test)]
mod tests {
    use super::wrap_deg;

    #[test]
    fn headings_wrap_into_the_half_open_circle() {
        assert_eq!(wrap_deg(180.0), 180.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(190.0), -170.0);
        assert_eq!(wrap_deg(-370.0), -10.0);
    }
}
