//! The runner: which flights a scenario holds, a deterministic share of them per shard, and
//! flying them in parallel with one policy per worker and a fresh one after a failure, each
//! finished flight handed to a callback (the journal) as it lands.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::flight::{fly, Flight, FlightRecord, StepTiming};
use super::scenario::Scenario;
use super::world::World;
use super::SimError;
use crate::adapter::{BatchPolicy, Policy, PolicyError, PolicyFactory};
use crate::augment::Effect;
use crate::metrics::Termination;

/// One flight to fly: its global id, the id of its conditions (the seed stream of its start,
/// wind and effects: the same for every repeat), its repeat, set, trial and route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FlightSpec {
    pub flight_id: u32,
    pub conditions_id: u32,
    pub repeat: u32,
    pub set_index: usize,
    pub trial: u32,
    pub route_index: usize,
}

/// A deterministic share of the flights: those whose id is `index` modulo `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn holds(&self, flight_id: u32) -> bool {
        flight_id % self.count == self.index
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = SimError;

    fn from_str(text: &str) -> Result<Shard, SimError> {
        let bad = || SimError::Shard(text.to_string());
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// The flights of a scenario in this shard. Flight ids run over the repeats, then the sets in
/// order; the trials of a set take the test routes in turn. A repeat's flight has the
/// conditions of the first repeat's flight of the same set and trial.
pub fn plan_flights(scenario: &Scenario, routes: usize, shard: Shard) -> Vec<FlightSpec> {
    let mut flights = Vec::new();
    let mut flight_id = 0u32;
    for repeat in 0..scenario.repeats.max(1) {
        let mut conditions_id = 0u32;
        for (set_index, set) in scenario.sets.iter().enumerate() {
            for trial in 0..set.flights {
                if shard.holds(flight_id) {
                    flights.push(FlightSpec {
                        flight_id,
                        conditions_id,
                        repeat,
                        set_index,
                        trial: trial as u32,
                        route_index: trial % routes.max(1),
                    });
                }
                flight_id += 1;
                conditions_id += 1;
            }
        }
    }
    flights
}

/// Called with each finished flight, from the worker that flew it; an error stops the run
/// (no further flight is taken) and is returned.
pub type OnFlight<'a> = dyn Fn(&FlightRecord, &StepTiming) -> Result<(), SimError> + Sync + 'a;

/// Flies the flights in parallel on the current rayon pool. Results are sorted by flight id,
/// so they do not depend on the thread count; the simulator's timing comes back per flight.
/// `on_flight` sees each flight as it finishes (the journal).
///
/// # Errors
/// A scenario whose image effects cannot be built, a policy that cannot be started at all
/// (checked once before any flight), or an error of `on_flight`.
///
/// With `together` above 1, a factory that steps many flights in one call
/// ([`PolicyFactory::create_batch`]) flies up to that many at once, in lockstep
/// ([`run_lockstep`]); its results are those of flying them one by one.
pub fn run_flights(
    world: &World,
    scenario: &Scenario,
    factory: &dyn PolicyFactory,
    flights: &[FlightSpec],
    together: usize,
    progress: &ProgressBar,
    on_flight: &OnFlight,
) -> Result<Vec<(FlightRecord, StepTiming)>, SimError> {
    let effects: Vec<Vec<Effect>> = scenario
        .sets
        .iter()
        .map(|set| set.image.as_ref().map_or(Ok(Vec::new()), |image| image.build(&set.name)))
        .collect::<Result<_, _>>()?;
    let needs = factory.needs();
    if needs.track > scenario.track {
        return Err(SimError::Track { model: factory.name(), needs: needs.track, track: scenario.track });
    }
    if together > 1 {
        if let Some(batch) = factory.create_batch(together.min(flights.len().max(1))) {
            let batch = batch.map_err(SimError::Policy)?;
            progress.set_length(flights.len() as u64);
            return run_lockstep(world, scenario, &effects, needs, batch, flights, together, progress, on_flight);
        }
    }
    // Start one policy up front: a command that cannot run is an error, not 280 failed flights.
    let first = factory.create().map_err(SimError::Policy)?;
    let spare = std::sync::Mutex::new(Some(first));
    let stopped: std::sync::Mutex<Option<SimError>> = std::sync::Mutex::new(None);
    let is_stopped = || stopped.lock().map_or(true, |s| s.is_some());
    progress.set_length(flights.len() as u64);
    let fly_one = |slot: &mut Option<Box<dyn Policy>>, spec: &FlightSpec| {
        if slot.is_none() {
            *slot = spare.lock().ok().and_then(|mut s| s.take());
        }
        let (record, timing) = match slot {
            Some(policy) => {
                let flown = fly(world, scenario, spec, &effects[spec.set_index], needs, policy.as_mut());
                policy.end_flight();
                flown
            }
            None => match factory.create() {
                Ok(mut policy) => {
                    let flown = fly(world, scenario, spec, &effects[spec.set_index], needs, policy.as_mut());
                    policy.end_flight();
                    *slot = Some(policy);
                    flown
                }
                Err(e) => {
                    let mut failed = fly_nothing(world, scenario, spec);
                    failed.termination = Termination::PolicyFailed { reason: e.to_string() };
                    (failed, StepTiming::default())
                }
            },
        };
        if matches!(record.termination, Termination::PolicyFailed { .. }) {
            // A failed policy may be in any state; the next flight gets a fresh one.
            *slot = None;
        }
        if let Err(e) = on_flight(&record, &timing) {
            if let Ok(mut first) = stopped.lock() {
                first.get_or_insert(e);
            }
        }
        progress.inc(1);
        (record, timing)
    };
    // Flights are not rayon jobs (a model that runs on a thread pool would make a waiting
    // flight steal others): each runs on a plain worker, in a one-thread pool of its own.
    let mut results =
        super::workers::map_on_workers(flights, || None, |slot, spec| (!is_stopped()).then(|| fly_one(slot, spec)))
            .map_err(|e| SimError::Worker(e.to_string()))?;
    if let Some(e) = stopped.into_inner().ok().flatten() {
        return Err(e);
    }
    results.sort_by_key(|(record, _)| record.flight_id);
    Ok(results)
}

/// Flies up to `together` flights at once, step by step: every active flight observes (in
/// parallel), the policy answers all their steps in one call, every flight acts; a finished
/// flight's slot takes the next flight at the next step. A flight's step latency is then the
/// time from its observation to its answer, the whole call's. The answers do not depend on
/// which flights share a call ([`BatchPolicy`]), and each flight draws from its own streams, so
/// the records are those of flights flown one by one; they are sorted by flight id.
///
/// # Errors
/// An error of `on_flight`, which stops the run.
#[allow(clippy::too_many_arguments)]
pub fn run_lockstep(
    world: &World,
    scenario: &Scenario,
    effects: &[Vec<Effect>],
    needs: crate::adapter::Needs,
    mut policy: Box<dyn BatchPolicy>,
    flights: &[FlightSpec],
    together: usize,
    progress: &ProgressBar,
    on_flight: &OnFlight,
) -> Result<Vec<(FlightRecord, StepTiming)>, SimError> {
    let slots = together.clamp(1, flights.len().max(1));
    let mut queue = flights.iter();
    let mut active: Vec<Option<Flight>> = (0..slots).map(|_| None).collect();
    let mut results = Vec::with_capacity(flights.len());
    let land = |flown: (FlightRecord, StepTiming), results: &mut Vec<(FlightRecord, StepTiming)>| {
        let outcome = on_flight(&flown.0, &flown.1);
        progress.inc(1);
        results.push(flown);
        outcome
    };
    loop {
        for (slot, place) in active.iter_mut().enumerate() {
            while place.is_none() {
                let Some(spec) = queue.next() else { break };
                let (flight, briefing) = Flight::start(world, scenario, spec, &effects[spec.set_index]);
                match policy.reset(slot, &briefing) {
                    Ok(()) => *place = Some(flight),
                    Err(e) => {
                        land(flight.finish(Termination::PolicyFailed { reason: format!("reset: {e}") }), &mut results)?
                    }
                }
            }
        }
        if active.iter().all(Option::is_none) {
            break;
        }
        let ended: Vec<Option<Termination>> = active
            .par_iter_mut()
            .map(|place| place.as_mut().and_then(|flight| flight.observe(world, scenario, needs).err()))
            .collect();
        for (place, end) in active.iter_mut().zip(ended) {
            if let Some(termination) = end {
                if let Some(flight) = place.take() {
                    land(flight.finish(termination), &mut results)?;
                }
            }
        }
        let steps: Vec<(usize, crate::adapter::Observation<'_>)> = active
            .iter()
            .enumerate()
            .filter_map(|(slot, place)| place.as_ref().map(|flight| (slot, flight.observation())))
            .collect();
        if steps.is_empty() {
            continue;
        }
        let answers = policy.step(&steps);
        let slots_asked: Vec<usize> = steps.iter().map(|(slot, _)| *slot).collect();
        drop(steps);
        let mut answers = answers.into_iter();
        for slot in slots_asked {
            let answer = answers.next().unwrap_or_else(|| Err(PolicyError::Io("no answer for this flight".into())));
            let Some(flight) = active[slot].as_mut() else { continue };
            if let Err(termination) = flight.act(world, scenario, answer) {
                if let Some(flight) = active[slot].take() {
                    land(flight.finish(termination), &mut results)?;
                }
            }
        }
    }
    results.sort_by_key(|(record, _)| record.flight_id);
    Ok(results)
}

/// Sets each flight's candidate storage: what a matching policy needs stored for its route, a
/// figure of the route, not of a step, so it is computed once per route after the flights
/// and charged to no step. Flights that never moved store nothing.
///
/// # Errors
/// A route whose candidate images cannot be rendered.
pub fn set_candidate_storage(
    world: &World,
    scenario: &Scenario,
    needs: crate::adapter::Needs,
    records: &mut [FlightRecord],
) -> Result<(), SimError> {
    if let Some(count) = needs.candidates {
        let index_of: BTreeMap<i32, usize> = world.routes.iter().enumerate().map(|(i, r)| (r.route_id, i)).collect();
        let mut flown: Vec<usize> = records.iter().filter_map(|r| index_of.get(&r.route_id).copied()).collect();
        flown.sort_unstable();
        flown.dedup();
        let storage: BTreeMap<i32, u64> = flown
            .par_iter()
            .map(|&index| {
                let route = &world.routes[index];
                world
                    .candidate_storage_bytes(route, count, scenario.candidate_spacing_m, scenario.step_m)
                    .map(|bytes| (route.route_id, bytes))
                    .map_err(|reason| SimError::CandidateStorage { route_id: route.route_id, reason })
            })
            .collect::<Result<_, _>>()?;
        for record in records.iter_mut() {
            if record.steps > 0 {
                record.storage_mb = storage.get(&record.route_id).copied().unwrap_or(0) as f64 / 1e6;
            }
        }
    }
    Ok(())
}

/// The simulator's timing summed per set.
pub fn timing_per_set(flown: &[(FlightRecord, StepTiming)]) -> BTreeMap<String, StepTiming> {
    let mut per_set: BTreeMap<String, StepTiming> = BTreeMap::new();
    for (record, t) in flown {
        per_set.entry(record.set.clone()).or_default().add(t);
    }
    per_set
}

/// The record of a flight that never started.
fn fly_nothing(world: &World, scenario: &Scenario, spec: &FlightSpec) -> FlightRecord {
    let route = &world.routes[spec.route_index];
    FlightRecord {
        flight_id: spec.flight_id,
        repeat: spec.repeat,
        set: scenario.sets[spec.set_index].name.clone(),
        trial: spec.trial,
        route_id: route.route_id,
        termination: Termination::StepLimit,
        steps: 0,
        effect: None,
        end: [route.end.x_m, route.end.y_m],
        track_true: Vec::new(),
        track_dr: Vec::new(),
        headings_deg: Vec::new(),
        altitudes_m: Vec::new(),
        storage_mb: 0.0,
        latencies_ms: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_flights() {
        let scenario = Scenario::load("paper").unwrap();
        let all = plan_flights(&scenario, 7, Shard::WHOLE);
        assert_eq!(all.len(), 260);
        let mut merged: Vec<FlightSpec> =
            (0..3).flat_map(|i| plan_flights(&scenario, 7, Shard { index: i, count: 3 })).collect();
        merged.sort_by_key(|f| f.flight_id);
        assert_eq!(merged, all);
        assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
        // Repeats get new ids and keep their conditions.
        let mut repeated = scenario.clone();
        repeated.repeats = 3;
        let thrice = plan_flights(&repeated, 7, Shard::WHOLE);
        assert_eq!(thrice.len(), 780);
        for (i, f) in thrice.iter().enumerate() {
            let first = &all[i % 260];
            assert_eq!((f.flight_id, f.repeat), (i as u32, (i / 260) as u32));
            assert_eq!(
                (f.conditions_id, f.set_index, f.route_index),
                (first.flight_id, first.set_index, first.route_index)
            );
        }
        for bad in ["3/3", "1", "a/b", "0/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
