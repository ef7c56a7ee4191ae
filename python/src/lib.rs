//! `uavnav._native`: the simulator's environments for Python. One environment
//! ([`NativeEnv`]) or N of them stepped together on Rust threads with the GIL released
//! ([`NativeVecEnv`]), over one shared world. The Gymnasium classes, spaces and the `Policy`
//! base class are Python (`uavnav/`); this module only moves flights and copies what they
//! see into Python memory, once per step.

use std::path::PathBuf;
use std::sync::Arc;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict};
use rayon::prelude::*;

use uavnav::adapter::process::briefing_message;
use uavnav::adapter::{Answer, Observation, Track};
use uavnav::dataset::Split;
use uavnav::geo::MapPoint;
use uavnav::sim::env::{Env, EnvError, EnvOptions, EnvShared, EnvStep};

// As in the binary: frames are 170 KB buffers, which glibc serves with mmap/munmap and a page
// fault per page; mimalloc reuses them. Only Rust's allocations use it; Python's are its own.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn error(e: EnvError) -> PyErr {
    match e {
        EnvError::Options(_) | EnvError::Action(_) | EnvError::NotStarted(_) => PyValueError::new_err(e.to_string()),
        other => PyRuntimeError::new_err(other.to_string()),
    }
}

/// How to open an environment, as the Python side passes it: a dict with every key (the
/// defaults live in `uavnav/env.py`).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct Options {
    dataset: PathBuf,
    scenario: String,
    set: Option<String>,
    seed: Option<u64>,
    track: Option<String>,
    candidates: Option<usize>,
    map: Option<PathBuf>,
    routes: String,
    verify: bool,
    arrival_bonus: f64,
}

impl Options {
    /// Opens the world and the scenario, with the GIL released.
    fn open(self, py: Python<'_>) -> PyResult<Arc<EnvShared>> {
        let track = match self.track {
            Some(t) => Some(Track::parse(&t).map_err(PyValueError::new_err)?),
            None => None,
        };
        let routes = Split::parse(&self.routes).ok_or_else(|| {
            PyValueError::new_err(format!("routes {:?}: expected \"test\" or \"train\"", self.routes))
        })?;
        let options = EnvOptions {
            dataset: self.dataset,
            scenario: self.scenario,
            set: self.set,
            seed: self.seed,
            track,
            candidates: self.candidates,
            map: self.map,
            routes,
            verify: self.verify,
            arrival_bonus: self.arrival_bonus,
        };
        py.detach(|| EnvShared::open(&options)).map(Arc::new).map_err(error)
    }
}

/// A new `bytearray` of `len` bytes, filled by `fill` with the GIL released (on the caller's
/// rayon pool, if it uses one). Unlike `PyByteArray::new_with` it is not zeroed first: the
/// frames are megabytes per step, and `fill` writes every byte.
fn filled_bytearray<'py>(
    py: Python<'py>,
    len: usize,
    fill: impl FnOnce(&mut [u8]) + Send,
) -> PyResult<Bound<'py, PyByteArray>> {
    let size = isize::try_from(len).map_err(|_| PyValueError::new_err(format!("{len} bytes")))?;
    // SAFETY: a null source makes CPython allocate `size` bytes uninitialised and return a new
    // reference (or null with an exception set, which from_owned_ptr_or_err turns into Err).
    let any =
        unsafe { Bound::from_owned_ptr_or_err(py, pyo3::ffi::PyByteArray_FromStringAndSize(std::ptr::null(), size))? };
    let array = any.cast_into::<PyByteArray>().map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    // SAFETY: the bytearray was just made and no Python code has seen it, so nothing else
    // reads or resizes it while `fill` writes; `fill` writes all of it.
    let bytes = unsafe { array.as_bytes_mut() };
    py.detach(|| fill(bytes));
    Ok(array)
}

fn f64s<'py>(py: Python<'py>, values: &[f64]) -> Bound<'py, PyByteArray> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    PyByteArray::new(py, &bytes)
}

fn i64s<'py>(py: Python<'py>, values: &[i64]) -> Bound<'py, PyByteArray> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    PyByteArray::new(py, &bytes)
}

/// Bytes of one frame (height x width x 3).
fn frame_bytes(shared: &EnvShared) -> usize {
    let camera = &shared.world.camera;
    camera.width_px as usize * camera.height_px as usize * 3
}

/// Writes the observation's frames into `out` (K frames, oldest first, the current one last;
/// the slots before the first frame of a young flight stay zero), and returns the count.
fn write_frames(observation: &Observation, out: &mut [u8], frame: usize) -> usize {
    let k = out.len() / frame;
    let n = observation.frames.len().min(k);
    out[..(k - n) * frame].fill(0);
    for (slot, seen) in
        out[(k - n) * frame..].chunks_exact_mut(frame).zip(&observation.frames[observation.frames.len() - n..])
    {
        slot.copy_from_slice(seen.image.as_raw());
    }
    n
}

fn write_candidates(observation: &Observation, out: &mut [u8], frame: usize) {
    if let Some(set) = observation.candidates {
        for (slot, c) in out.chunks_exact_mut(frame).zip(&set.candidates) {
            slot.copy_from_slice(c.image.as_raw());
        }
    }
}

fn point(p: MapPoint) -> [f64; 2] {
    [p.x_m, p.y_m]
}

fn answer(kind: &str, action: &[f64]) -> PyResult<Answer> {
    match (kind, action) {
        ("heading", [h]) => Ok(Answer::Heading { heading_deg: *h }),
        ("position", [x, y]) => Ok(Answer::Position { position: MapPoint::new(*x, *y) }),
        ("heading", _) => Err(PyValueError::new_err(format!("a heading action is one number, got {}", action.len()))),
        ("position", _) => {
            Err(PyValueError::new_err(format!("a position action is two numbers, got {}", action.len())))
        }
        (other, _) => {
            Err(PyValueError::new_err(format!("unknown action kind {other:?}: expected heading or position")))
        }
    }
}

/// The step's candidate set: (images, N x height x width x 3 bytes; positions; headings), or
/// None.
#[allow(clippy::type_complexity)]
fn candidate_set<'py>(
    py: Python<'py>,
    env: &Env,
) -> PyResult<Option<(Bound<'py, PyByteArray>, Vec<[f64; 2]>, Vec<f64>)>> {
    let frame = frame_bytes(env.shared());
    let Some(observation) = env.observation() else { return Ok(None) };
    let Some(set) = observation.candidates else { return Ok(None) };
    let images = filled_bytearray(py, set.candidates.len() * frame, |out| write_candidates(&observation, out, frame))?;
    let positions = set.candidates.iter().map(|c| point(c.position)).collect();
    let headings = set.candidates.iter().map(|c| c.heading_deg).collect();
    Ok(Some((images, positions, headings)))
}

/// The end frame of the flight in progress, height x width x 3 bytes.
fn end_frame<'py>(py: Python<'py>, env: &Env) -> PyResult<Bound<'py, PyByteArray>> {
    let (_, briefing, _) = env.flight().ok_or_else(|| error(EnvError::NotStarted("")))?;
    Ok(PyByteArray::new(py, briefing.end_frame.as_raw()))
}

/// The briefing of the flight in progress as JSON (the `process` protocol's reset message
/// without its `type` and `end_frame`).
fn briefing_json(env: &Env) -> PyResult<String> {
    let (_, briefing, _) = env.flight().ok_or_else(|| error(EnvError::NotStarted("")))?;
    Ok(briefing_message(briefing).to_string())
}

fn record_json(env: &Env) -> PyResult<Option<String>> {
    env.finished().map(|r| serde_json::to_string(r).map_err(|e| PyRuntimeError::new_err(e.to_string()))).transpose()
}

/// One environment: a flight at a time.
#[pyclass(module = "uavnav._native")]
struct NativeEnv {
    env: Env,
}

#[pymethods]
impl NativeEnv {
    #[new]
    fn new(py: Python<'_>, options: Options) -> PyResult<NativeEnv> {
        Ok(NativeEnv { env: Env::new(options.open(py)?, 0, 1) })
    }

    /// The scenario as JSON (seed, step, thresholds, sets).
    fn scenario_json(&self) -> PyResult<String> {
        serde_json::to_string(self.env.scenario()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Flight ids flown, in order.
    fn flight_ids(&self) -> Vec<u32> {
        self.env.shared().flights().iter().map(|f| f.flight_id).collect()
    }

    /// (height, width) of a frame.
    fn frame_shape(&self) -> (u32, u32) {
        let c = &self.env.shared().world.camera;
        (c.height_px, c.width_px)
    }

    #[pyo3(signature = (seed=None, flight=None))]
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>, flight: Option<u32>) -> PyResult<()> {
        let env = &mut self.env;
        py.detach(|| env.reset(seed, flight)).map_err(error)
    }

    fn briefing_json(&self) -> PyResult<String> {
        briefing_json(&self.env)
    }

    fn end_frame<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyByteArray>> {
        end_frame(py, &self.env)
    }

    /// The current view and its history: (K x height x width x 3 bytes, the rest as
    /// [`small_parts`] of one environment).
    fn observe<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let observation = self.env.observation().ok_or_else(|| error(EnvError::NotStarted("")))?;
        let frame = frame_bytes(self.env.shared());
        let k = self.env.scenario().history_frames;
        let frames = filled_bytearray(py, k * frame, |out| {
            write_frames(&observation, out, frame);
        })?;
        Ok((frames, small_parts(py, std::slice::from_ref(&self.env), k)?))
    }

    #[allow(clippy::type_complexity)]
    fn candidates<'py>(&self, py: Python<'py>) -> PyResult<Option<(Bound<'py, PyByteArray>, Vec<[f64; 2]>, Vec<f64>)>> {
        candidate_set(py, &self.env)
    }

    /// Moves: `kind` is "heading" (one number, degrees counter-clockwise from east) or
    /// "position" (x, y map metres: "I am here"). Returns (reward, terminated, truncated).
    fn step(&mut self, py: Python<'_>, kind: &str, action: Vec<f64>) -> PyResult<(f64, bool, bool)> {
        let answer = answer(kind, &action)?;
        let env = &mut self.env;
        let EnvStep { reward, terminated, truncated } = py.detach(|| env.step(answer)).map_err(error)?;
        Ok((reward, terminated, truncated))
    }

    /// The record of the flight that just ended, as JSON (the `flights` entry of `bench`'s
    /// results.json), or None while a flight is in progress.
    fn record_json(&self) -> PyResult<Option<String>> {
        record_json(&self.env)
    }
}

/// N environments over one world, stepped together on Rust threads with the GIL released.
/// Environment i flies flights i, i + N, ... of the scenario in turn.
#[pyclass(module = "uavnav._native")]
struct NativeVecEnv {
    envs: Vec<Env>,
    pool: rayon::ThreadPool,
}

#[pymethods]
impl NativeVecEnv {
    #[new]
    #[pyo3(signature = (options, num_envs, threads=None))]
    fn new(py: Python<'_>, options: Options, num_envs: usize, threads: Option<usize>) -> PyResult<NativeVecEnv> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let shared = options.open(py)?;
        let envs = (0..num_envs).map(|i| Env::new(Arc::clone(&shared), i, num_envs)).collect();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.unwrap_or(0))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("cannot start the worker threads: {e}")))?;
        Ok(NativeVecEnv { envs, pool })
    }

    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    fn frame_shape(&self) -> (u32, u32) {
        let c = &self.envs[0].shared().world.camera;
        (c.height_px, c.width_px)
    }

    fn scenario_json(&self) -> PyResult<String> {
        serde_json::to_string(self.envs[0].scenario()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Resets the environments in `which` (all when None), environment i with `seeds[i]` if
    /// given (a seed restarts its turn of flights).
    #[pyo3(signature = (which=None, seeds=None))]
    fn reset(&mut self, py: Python<'_>, which: Option<Vec<usize>>, seeds: Option<Vec<Option<u64>>>) -> PyResult<()> {
        let n = self.envs.len();
        let which = which.unwrap_or_else(|| (0..n).collect());
        if let Some(i) = which.iter().find(|&&i| i >= n) {
            return Err(PyValueError::new_err(format!("environment {i} of {n}")));
        }
        if seeds.as_ref().is_some_and(|s| s.len() != n) {
            return Err(PyValueError::new_err(format!("{} seeds for {n} environments", seeds.map_or(0, |s| s.len()))));
        }
        let (envs, pool) = (&mut self.envs, &self.pool);
        py.detach(|| {
            pool.install(|| {
                envs.par_iter_mut()
                    .enumerate()
                    .filter(|(i, _)| which.contains(i))
                    .map(|(i, env)| env.reset(seeds.as_ref().and_then(|s| s[i]), None))
                    .collect::<Result<Vec<()>, EnvError>>()
            })
        })
        .map(|_| ())
        .map_err(error)
    }

    /// One step of the vector: resets the environments in `restart` (their flights ended the
    /// step before), steps those in `which` with their rows of `actions`, and returns what
    /// they all see, batched, from one parallel pass with the GIL released: (per environment
    /// of `which` (reward, terminated, truncated); the frames, N x K x height x width x 3
    /// bytes; the end frames, N x height x width x 3 bytes; the rest, numbers as native-endian
    /// f64 or i64 bytes). An environment with no flight in progress has zero bytes and
    /// `active` false.
    #[allow(clippy::type_complexity)]
    fn advance<'py>(
        &mut self,
        py: Python<'py>,
        kind: &str,
        restart: Vec<usize>,
        which: Vec<usize>,
        actions: Vec<Vec<f64>>,
    ) -> PyResult<(Vec<(f64, bool, bool)>, Bound<'py, PyByteArray>, Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let n = self.envs.len();
        if which.len() != actions.len() || which.iter().chain(&restart).any(|&i| i >= n) {
            return Err(PyValueError::new_err(format!(
                "{} actions for environments {which:?} (restarting {restart:?}) of {n}",
                actions.len()
            )));
        }
        let mut answers: Vec<Option<Answer>> = vec![None; n];
        for (&i, action) in which.iter().zip(&actions) {
            answers[i] = Some(answer(kind, action)?);
        }
        let frame = frame_bytes(self.envs[0].shared());
        let k = self.envs[0].scenario().history_frames;
        let mut outcomes: Vec<Result<Option<EnvStep>, EnvError>> = Vec::new();
        let (envs, pool) = (&mut self.envs, &self.pool);
        let frames = filled_bytearray(py, n * k * frame, |out| {
            pool.install(|| {
                outcomes = out
                    .par_chunks_mut(k * frame)
                    .zip(envs.par_iter_mut())
                    .zip(answers.par_iter())
                    .enumerate()
                    .map(|(i, ((slot, env), answer))| {
                        let outcome = if restart.contains(&i) {
                            env.reset(None, None).map(|()| None)
                        } else {
                            answer.map(|a| env.step(a)).transpose()
                        };
                        match env.observation() {
                            Some(observation) => {
                                write_frames(&observation, slot, frame);
                            }
                            None => slot.fill(0),
                        }
                        outcome
                    })
                    .collect();
            })
        })?;
        let stepped: Vec<Option<EnvStep>> = outcomes.into_iter().collect::<Result<_, _>>().map_err(error)?;
        let results =
            which.iter().filter_map(|&i| stepped[i].as_ref().map(|s| (s.reward, s.terminated, s.truncated))).collect();
        let (envs, pool) = (&self.envs, &self.pool);
        let ends = filled_bytearray(py, n * frame, |out| {
            pool.install(|| {
                out.par_chunks_mut(frame).zip(envs.par_iter()).for_each(|(slot, env)| match env.flight() {
                    Some((_, briefing, _)) => slot.copy_from_slice(briefing.end_frame.as_raw()),
                    None => slot.fill(0),
                })
            })
        })?;
        Ok((results, frames, ends, small_parts(py, &self.envs, k)?))
    }

    /// Environment i's candidate set: as [`candidate_set`].
    #[allow(clippy::type_complexity)]
    fn candidates<'py>(
        &self,
        py: Python<'py>,
        i: usize,
    ) -> PyResult<Option<(Bound<'py, PyByteArray>, Vec<[f64; 2]>, Vec<f64>)>> {
        candidate_set(py, self.env_at(i)?)
    }

    fn briefing_json(&self, i: usize) -> PyResult<String> {
        briefing_json(self.env_at(i)?)
    }

    fn end_frame<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyByteArray>> {
        end_frame(py, self.env_at(i)?)
    }

    fn record_json(&self, i: usize) -> PyResult<Option<String>> {
        record_json(self.env_at(i)?)
    }
}

impl NativeVecEnv {
    fn env_at(&self, i: usize) -> PyResult<&Env> {
        self.envs.get(i).ok_or_else(|| PyValueError::new_err(format!("environment {i} of {}", self.envs.len())))
    }
}

/// Everything but the pixels of what the environments see, and the metrics' ingredients of
/// their `info`, one flat array per key (numbers as native-endian f64 or i64 bytes), with
/// `active` false for an environment with no flight in progress.
fn small_parts<'py>(py: Python<'py>, envs: &[Env], k: usize) -> PyResult<Bound<'py, PyDict>> {
    let n = envs.len();
    let mut active = Vec::with_capacity(n);
    let (mut step, mut count) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut steps, mut positions, mut headings) =
        (Vec::with_capacity(n * k), Vec::with_capacity(n * k * 2), Vec::with_capacity(n * k));
    let (mut flight_id, mut trial, mut set, mut effect) =
        (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut position, mut position_dr, mut distance, mut altitude) =
        (Vec::with_capacity(2 * n), Vec::with_capacity(2 * n), Vec::with_capacity(n), Vec::with_capacity(n));
    for env in envs {
        let Some((flight, _, spec)) = env.flight() else {
            active.push(false);
            step.push(0i64);
            count.push(0i64);
            steps.extend(std::iter::repeat_n(-1i64, k));
            positions.extend(std::iter::repeat_n(0.0, 2 * k));
            headings.extend(std::iter::repeat_n(0.0, k));
            flight_id.push(0i64);
            trial.push(0i64);
            set.push(String::new());
            effect.push(None);
            position.extend([f64::NAN; 2]);
            position_dr.extend([f64::NAN; 2]);
            distance.push(f64::NAN);
            altitude.push(f64::NAN);
            continue;
        };
        let observation = flight.observation();
        let seen = &observation.frames[observation.frames.len().saturating_sub(k)..];
        let pad = k - seen.len();
        active.push(true);
        step.push(i64::from(observation.step));
        count.push(seen.len() as i64);
        steps.extend(std::iter::repeat_n(-1i64, pad));
        positions.extend(std::iter::repeat_n(0.0, 2 * pad));
        headings.extend(std::iter::repeat_n(0.0, pad));
        for f in seen {
            steps.push(f.step as i64);
            positions.extend(point(f.position_dr));
            headings.push(f.heading_deg);
        }
        flight_id.push(i64::from(spec.flight_id));
        trial.push(i64::from(spec.trial));
        set.push(env.scenario().sets[spec.set_index].name.clone());
        let record = flight.record();
        effect.push(record.effect.clone());
        let p = flight.position();
        position.extend(point(p));
        position_dr.extend(point(flight.position_dr()));
        distance.push(((p.x_m - record.end[0]).powi(2) + (p.y_m - record.end[1]).powi(2)).sqrt());
        altitude.push(record.altitudes_m.last().copied().unwrap_or(f64::NAN));
    }
    let d = PyDict::new(py);
    d.set_item("active", active)?;
    d.set_item("step", i64s(py, &step))?;
    d.set_item("frame_count", i64s(py, &count))?;
    d.set_item("frame_steps", i64s(py, &steps))?;
    d.set_item("positions_dr", f64s(py, &positions))?;
    d.set_item("headings_deg", f64s(py, &headings))?;
    d.set_item("flight_id", i64s(py, &flight_id))?;
    d.set_item("trial", i64s(py, &trial))?;
    d.set_item("set", set)?;
    d.set_item("effect", effect)?;
    d.set_item("position", f64s(py, &position))?;
    d.set_item("position_dr_abs", f64s(py, &position_dr))?;
    d.set_item("distance_to_end_m", f64s(py, &distance))?;
    d.set_item("altitude_m", f64s(py, &altitude))?;
    Ok(d)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEnv>()?;
    m.add_class::<NativeVecEnv>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
