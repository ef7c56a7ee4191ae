//! One closed-loop flight, step by step, with every draw from the flight's own seeded streams.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::runner::FlightSpec;
use super::scenario::Scenario;
use super::world::World;
use crate::adapter::{
    steer_along, Answer, Briefing, CandidateSet, Coordinates, Needs, Observation, Policy, PolicyError, SeenFrame, Track,
};
use crate::augment::{AugmentError, Drawn, Effect};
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
    let (mut flight, briefing) = Flight::start(world, scenario, spec, effects);
    if let Err(e) = policy.reset(&briefing) {
        return flight.finish(Termination::PolicyFailed { reason: format!("reset: {e}") });
    }
    let termination = loop {
        if let Err(ended) = flight.observe(world, scenario, needs) {
            break ended;
        }
        let answer = policy.step(&flight.observation());
        if let Err(ended) = flight.act(world, scenario, answer) {
            break ended;
        }
    };
    flight.finish(termination)
}

/// A flight in progress, one step at a time: what [`fly`] runs, and what an environment that
/// takes one action per call (the Python package's) steps, so that both fly the same flight.
/// Each step is [`Flight::observe`], then [`Flight::observation`] for the policy, then
/// [`Flight::act`] with its answer; [`Flight::finish`] gives the record.
pub struct Flight {
    set_index: usize,
    route_index: usize,
    rng: rand_chacha::ChaCha8Rng,
    /// The image effect and its draws; `None` without an effect, or while lent out
    /// ([`Flight::lend_draws`]).
    images: Option<ImageDraws>,
    /// The effect's draws for the next views, in order, made ahead ([`Flight::draw_ahead`]).
    ahead: VecDeque<Drawn>,
    has_effect: bool,
    wind_signs: [f64; 2],
    position: MapPoint,
    position_dr: MapPoint,
    heading: f64,
    /// What dead-reckoned positions are seen relative to: the start on the `paper` track.
    origin: MapPoint,
    history: VecDeque<SeenFrame>,
    candidates: Option<Arc<CandidateSet>>,
    truth: Option<MapPoint>,
    step: u32,
    record: FlightRecord,
    timing: StepTiming,
    /// When the current step began and when its observation was ready (for the timing).
    started: Instant,
    prepared: Instant,
}

/// A flight's image effect and the stream its draws come from, one image's draws at a time.
pub struct ImageDraws {
    effect: Effect,
    rng: rand_chacha::ChaCha8Rng,
    /// The camera's image size, width x height px.
    size: (u32, u32),
}

impl ImageDraws {
    /// The next image's draws.
    ///
    /// # Errors
    /// The effect cannot be drawn for the image size.
    pub fn draw(&mut self) -> Result<Drawn, AugmentError> {
        self.effect.draw(self.size.0, self.size.1, &mut self.rng)
    }
}

impl Flight {
    /// Draws the flight's start jitter, wind signs and image effect, and tells what the
    /// policy knows before the first step.
    pub fn start(world: &World, scenario: &Scenario, spec: &FlightSpec, effects: &[Effect]) -> (Flight, Briefing) {
        let set = &scenario.sets[spec.set_index];
        let route = &world.routes[spec.route_index];
        let mut rng = stream(scenario.seed, Purpose::Flight, spec.conditions_id as u64);
        let image_rng = stream(scenario.seed, Purpose::FlightImage, spec.conditions_id as u64);
        let jitter = scenario.start_jitter_m;
        let position = MapPoint::new(
            route.start.x_m + rng.random_range(-jitter..=jitter),
            route.start.y_m + rng.random_range(-jitter..=jitter),
        );
        let wind_signs = [if rng.random_bool(0.5) { 1.0 } else { -1.0 }, if rng.random_bool(0.5) { 1.0 } else { -1.0 }];
        let effect = (!effects.is_empty()).then(|| effects[rng.random_range(0..effects.len())].clone());
        let record = FlightRecord {
            flight_id: spec.flight_id,
            repeat: spec.repeat,
            set: set.name.clone(),
            trial: spec.trial,
            route_id: route.route_id,
            termination: Termination::StepLimit,
            steps: 0,
            effect: effect.as_ref().map(|e| e.tag().as_str().to_string()),
            end: point(route.end),
            track_true: vec![point(position)],
            track_dr: vec![point(route.start)],
            headings_deg: Vec::new(),
            altitudes_m: Vec::new(),
            storage_mb: 0.0,
            latencies_ms: Vec::new(),
        };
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
        let now = Instant::now();
        let flight = Flight {
            set_index: spec.set_index,
            route_index: spec.route_index,
            rng,
            has_effect: effect.is_some(),
            images: effect.map(|effect| ImageDraws {
                effect,
                rng: image_rng,
                size: (world.camera.width_px, world.camera.height_px),
            }),
            ahead: VecDeque::new(),
            wind_signs,
            position,
            position_dr: route.start,
            heading: route.plan.at(0.0).1,
            // On the paper track a policy knows its moves, not where it started:
            // dead-reckoned positions are seen relative to the start.
            origin: if track == Track::Full { MapPoint::new(0.0, 0.0) } else { route.start },
            history: VecDeque::with_capacity(scenario.history_frames + 1),
            candidates: None,
            truth: None,
            step: 0,
            record,
            timing: StepTiming::default(),
            started: now,
            prepared: now,
        };
        (flight, briefing)
    }

    /// Begins the next step: ends the flight if it arrived, reached the step limit or left
    /// the map, else renders and disturbs the view at the true pose and prepares what the
    /// policy sees.
    ///
    /// # Errors
    /// The flight is over, and how it ended.
    pub fn observe(&mut self, world: &World, scenario: &Scenario, needs: Needs) -> Result<(), Termination> {
        let pose = self.begin_view(world, scenario)?;
        let Ok((frame, _)) = world.view_renderer().render(&world.camera, &pose) else {
            return Err(Termination::LeftMap);
        };
        self.end_view(world, scenario, needs, &pose, frame)
    }

    /// [`Flight::observe`] up to the render: ends the flight if it arrived, reached the step
    /// limit or left the map, else gives the pose to render (with `world.view_renderer()`)
    /// and hand to [`Flight::end_view`].
    ///
    /// # Errors
    /// The flight is over, and how it ended.
    pub fn begin_view(&mut self, world: &World, scenario: &Scenario) -> Result<Pose, Termination> {
        let set = &scenario.sets[self.set_index];
        let route = &world.routes[self.route_index];
        if self.position.distance_to(route.end) <= scenario.arrival_m {
            return Err(Termination::Arrived);
        }
        if self.step >= scenario.max_steps {
            return Err(Termination::StepLimit);
        }
        if !world.view_map().georef.contains(self.position) {
            return Err(Termination::LeftMap);
        }
        self.started = Instant::now();
        let altitude_m = match set.altitude {
            Some(a) => route.altitude_m * (1.0 + self.rng.random_range(-a.max_fraction..=a.max_fraction)),
            None => route.altitude_m,
        };
        Ok(Pose { position: self.position, altitude_m, heading_deg: self.heading })
    }

    /// [`Flight::observe`] from the render on: disturbs `frame`, the view of `pose` from
    /// [`Flight::begin_view`], and prepares what the policy sees.
    ///
    /// # Errors
    /// The image effect or the candidate set cannot be made: the flight fails.
    pub fn end_view(
        &mut self,
        world: &World,
        scenario: &Scenario,
        needs: Needs,
        pose: &Pose,
        mut frame: image::RgbImage,
    ) -> Result<(), Termination> {
        let route = &world.routes[self.route_index];
        let altitude_m = pose.altitude_m;
        let rendered = Instant::now();
        if self.has_effect {
            let drawn = match (self.ahead.pop_front(), self.images.as_mut()) {
                (Some(drawn), _) => Ok(drawn),
                (None, Some(images)) => images.draw(),
                (None, None) => Err(AugmentError::Pipeline("the draws were lent out and not returned".into())),
            };
            if let Err(e) = drawn.and_then(|d| d.apply(&mut frame)) {
                return Err(Termination::PolicyFailed { reason: format!("step {}: image effect: {e}", self.step) });
            }
        }
        let disturbed = Instant::now();
        let seen_dr = MapPoint::new(self.position_dr.x_m - self.origin.x_m, self.position_dr.y_m - self.origin.y_m);
        self.history.push_back(SeenFrame {
            image: Arc::new(frame),
            position_dr: seen_dr,
            heading_deg: self.heading,
            step: self.step,
        });
        while self.history.len() > scenario.history_frames {
            self.history.pop_front();
        }
        self.history.make_contiguous();
        self.record.altitudes_m.push(altitude_m);
        self.candidates = match needs.candidates {
            Some(count) => {
                match world.candidates(route, self.step, count, scenario.candidate_spacing_m, scenario.step_m) {
                    Ok(set) => Some(set),
                    Err(reason) => return Err(Termination::PolicyFailed { reason: format!("candidates: {reason}") }),
                }
            }
            None => None,
        };
        self.truth = needs.truth.then_some(self.position);
        self.prepared = Instant::now();
        self.timing.render_s += (rendered - self.started).as_secs_f64();
        self.timing.disturbance_s += (disturbed - rendered).as_secs_f64();
        self.timing.observation_s += (self.prepared - disturbed).as_secs_f64();
        Ok(())
    }

    /// Makes the image effect's draws for the next view now, if it has an effect and they
    /// are not made yet: what the next [`Flight::observe`] then blends. The draws are the
    /// same whenever they are made (they come from the flight's own image stream, which
    /// nothing else draws from), so the flight is the same.
    ///
    /// # Errors
    /// The effect cannot be drawn for the camera's image size.
    pub fn draw_ahead(&mut self) -> Result<(), AugmentError> {
        if self.ahead.is_empty() {
            if let Some(images) = self.images.as_mut() {
                self.ahead.push_back(images.draw()?);
            }
        }
        Ok(())
    }

    /// Lends out the effect's stream of draws while the next view's are already made, so
    /// that another thread makes the draws of the views after them while this flight steps.
    /// `None` without an effect or without the next view's draws made.
    pub fn lend_draws(&mut self) -> Option<ImageDraws> {
        if !self.ahead.is_empty() {
            self.images.take()
        } else {
            None
        }
    }

    /// Takes back the stream [`Flight::lend_draws`] lent, with the draws made from it since,
    /// in order: they follow the draws that were ready when it was lent.
    pub fn return_draws(&mut self, draws: ImageDraws, made: impl IntoIterator<Item = Drawn>) {
        self.images = Some(draws);
        self.ahead.extend(made);
    }

    /// What the policy sees at the step [`Flight::observe`] began.
    pub fn observation(&self) -> Observation<'_> {
        Observation {
            step: self.step,
            frames: self.history.as_slices().0,
            candidates: self.candidates.as_deref(),
            truth: self.truth,
        }
    }

    /// Ends the step with the policy's answer: the commanded move plus the wind.
    ///
    /// # Errors
    /// The policy failed or answered a non-finite value: the flight is over.
    pub fn act(
        &mut self,
        world: &World,
        scenario: &Scenario,
        answer: Result<Answer, PolicyError>,
    ) -> Result<(), Termination> {
        let answered = Instant::now();
        self.record.latencies_ms.push(1e3 * (answered - self.prepared).as_secs_f64());
        let route = &world.routes[self.route_index];
        let step = self.step;
        let command = match answer {
            Ok(Answer::Heading { heading_deg }) if heading_deg.is_finite() => heading_deg,
            Ok(Answer::Position { position: estimate }) if estimate.is_finite() => {
                steer_along(&route.plan, route.end, estimate, scenario.step_m)
            }
            Ok(other) => {
                return Err(Termination::PolicyFailed { reason: format!("step {step}: non-finite answer {other:?}") })
            }
            Err(e) => return Err(Termination::PolicyFailed { reason: format!("step {step}: {e}") }),
        };
        let heading_cmd = wrap_deg(command);
        let set = &scenario.sets[self.set_index];
        let (wind_x, wind_y) = set.wind.map_or((0.0, 0.0), |wind| wind.step(self.wind_signs, &mut self.rng));
        let moved = self.position.offset(heading_cmd, scenario.step_m);
        self.position = MapPoint::new(moved.x_m + wind_x, moved.y_m + wind_y);
        self.position_dr = self.position_dr.offset(heading_cmd, scenario.step_m);
        self.heading = heading_cmd;
        self.step += 1;
        self.record.headings_deg.push(heading_cmd);
        self.record.track_true.push(point(self.position));
        self.record.track_dr.push(point(self.position_dr));
        let done = Instant::now();
        self.timing.steps += 1;
        self.timing.policy_s += (answered - self.prepared).as_secs_f64();
        self.timing.other_s += (done - answered).as_secs_f64();
        Ok(())
    }

    /// The true position now, map metres (for an environment's reward and info; never a
    /// policy's, except through [`Needs::truth`]).
    pub fn position(&self) -> MapPoint {
        self.position
    }

    /// The dead-reckoned position now (start plus commanded moves), map metres.
    pub fn position_dr(&self) -> MapPoint {
        self.position_dr
    }

    /// Moves flown so far.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// The record so far (its termination is set by [`Flight::finish`]).
    pub fn record(&self) -> &FlightRecord {
        &self.record
    }

    /// Ends the flight as `termination` says.
    pub fn finish(mut self, termination: Termination) -> (FlightRecord, StepTiming) {
        self.record.termination = termination;
        self.record.steps = self.step;
        (self.record, self.timing)
    }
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
