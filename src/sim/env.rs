//! A flight as a reinforcement-learning environment: one action per call, on the same
//! [`Flight`] stepper that `bench` drives, so a flight stepped here with the answers a policy
//! gave in `bench` is that flight, draw for draw. The Python package (`python/`) wraps it as a
//! Gymnasium environment; its reward is defined here.
//!
//! The reward of a step is the progress of the true position along the planned route, in
//! steps (`(along after - along before) / step_m`, negative when flying back), plus
//! [`EnvOptions::arrival_bonus`] on the step that arrives. A flight is `terminated` on
//! arrival and `truncated` at the step limit or when its view leaves the map.

use std::path::PathBuf;
use std::sync::Arc;

use super::flight::{Flight, FlightRecord, ImageDraws};
use super::runner::{plan_flights, FlightSpec, Shard};
use super::scenario::Scenario;
use super::world::World;
use super::SimError;
use crate::adapter::{check_candidate_count, Answer, Briefing, Needs, Observation, Track};
use crate::augment::{Drawn, Effect};
use crate::camera::Pose;
use crate::dataset::Split;
use crate::geo::MapPoint;
use crate::metrics::Termination;

/// Errors of using an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("{0}")]
    Options(String),
    #[error("no flight in progress: call reset first{0}")]
    NotStarted(&'static str),
    #[error("flight {flight_id}: {reason}")]
    Flight { flight_id: u32, reason: String },
    #[error("invalid action: {0}")]
    Action(String),
}

/// How to open an environment.
#[derive(Debug, Clone)]
pub struct EnvOptions {
    pub dataset: PathBuf,
    /// A built-in scenario's name or a scenario file.
    pub scenario: String,
    /// Fly only this trial set; every set of the scenario when `None`.
    pub set: Option<String>,
    /// The scenario's seed instead of its own (`bench --seed`).
    pub seed: Option<u64>,
    /// The track instead of the scenario's (`bench --track`).
    pub track: Option<Track>,
    /// Candidate images per step (1 + 4k), for matching policies.
    pub candidates: Option<usize>,
    /// The dataset's map, when the manifest's path and the data folders do not have it.
    pub map: Option<PathBuf>,
    /// Which split's routes are flown: the test split, as `bench`, or the train split (what a
    /// participants' release holds; `bench --routes train`).
    pub routes: Split,
    /// Check the routes table against the manifest before the first flight.
    pub verify: bool,
    /// Reward added on the step that arrives.
    pub arrival_bonus: f64,
}

impl EnvOptions {
    pub fn new(dataset: impl Into<PathBuf>, scenario: impl Into<String>) -> EnvOptions {
        EnvOptions {
            dataset: dataset.into(),
            scenario: scenario.into(),
            set: None,
            seed: None,
            track: None,
            candidates: None,
            map: None,
            routes: Split::Test,
            verify: true,
            arrival_bonus: 10.0,
        }
    }
}

/// What every environment of one dataset and scenario shares: the world (map, routes, end
/// frames, candidate sets) and the flights to fly, in `bench`'s flight-id order.
pub struct EnvShared {
    pub world: World,
    pub scenario: Scenario,
    effects: Vec<Vec<Effect>>,
    needs: Needs,
    /// The index into `scenario.sets` of the flown set, if one.
    set_filter: Option<usize>,
    pub arrival_bonus: f64,
}

impl EnvShared {
    /// Opens the dataset's world and the scenario.
    ///
    /// # Errors
    /// A scenario, set, track or candidate count that is not valid, or a dataset that cannot
    /// be flown (as `bench`).
    pub fn open(options: &EnvOptions) -> Result<EnvShared, EnvError> {
        let mut scenario = Scenario::load(&options.scenario)?;
        if let Some(seed) = options.seed {
            scenario.seed = seed;
        }
        if let Some(track) = options.track {
            scenario.track = track;
        }
        let set_filter = match &options.set {
            Some(name) => Some(scenario.sets.iter().position(|s| &s.name == name).ok_or_else(|| {
                let names: Vec<&str> = scenario.sets.iter().map(|s| s.name.as_str()).collect();
                EnvError::Options(format!(
                    "scenario {} has no set {name:?}; its sets are {}",
                    scenario.name,
                    names.join(", ")
                ))
            })?),
            None => None,
        };
        if let Some(count) = options.candidates {
            check_candidate_count(count).map_err(EnvError::Options)?;
        }
        if !options.arrival_bonus.is_finite() {
            return Err(EnvError::Options(format!("arrival bonus {} is not finite", options.arrival_bonus)));
        }
        let effects = scenario
            .sets
            .iter()
            .map(|set| set.image.as_ref().map_or(Ok(Vec::new()), |image| image.build(&set.name)))
            .collect::<Result<_, _>>()?;
        let world = World::open_split(&options.dataset, options.map.as_deref(), None, options.routes, options.verify)?;
        let needs = Needs { candidates: options.candidates, truth: false, track: Track::Paper };
        Ok(EnvShared { world, scenario, effects, needs, set_filter, arrival_bonus: options.arrival_bonus })
    }

    /// The flights, in `bench`'s order: every planned flight, or the chosen set's.
    pub fn flights(&self) -> Vec<FlightSpec> {
        let mut flights = plan_flights(&self.scenario, self.world.routes.len(), Shard::WHOLE);
        if let Some(set) = self.set_filter {
            flights.retain(|f| f.set_index == set);
        }
        flights
    }

    /// Names of the sets flown.
    pub fn set_names(&self) -> Vec<String> {
        match self.set_filter {
            Some(i) => vec![self.scenario.sets[i].name.clone()],
            None => self.scenario.sets.iter().map(|s| s.name.clone()).collect(),
        }
    }
}

/// What one step gave.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    pub reward: f64,
    /// The flight arrived.
    pub terminated: bool,
    /// The flight reached the step limit or left the map.
    pub truncated: bool,
}

/// One environment: a flight at a time over the shared world. It flies the flights
/// `first, first + stride, ...` of [`EnvShared::flights`] in turn (a vector environment gives
/// each of its environments its own `first`), or the flight a reset asks for.
pub struct Env {
    shared: Arc<EnvShared>,
    /// The shared scenario, with this environment's seed.
    scenario: Scenario,
    flights: Vec<FlightSpec>,
    first: usize,
    stride: usize,
    /// Which of this environment's flights the next reset without a flight takes.
    next: usize,
    flight: Option<(Flight, Briefing, FlightSpec)>,
    /// The last finished flight's record.
    finished: Option<FlightRecord>,
    along_m: f64,
    /// The pose of the view a begun step waits for, and the step's reward so far.
    viewing: Option<(Pose, f64)>,
}

/// How [`Env::step_begin`] left a step.
#[derive(Debug, Clone)]
pub enum Begun {
    /// The flight ended: the step is over.
    Ended(EnvStep),
    /// The view of this pose is to be rendered and given to [`Env::step_end`].
    View(Pose),
}

impl Env {
    pub fn new(shared: Arc<EnvShared>, first: usize, stride: usize) -> Env {
        let flights = shared.flights();
        let scenario = shared.scenario.clone();
        Env {
            shared,
            scenario,
            flights,
            first,
            stride: stride.max(1),
            next: 0,
            flight: None,
            finished: None,
            along_m: 0.0,
            viewing: None,
        }
    }

    pub fn shared(&self) -> &Arc<EnvShared> {
        &self.shared
    }

    /// The scenario flown, with this environment's seed.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Starts a flight and takes its first view. `seed` replaces the scenario's seed (and
    /// this environment's flights start again from its first); `flight` picks a flight by its
    /// `bench` flight id instead of the next one in turn.
    ///
    /// # Errors
    /// A flight id the scenario does not have, or a flight that ends before its first view.
    pub fn reset(&mut self, seed: Option<u64>, flight_id: Option<u32>) -> Result<(), EnvError> {
        if let Some(seed) = seed {
            self.scenario.seed = seed;
            self.next = 0;
        }
        let spec = match flight_id {
            Some(id) => *self.flights.iter().find(|f| f.flight_id == id).ok_or_else(|| {
                EnvError::Options(format!(
                    "no flight {id}: the environment flies flight ids {}..{}",
                    self.flights.first().map_or(0, |f| f.flight_id),
                    self.flights.last().map_or(0, |f| f.flight_id + 1)
                ))
            })?,
            None => {
                let mine = self.flights.len().saturating_sub(self.first).div_ceil(self.stride).max(1);
                let index = (self.first + (self.next % mine) * self.stride) % self.flights.len().max(1);
                self.next += 1;
                *self.flights.get(index).ok_or_else(|| EnvError::Options("the scenario has no flights".into()))?
            }
        };
        let shared = &self.shared;
        let (mut flight, briefing) =
            Flight::start(&shared.world, &self.scenario, &spec, &shared.effects[spec.set_index]);
        if let Err(ended) = flight.observe(&shared.world, &self.scenario, shared.needs) {
            return Err(EnvError::Flight {
                flight_id: spec.flight_id,
                reason: format!("ended before its first view: {ended:?}"),
            });
        }
        self.along_m = self.along(spec.route_index, flight.position());
        self.flight = Some((flight, briefing, spec));
        self.finished = None;
        self.viewing = None;
        Ok(())
    }

    fn along(&self, route_index: usize, position: MapPoint) -> f64 {
        self.shared.world.routes[route_index].plan.project(position).1
    }

    /// Moves by `answer` and takes the next view.
    ///
    /// # Errors
    /// No flight in progress, a non-finite answer (which fails a flight in `bench`), or an
    /// image effect or candidate set that cannot be made.
    pub fn step(&mut self, answer: Answer) -> Result<EnvStep, EnvError> {
        match self.step_begin(answer)? {
            Begun::Ended(step) => Ok(step),
            Begun::View(pose) => {
                let frame = self.shared.world.view_renderer().render(&self.shared.world.camera, &pose).ok();
                self.step_end(frame.map(|(frame, _)| frame))
            }
        }
    }

    /// [`Env::step`] up to the render: moves by `answer`, and either ends the step (the
    /// flight is over) or gives the pose whose view [`Env::step_end`] takes next, rendered
    /// with `shared().world.view_renderer()` (in bands, on other threads, if need be).
    ///
    /// # Errors
    /// As [`Env::step`]; also a step begun while the last one is not ended.
    pub fn step_begin(&mut self, answer: Answer) -> Result<Begun, EnvError> {
        let finite = match answer {
            Answer::Heading { heading_deg } => heading_deg.is_finite(),
            Answer::Position { position } => position.is_finite(),
        };
        if !finite {
            // Refused before the flight sees it, so a corrected action continues the flight.
            return Err(EnvError::Action(format!("non-finite answer {answer:?}")));
        }
        if self.viewing.is_some() {
            return Err(EnvError::Options("a step was begun and its view not given (step_end)".into()));
        }
        let Some((mut flight, briefing, spec)) = self.flight.take() else {
            return Err(EnvError::NotStarted(if self.finished.is_some() { " (the last flight is over)" } else { "" }));
        };
        let shared = Arc::clone(&self.shared);
        let (world, scenario) = (&shared.world, &self.scenario);
        if let Err(ended) = flight.act(world, scenario, Ok(answer)) {
            return Err(EnvError::Flight { flight_id: spec.flight_id, reason: format!("{ended:?}") });
        }
        let along = self.along(spec.route_index, flight.position());
        let reward = (along - self.along_m) / scenario.step_m;
        self.along_m = along;
        match flight.begin_view(world, scenario) {
            Ok(pose) => {
                self.flight = Some((flight, briefing, spec));
                self.viewing = Some((pose, reward));
                Ok(Begun::View(pose))
            }
            Err(ended) => self.end(flight, spec, ended, reward).map(Begun::Ended),
        }
    }

    /// [`Env::step`] from the render on: `frame` is the view of the pose
    /// [`Env::step_begin`] gave, `None` if it could not be rendered (the view left the map).
    ///
    /// # Errors
    /// As [`Env::step`]; also no step begun.
    pub fn step_end(&mut self, frame: Option<image::RgbImage>) -> Result<EnvStep, EnvError> {
        let (Some((pose, reward)), Some((mut flight, briefing, spec))) = (self.viewing.take(), self.flight.take())
        else {
            return Err(EnvError::Options("no step begun (step_begin) to end".into()));
        };
        let shared = Arc::clone(&self.shared);
        let viewed = match frame {
            Some(frame) => flight.end_view(&shared.world, &self.scenario, shared.needs, &pose, frame),
            None => Err(Termination::LeftMap),
        };
        match viewed {
            Ok(()) => {
                self.flight = Some((flight, briefing, spec));
                Ok(EnvStep { reward, terminated: false, truncated: false })
            }
            Err(ended) => self.end(flight, spec, ended, reward),
        }
    }

    /// Ends the flight in progress as `ended`, after the step that earned `reward`.
    fn end(
        &mut self,
        flight: Flight,
        spec: FlightSpec,
        ended: Termination,
        mut reward: f64,
    ) -> Result<EnvStep, EnvError> {
        if let Termination::PolicyFailed { reason } = ended {
            return Err(EnvError::Flight { flight_id: spec.flight_id, reason });
        }
        let terminated = ended == Termination::Arrived;
        if terminated {
            reward += self.shared.arrival_bonus;
        }
        let (record, _) = flight.finish(ended);
        self.finished = Some(record);
        Ok(EnvStep { reward, terminated, truncated: !terminated })
    }

    /// Makes the image effect's draws for the flight's next view now ([`Flight::draw_ahead`]);
    /// nothing without a flight in progress.
    ///
    /// # Errors
    /// The effect cannot be drawn; the next step fails the same way.
    pub fn draw_ahead(&mut self) -> Result<(), EnvError> {
        match self.flight.as_mut() {
            Some((flight, _, spec)) => flight
                .draw_ahead()
                .map_err(|e| EnvError::Flight { flight_id: spec.flight_id, reason: format!("image effect: {e}") }),
            None => Ok(()),
        }
    }

    /// Lends out the flight's stream of image draws while its next view's are made
    /// ([`Flight::lend_draws`]): another thread can then make the draws after them during
    /// the next step.
    pub fn lend_draws(&mut self) -> Option<ImageDraws> {
        self.flight.as_mut().and_then(|(flight, _, _)| flight.lend_draws())
    }

    /// Takes back what [`Env::lend_draws`] lent, with the draws made from it since. If the
    /// flight ended meanwhile, they go with it.
    pub fn return_draws(&mut self, draws: ImageDraws, made: impl IntoIterator<Item = Drawn>) {
        if let Some((flight, _, _)) = self.flight.as_mut() {
            flight.return_draws(draws, made);
        }
    }

    /// The flight in progress: its stepper, briefing and spec.
    pub fn flight(&self) -> Option<(&Flight, &Briefing, &FlightSpec)> {
        self.flight.as_ref().map(|(f, b, s)| (f, b, s))
    }

    /// What the policy sees now, while a flight is in progress.
    pub fn observation(&self) -> Option<Observation<'_>> {
        self.flight.as_ref().map(|(f, _, _)| f.observation())
    }

    /// The record of the flight that just ended (as `bench`'s results hold it, latencies
    /// being the time between steps), until the next reset.
    pub fn finished(&self) -> Option<&FlightRecord> {
        self.finished.as_ref()
    }
}
