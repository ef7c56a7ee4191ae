//! `uavnav._native`: the simulator's environments for Python. [`NativeVecEnv`] steps N
//! environments (one, for the single Gymnasium env) over one shared world, on Rust threads
//! with the GIL released. The Gymnasium classes, spaces and the `Policy` base class are Python
//! (`uavnav/`); this module only moves flights and writes what they see into arrays it made
//! once, which Python reads through NumPy views. A vector's step allocates no Python object
//! but its return value. The single env's observations must be its caller's to keep, sharing
//! no memory with any other (Gymnasium's checker tests it): each step writes its K views and
//! end frame whole into arrays no view is left of, taken in turns from a few it keeps
//! ([`Layout::lasting`], [`NativeVecEnv::renew`]), so the memory written is warm in the cache
//! and never a new allocation's.
//!
//! The views of a flight are a sliding window over a longer strip of frame slots per
//! environment ([`Layout::window`] slots): each step writes only the newest view into the slot
//! after the last one and the observation's `frames` is the strip from one slot later. Only
//! when the window reaches the strip's end are its views copied back to the front, once every
//! `window - K` steps, so a step copies about one view per environment instead of K.

mod crew;

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyMemoryView};

use uavnav::adapter::process::briefing_message;
use uavnav::adapter::{Answer, SeenFrame, Track};
use uavnav::augment::Drawn;
use uavnav::camera::View;
use uavnav::dataset::Split;
use uavnav::geo::MapPoint;
use uavnav::sim::env::{Begun, Env, EnvError, EnvOptions, EnvShared, EnvStep};
use uavnav::sim::flight::ImageDraws;

use crew::Crew;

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

/// The arrays shared with Python, in this order; their element types and shapes per
/// environment are in [`Layout::bytes`] and `uavnav/env.py`.
const FIELDS: [&str; 23] = [
    "frames",
    "end_frame",
    "candidates",
    "candidate_positions",
    "candidate_headings_deg",
    "frame_mask",
    "frame_steps",
    "positions_dr",
    "headings_deg",
    "step",
    "start",
    "end",
    "flight_id",
    "trial",
    "position",
    "position_dr_abs",
    "distance_to_end_m",
    "altitude_m",
    "active",
    "reward",
    "terminated",
    "truncated",
    "action",
];
const FRAMES: usize = 0;
const END_FRAME: usize = 1;
const CANDIDATES: usize = 2;
const CANDIDATE_POSITIONS: usize = 3;
const CANDIDATE_HEADINGS: usize = 4;
const FRAME_MASK: usize = 5;
const FRAME_STEPS: usize = 6;
const POSITIONS_DR: usize = 7;
const HEADINGS: usize = 8;
const STEP: usize = 9;
const START: usize = 10;
const END: usize = 11;
const FLIGHT_ID: usize = 12;
const TRIAL: usize = 13;
const POSITION: usize = 14;
const POSITION_DR_ABS: usize = 15;
const DISTANCE: usize = 16;
const ALTITUDE: usize = 17;
const ACTIVE: usize = 18;
const REWARD: usize = 19;
const TERMINATED: usize = 20;
const TRUNCATED: usize = 21;
const ACTION: usize = 22;

/// The sizes of the shared arrays.
#[derive(Debug, Clone, Copy)]
struct Layout {
    /// Views per observation (the scenario's `history_frames`).
    k: usize,
    /// Frame slots per environment, of which the observation is K consecutive ones.
    window: usize,
    /// The single env's rule: what Python was shown is never written again. The window is
    /// then K slots; every reset and step first takes a `frames` and an `end_frame` that no
    /// view is left of ([`NativeVecEnv::renew`]) and writes them whole, and a flight that
    /// ended writes nothing (Python copies its last observation).
    lasting: bool,
    /// Bytes of one frame (height x width x 3).
    frame: usize,
    /// Candidate images per step (0 without candidates).
    candidates: usize,
    /// Numbers per action: 1 (a heading) or 2 (a position).
    action: usize,
}

impl Layout {
    /// Bytes of `field` per environment.
    fn bytes(&self, field: usize) -> usize {
        let Layout { k, window, frame, candidates, action, .. } = *self;
        match field {
            FRAMES => window * frame,
            END_FRAME => frame,
            CANDIDATES => candidates * frame,
            CANDIDATE_POSITIONS => candidates * 16,
            CANDIDATE_HEADINGS => candidates * 8,
            FRAME_MASK => k,
            FRAME_STEPS | HEADINGS => k * 8,
            POSITIONS_DR => k * 16,
            START | END | POSITION | POSITION_DR_ABS => 16,
            ACTIVE | TERMINATED | TRUNCATED => 1,
            ACTION => action * 8,
            _ => 8,
        }
    }
}

/// One environment's part of every shared array, indexed by the field constants.
type Row<'a> = Vec<&'a mut [u8]>;

/// Splits the shared arrays into one [`Row`] per environment.
fn rows<'a>(buffers: Vec<&'a mut [u8]>, layout: &Layout, n: usize) -> Vec<Row<'a>> {
    let mut rows: Vec<Row<'a>> = (0..n).map(|_| Vec::with_capacity(FIELDS.len())).collect();
    for (field, buffer) in buffers.into_iter().enumerate() {
        let size = layout.bytes(field);
        if size == 0 {
            rows.iter_mut().for_each(|row| row.push(&mut []));
        } else {
            rows.iter_mut().zip(buffer.chunks_exact_mut(size)).for_each(|(row, part)| row.push(part));
        }
    }
    rows
}

fn put_f64(out: &mut [u8], index: usize, value: f64) {
    out[index * 8..index * 8 + 8].copy_from_slice(&value.to_ne_bytes());
}

fn put_i64(out: &mut [u8], index: usize, value: i64) {
    out[index * 8..index * 8 + 8].copy_from_slice(&value.to_ne_bytes());
}

fn put_point(out: &mut [u8], index: usize, p: MapPoint) {
    put_f64(out, 2 * index, p.x_m);
    put_f64(out, 2 * index + 1, p.y_m);
}

fn get_f64(bytes: &[u8], index: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[index * 8..index * 8 + 8]);
    f64::from_ne_bytes(b)
}

/// Writes `seen` (at most K views, oldest first) into `out` (K frames): zeros in the slots
/// before a young flight's first view, then the views.
fn write_views(seen: &[SeenFrame], out: &mut [u8], frame: usize) {
    let pad = out.len() / frame - seen.len();
    out[..pad * frame].fill(0);
    for (slot, view) in out[pad * frame..].chunks_exact_mut(frame).zip(seen) {
        slot.copy_from_slice(view.image.as_raw());
    }
}

/// Writes what `env` sees now into its row, the frames into the window starting at `slot`:
/// all K of them when `whole` (a new flight, or a window moved back to the front), else only
/// the newest (the others are in place from the step before). `fresh` also writes what is
/// fixed for a flight (the end frame, the start and end).
fn write_row(env: &Env, row: &mut Row<'_>, layout: &Layout, slot: usize, whole: bool, fresh: bool) {
    let Layout { k, frame, .. } = *layout;
    let (Some((flight, briefing, spec)), Some(observation)) = (env.flight(), env.observation()) else {
        return;
    };
    let seen = &observation.frames[observation.frames.len().saturating_sub(k)..];
    let pad = k - seen.len();
    let strip = &mut row[FRAMES][slot * frame..(slot + k) * frame];
    if whole {
        write_views(seen, strip, frame);
    } else if let Some(newest) = seen.last() {
        strip[(k - 1) * frame..].copy_from_slice(newest.image.as_raw());
    }
    for j in 0..k {
        let view = j.checked_sub(pad).map(|s| &seen[s]);
        row[FRAME_MASK][j] = u8::from(view.is_some());
        put_i64(row[FRAME_STEPS], j, view.map_or(-1, |v| i64::from(v.step)));
        put_point(row[POSITIONS_DR], j, view.map_or(MapPoint::new(0.0, 0.0), |v| v.position_dr));
        put_f64(row[HEADINGS], j, view.map_or(0.0, |v| v.heading_deg));
    }
    put_i64(row[STEP], 0, i64::from(observation.step));
    if layout.candidates > 0 {
        let set = observation.candidates.map_or(&[][..], |s| &s.candidates[..]);
        for c in 0..layout.candidates {
            let out = &mut row[CANDIDATES][c * frame..(c + 1) * frame];
            match set.get(c) {
                Some(candidate) => {
                    out.copy_from_slice(candidate.image.as_raw());
                    put_point(row[CANDIDATE_POSITIONS], c, candidate.position);
                    put_f64(row[CANDIDATE_HEADINGS], c, candidate.heading_deg);
                }
                None => {
                    out.fill(0);
                    put_point(row[CANDIDATE_POSITIONS], c, MapPoint::new(0.0, 0.0));
                    put_f64(row[CANDIDATE_HEADINGS], c, 0.0);
                }
            }
        }
    }
    if fresh || layout.lasting {
        row[END_FRAME].copy_from_slice(briefing.end_frame.as_raw());
    }
    if fresh {
        let (start, end) = briefing
            .coordinates
            .as_ref()
            .map_or((MapPoint::new(0.0, 0.0), MapPoint::new(0.0, 0.0)), |c| (c.start, c.end));
        put_point(row[START], 0, start);
        put_point(row[END], 0, end);
        put_i64(row[FLIGHT_ID], 0, i64::from(spec.flight_id));
        put_i64(row[TRIAL], 0, i64::from(spec.trial));
    }
    let record = flight.record();
    let p = flight.position();
    put_point(row[POSITION], 0, p);
    put_point(row[POSITION_DR_ABS], 0, flight.position_dr());
    put_f64(row[DISTANCE], 0, ((p.x_m - record.end[0]).powi(2) + (p.y_m - record.end[1]).powi(2)).sqrt());
    put_f64(row[ALTITUDE], 0, record.altitudes_m.last().copied().unwrap_or(f64::NAN));
    row[ACTIVE][0] = 1;
}

/// The frames an environment's flight is no longer rendering: its row repeats its last
/// observation, whose K views move from the window at `from` to the one at `to` (a lasting
/// env writes nothing: the single env copies its last observation itself).
fn repeat_row(row: &mut Row<'_>, layout: &Layout, from: usize, to: usize) {
    let (k, frame) = (layout.k, layout.frame);
    if !layout.lasting {
        row[FRAMES].copy_within(from * frame..(from + k) * frame, to * frame);
    }
    row[ACTIVE][0] = 0;
}

/// The queue's flight at position `next` (the queue starts again after its last), and moves
/// `next` on.
fn take_next(queue: &[u32], next: &mut usize) -> u32 {
    let flight_id = queue[*next % queue.len()];
    *next += 1;
    flight_id
}

/// What happens to one environment in a step.
#[derive(Debug, Clone, Copy)]
enum Move {
    /// Its flight ended the step before: start this flight (Gymnasium's next-step autoreset).
    Restart(u32),
    Step(Answer),
}

/// Moves one environment and writes its row; returns whether its flight ended.
fn advance_one(
    env: &mut Env,
    row: &mut Row<'_>,
    layout: &Layout,
    to: usize,
    from: usize,
    action: Move,
    ahead: bool,
) -> Result<bool, EnvError> {
    match action {
        Move::Restart(flight_id) => {
            env.reset(None, Some(flight_id))?;
            if ahead {
                env.draw_ahead()?;
            }
            write_row(env, row, layout, to, true, true);
            put_f64(row[REWARD], 0, 0.0);
            row[TERMINATED][0] = 0;
            row[TRUNCATED][0] = 0;
            Ok(false)
        }
        Move::Step(answer) => {
            let s = env.step(answer)?;
            Ok(write_step(env, row, layout, to, from, &s))
        }
    }
}

/// Writes a step's outcome and what the environment sees after it into its row; returns
/// whether its flight ended.
fn write_step(env: &Env, row: &mut Row<'_>, layout: &Layout, to: usize, from: usize, s: &EnvStep) -> bool {
    put_f64(row[REWARD], 0, s.reward);
    row[TERMINATED][0] = u8::from(s.terminated);
    row[TRUNCATED][0] = u8::from(s.truncated);
    let ended = s.terminated || s.truncated;
    if ended {
        repeat_row(row, layout, from, to);
    } else {
        write_row(env, row, layout, to, to != from + 1, false);
    }
    ended
}

/// A piece of the parallel part of a vector's step ([`step_in_pieces`]).
enum Piece<'v, 'a, 'r, 's> {
    /// An environment's whole move on one thread ([`advance_one`]): a restart (its flight
    /// ended at the last step), or a step when views are not split.
    Whole { env: &'a mut Env, row: &'a mut Row<'r>, done: &'a mut bool, action: Move, cost: &'a mut u64 },
    /// An environment moves: its flight ends, or its view is prepared for its bands.
    Begin { viewing: &'v Viewing<'a, 'r, 's>, answer: Answer },
    /// Rows `first..` of an environment's view, `len` bytes at `out`, once its move is made;
    /// the thread that renders the view's last band ends the environment's step.
    Band { viewing: &'v Viewing<'a, 'r, 's>, first: usize, out: Band, estimate: u64 },
    /// The image draws of an environment's view after this one, from the stream it lent.
    Draw { draws: &'a mut ImageDraws, made: &'a mut Option<Drawn>, cost: &'a mut u64 },
}

/// A band of a frame being rendered: `len` bytes at `at`, which no other band overlaps.
struct Band {
    at: *mut u8,
    len: usize,
}

// SAFETY: a band is written by the one thread that takes its piece (see `Viewing`).
unsafe impl Send for Band {}

/// An environment's step in pieces: its move, the bands of its view, and its end, which
/// waits for all of them.
struct Viewing<'a, 'r, 's> {
    /// Set once by the move: the view to render, or `None` (the flight ended at the move, the
    /// move failed, or the view left the map). Bands wait for it.
    view: OnceLock<Option<View<'s>>>,
    /// Bands not rendered yet. The thread that renders the last ends the step; the counter's
    /// acquire-release order makes every band's writes visible to it.
    bands_left: AtomicUsize,
    step: Mutex<Option<Stepping<'a, 'r>>>,
    /// What rendering took, all bands.
    render_cost: &'a AtomicU64,
}

/// What an environment's step needs of it: the environment, its row, its frame.
struct Stepping<'a, 'r> {
    env: &'a mut Env,
    row: &'a mut Row<'r>,
    done: &'a mut bool,
    /// The frame its bands are rendered into.
    frame: Vec<u8>,
    /// Where the frame came from, and where the next step's is made ready.
    spare: &'a mut Vec<u8>,
    cost: &'a mut u64,
}

/// Sets a view to `None` if it was not set when dropped (a move that failed or panicked), so
/// that no band waits for it forever.
struct Release<'x, 's>(&'x OnceLock<Option<View<'s>>>);

impl Drop for Release<'_, '_> {
    fn drop(&mut self) {
        let _ = self.0.set(None);
    }
}

impl Piece<'_, '_, '_, '_> {
    /// The order pieces are handed out in: restarts (a new flight's end frame, first view and
    /// draws) and moves first, then the longest, by what the same piece took at the last step.
    /// Every move is handed out before any band, so a band waits only for a move under way.
    fn rank(&self) -> (bool, std::cmp::Reverse<u64>) {
        match self {
            Piece::Whole { action: Move::Restart(_), .. } | Piece::Begin { .. } => (false, std::cmp::Reverse(0)),
            Piece::Whole { cost, .. } => (true, std::cmp::Reverse(**cost)),
            Piece::Band { estimate, .. } => (true, std::cmp::Reverse(*estimate)),
            Piece::Draw { cost, .. } => (true, std::cmp::Reverse(**cost)),
        }
    }
}

/// What each environment's step took, for the order its pieces are handed out in at the next.
struct Costs {
    /// Its view's render, all bands.
    render: Vec<AtomicU64>,
    /// Its draws made ahead.
    draw: Vec<u64>,
    /// Its step's end.
    end: Vec<u64>,
}

fn nanos(since: Instant) -> u64 {
    since.elapsed().as_nanos().try_into().unwrap_or(u64::MAX)
}

/// Bands a view is rendered in, for `views` views on `threads` threads. With at least four
/// environments per thread, one: each environment's step is then one piece, on one thread,
/// whose caches keep its view from the render to the row (splitting views there cost 14 %
/// against `bench` at 8 environments on 2 threads, 2 % unsplit). With fewer, about eight
/// bands per thread, at most 8 per view: with 2 environments on 2 threads the threads were
/// 88 % busy inside a step of whole ones.
fn bands_per_view(views: usize, threads: usize) -> usize {
    if views >= 4 * threads {
        1
    } else {
        (8 * threads).div_ceil(views.max(1)).clamp(2, 8)
    }
}

/// One step of every environment on the crew's threads, each environment's step the same as
/// [`advance_one`]'s, in pieces handed out longest first: the restarts, the steps, and the
/// draws of the views after these (lent by the environments whose next draws were made
/// ahead). With few environments ([`bands_per_view`]), a step is its move (after which the
/// flight ends or has a view to render) and its view in bands, and the thread that renders a
/// view's last band ends that environment's step (its image effect, its history, its row).
///
/// A step is then many small pieces instead of one or two per environment, so the threads
/// finish it together even with few environments, whose steps cost different times (another
/// effect, altitude or heading).
#[allow(clippy::too_many_arguments)]
fn step_in_pieces(
    crew: &Crew,
    envs: &mut [Env],
    mut rows: Vec<Row<'_>>,
    done: &mut [bool],
    moves: Vec<Move>,
    costs: &mut Costs,
    spares: &mut [Vec<u8>],
    layout: &Layout,
    (to, from): (usize, usize),
) -> Result<(), EnvError> {
    let n = envs.len();
    let Some(shared) = envs.first().map(|e| Arc::clone(e.shared())) else { return Ok(()) };
    let (renderer, camera) = (shared.world.view_renderer(), &shared.world.camera);
    let (width, height, len) = (camera.width_px, camera.height_px, camera.buffer_len());
    let mut lent: Vec<Option<ImageDraws>> = envs
        .iter_mut()
        .zip(&moves)
        .map(|(env, action)| if matches!(action, Move::Step(_)) { env.lend_draws() } else { None })
        .collect();
    let mut made: Vec<Option<Drawn>> = (0..n).map(|_| None).collect();
    // By the vector's size, not by how many move this step, so that a restart does not
    // change how the others are stepped.
    let bands = bands_per_view(n, crew.threads());
    let band_rows = (height as usize).div_ceil(bands).max(1);
    let band_bytes = band_rows * width as usize * 3;
    let mut others: Vec<Piece<'_, '_, '_, '_>> = Vec::new();
    let mut viewings: Vec<(Viewing<'_, '_, '_>, Answer, *mut u8)> = Vec::with_capacity(n);
    for ((((env, row), done), action), ((draws, made), ((cost, end_cost), (render_cost, spare)))) in
        envs.iter_mut().zip(rows.iter_mut()).zip(done.iter_mut()).zip(&moves).zip(
            lent.iter_mut()
                .zip(made.iter_mut())
                .zip(costs.draw.iter_mut().zip(costs.end.iter_mut()).zip(costs.render.iter().zip(spares.iter_mut()))),
        )
    {
        if let Some(draws) = draws.as_mut() {
            others.push(Piece::Draw { draws, made, cost });
        }
        let answer = match *action {
            Move::Step(answer) if bands > 1 => answer,
            action => {
                others.push(Piece::Whole { env, row, done, action, cost: end_cost });
                continue;
            }
        };
        let mut frame = std::mem::take(spare);
        if frame.len() != len {
            frame = vec![0u8; len];
        }
        // The bands write through this pointer; the Vec itself moves into `step`, its buffer
        // stays where it is.
        let at = frame.as_mut_ptr();
        let step = Stepping { env, row, done, frame, spare, cost: end_cost };
        let viewing = Viewing {
            view: OnceLock::new(),
            bands_left: AtomicUsize::new(len.div_ceil(band_bytes)),
            step: Mutex::new(Some(step)),
            render_cost,
        };
        viewings.push((viewing, answer, at));
    }
    let mut pieces: Vec<Piece<'_, '_, '_, '_>> = others;
    for (viewing, answer, at) in &viewings {
        pieces.push(Piece::Begin { viewing, answer: *answer });
        let estimate = viewing.render_cost.swap(0, Ordering::Relaxed) / bands as u64;
        for b in 0..len.div_ceil(band_bytes) {
            let offset = b * band_bytes;
            // SAFETY: the bands are disjoint parts of the frame's `len` bytes.
            let out = Band { at: unsafe { at.add(offset) }, len: band_bytes.min(len - offset) };
            pieces.push(Piece::Band { viewing, first: b * band_rows, out, estimate });
        }
    }
    pieces.sort_by_key(Piece::rank);
    let outcome = run_all(Some(crew), pieces, |piece| {
        let started = Instant::now();
        match piece {
            Piece::Whole { env, row, done, action, cost } => {
                *done = advance_one(env, row, layout, to, from, action, true)?;
                *cost = nanos(started);
            }
            Piece::Begin { viewing, answer } => {
                let release = Release(&viewing.view);
                let mut guard = viewing.step.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                let Some(step) = guard.as_mut() else { return Ok(()) };
                let view = match step.env.step_begin(answer) {
                    Err(e) => {
                        // The vector stops; no band's end is to run.
                        guard.take();
                        return Err(e);
                    }
                    Ok(Begun::View(pose)) => renderer.prepare(camera, &pose).ok(),
                    Ok(Begun::Ended(s)) => {
                        // Over at its move: nothing to render, and this is its step's end.
                        if let Some(step) = guard.take() {
                            *step.done = write_step(step.env, step.row, layout, to, from, &s);
                            *step.spare = step.frame;
                        }
                        None
                    }
                };
                drop(guard);
                let _ = release.0.set(view);
            }
            Piece::Band { viewing, first, out, .. } => {
                // Moves are handed out before bands, so this one is under way or made.
                let view = loop {
                    match viewing.view.get() {
                        Some(view) => break view,
                        None => std::hint::spin_loop(),
                    }
                };
                if let Some(view) = view {
                    // SAFETY: the band is `out.len` bytes of a frame no other piece writes
                    // there, and the frame is not read or freed before its last band is done.
                    view.rows(first, unsafe { std::slice::from_raw_parts_mut(out.at, out.len) });
                    viewing.render_cost.fetch_add(nanos(started), Ordering::Relaxed);
                }
                if viewing.bands_left.fetch_sub(1, Ordering::AcqRel) == 1 {
                    // The step's end, on the thread that rendered its last band.
                    let taken = viewing.step.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take();
                    let Some(Stepping { env, row, done, frame, spare, cost }) = taken else { return Ok(()) };
                    let started = Instant::now();
                    // No view to render: the move left the map.
                    let frame = viewing.view.get().is_some_and(Option::is_some).then_some(frame);
                    let s = env.step_end(frame.and_then(|f| image::RgbImage::from_raw(width, height, f)))?;
                    *done = write_step(env, row, layout, to, from, &s);
                    // The next step's frame, made here rather than on the thread that hands
                    // out the pieces.
                    *spare = vec![0u8; len];
                    *cost = nanos(started);
                }
            }
            Piece::Draw { draws, made, cost } => {
                // A failed draw is made again, inline, by the step that needs it, which then
                // fails the flight as bench's does.
                *made = draws.draw().ok();
                *cost = nanos(started);
            }
        }
        Ok(())
    });
    drop(viewings);
    for ((env, draws), made) in envs.iter_mut().zip(lent.iter_mut()).zip(made.iter_mut()) {
        if let Some(draws) = draws.take() {
            env.return_draws(draws, made.take());
        }
    }
    outcome
}

/// Runs `work` on every item on the caller's thread and the crew's workers at once, each
/// taking the next item no one has taken, in order. A thread that finishes early takes over
/// what is left instead of waiting, and the caller works too. Returns the first error; no item
/// is started after it.
fn run_all<T: Send>(
    crew: Option<&Crew>,
    items: Vec<T>,
    work: impl Fn(T) -> Result<(), EnvError> + Sync,
) -> Result<(), EnvError> {
    let Some(crew) = crew else { return items.into_iter().try_for_each(work) };
    let slots: Vec<Mutex<Option<T>>> = items.into_iter().map(|item| Mutex::new(Some(item))).collect();
    let next = AtomicUsize::new(0);
    let failed: Mutex<Option<EnvError>> = Mutex::new(None);
    let drain = || {
        while let Some(slot) = slots.get(next.fetch_add(1, Ordering::Relaxed)) {
            // Each slot is taken once (the counter hands it to one thread), so the lock is
            // never contended; a poisoned one (a panic, which the crew re-raises) is skipped.
            let Some(item) = slot.lock().ok().and_then(|mut s| s.take()) else { continue };
            if let Err(e) = work(item) {
                if let Ok(mut first) = failed.lock() {
                    first.get_or_insert(e);
                }
                next.store(slots.len(), Ordering::Relaxed);
                break;
            }
        }
    };
    crew.run(&drain);
    match failed.into_inner() {
        Ok(Some(e)) => Err(e),
        Ok(None) => Ok(()),
        Err(_) => Err(EnvError::Options("a worker thread failed".into())),
    }
}

/// A shared array and a view of it held as long as it is: a bytearray with a view cannot be
/// resized, so the slices written with the GIL released stay where they are.
struct Pinned {
    buffer: Py<PyByteArray>,
    _pin: Py<PyMemoryView>,
}

impl Pinned {
    fn new(py: Python<'_>, len: usize) -> PyResult<Pinned> {
        let buffer = PyByteArray::new_with(py, len, |b| {
            b.fill(0);
            Ok(())
        })?;
        let pin = PyMemoryView::from(buffer.as_any())?.unbind();
        Ok(Pinned { buffer: buffer.unbind(), _pin: pin })
    }

    /// Whether anything but this and its pin holds the bytearray (a NumPy view, say).
    fn seen(&self, py: Python<'_>) -> bool {
        // SAFETY: the object is alive (this holds it) and the GIL is held.
        let count = unsafe { pyo3::ffi::Py_REFCNT(self.buffer.bind(py).as_ptr()) };
        count > 2
    }
}

/// Spare arrays kept per field by a lasting env: in a loop that keeps nothing, the one the
/// last observation holds and the one written next take turns; more cover a caller who keeps
/// a few (a replay buffer keeps its own, and those go to it).
const SPARES: usize = 3;

/// N environments over one world, stepped together with the GIL released, each writing its
/// observation into its row of the shared arrays. The scenario's flights are one queue: at a
/// reset environment i takes the i-th next one, and an environment whose flight ended takes the
/// next one on the following step (by environment index when several do), so the vector flies
/// them in order, each once, then again from the first. Which environment flies a flight
/// changes nothing in it.
#[pyclass(module = "uavnav._native")]
struct NativeVecEnv {
    envs: Vec<Env>,
    /// The workers besides the caller's thread (threads - 1); absent for one thread or one
    /// environment, where the steps run on the caller's thread alone.
    crew: Option<Crew>,
    layout: Layout,
    /// "heading" or "position".
    kind: &'static str,
    buffers: Vec<Pinned>,
    /// Arrays (`frames`, `end_frame`) a lasting env took turns with, for reuse once no view
    /// of them is left; at most [`SPARES`] per field.
    spares: Vec<(usize, Pinned)>,
    /// The first slot of the current observation's window.
    slot: usize,
    /// Environments whose flight ended at the last step (all before the first reset).
    done: Vec<bool>,
    /// `bench`'s flight ids in order (the queue), and the position of the next one to fly.
    queue: Vec<u32>,
    next: usize,
    /// What each environment's last step took, part by part: the order the parts of the next
    /// are handed out in.
    costs: Costs,
    /// Each environment's frame for its next view, made at the end of its last step.
    frames: Vec<Vec<u8>>,
    started: bool,
}

impl NativeVecEnv {
    /// Makes `field`'s array one that nothing but this env holds, so that writing it changes
    /// no view Python was given: the one in use if no view of it is left, else a spare with
    /// none left, else a new one. Its old contents are not carried over: what is written next
    /// (a whole window, an end frame) is all a view of it will show.
    fn renew(&mut self, py: Python<'_>, field: usize) -> PyResult<()> {
        if !self.buffers[field].seen(py) {
            return Ok(());
        }
        let free = self.spares.iter().position(|(f, spare)| *f == field && !spare.seen(py));
        let unseen = match free {
            Some(i) => self.spares.remove(i).1,
            None => Pinned::new(py, self.buffers[field].buffer.bind(py).len())?,
        };
        let old = std::mem::replace(&mut self.buffers[field], unseen);
        if self.spares.iter().filter(|(f, _)| *f == field).count() >= SPARES {
            // Every spare is still seen (none was free): the oldest goes to its views alone.
            let oldest = self.spares.iter().position(|(f, _)| *f == field).unwrap_or(0);
            self.spares.remove(oldest);
        }
        self.spares.push((field, old));
        Ok(())
    }
}

#[pymethods]
impl NativeVecEnv {
    #[new]
    /// With `lasting`, the frames and end frames Python is shown are never written again
    /// ([`Layout::lasting`]): what a single Gymnasium `Env` returns. Python then reads them
    /// through [`NativeVecEnv::strips`] after every reset and step, not through views made once.
    #[pyo3(signature = (options, num_envs, action, threads=None, lasting=false))]
    fn new(
        py: Python<'_>,
        options: Options,
        num_envs: usize,
        action: &str,
        threads: Option<usize>,
        lasting: bool,
    ) -> PyResult<NativeVecEnv> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        if lasting && num_envs != 1 {
            // An env whose flight ends leaves its window unwritten; only one env repeats its
            // own last observation (a vector's views hold until the next step anyway).
            return Err(PyValueError::new_err("lasting views are for a single env (num_envs 1)"));
        }
        let (kind, numbers) = match action {
            "heading" => ("heading", 1),
            "position" => ("position", 2),
            other => {
                return Err(PyValueError::new_err(format!(
                    "unknown action {other:?}: expected \"heading\" or \"position\""
                )))
            }
        };
        let candidates = options.candidates.unwrap_or(0);
        let shared = options.open(py)?;
        let camera = &shared.world.camera;
        let k = shared.scenario.history_frames;
        let layout = Layout {
            k,
            window: if lasting { k } else { 4 * k },
            lasting,
            frame: camera.width_px as usize * camera.height_px as usize * 3,
            candidates,
            action: numbers,
        };
        let queue: Vec<u32> = shared.flights().iter().map(|f| f.flight_id).collect();
        if queue.is_empty() {
            return Err(PyValueError::new_err("the scenario has no flights to fly"));
        }
        let envs: Vec<Env> = (0..num_envs).map(|_| Env::new(Arc::clone(&shared), 0, 1)).collect();
        let threads = threads.unwrap_or_else(rayon::current_num_threads);
        // More threads than environments would have nothing to do.
        let crew = if threads <= 1 || num_envs == 1 {
            None
        } else {
            Some(
                Crew::new(threads.min(num_envs) - 1)
                    .map_err(|e| PyRuntimeError::new_err(format!("cannot start the worker threads: {e}")))?,
            )
        };
        let buffers = (0..FIELDS.len())
            .map(|field| Pinned::new(py, layout.bytes(field) * num_envs))
            .collect::<PyResult<Vec<_>>>()?;
        Ok(NativeVecEnv {
            envs,
            crew,
            layout,
            kind,
            buffers,
            spares: Vec::new(),
            slot: 0,
            done: vec![true; num_envs],
            queue,
            next: 0,
            costs: Costs {
                render: (0..num_envs).map(|_| AtomicU64::new(0)).collect(),
                draw: vec![0; num_envs],
                end: vec![0; num_envs],
            },
            frames: vec![Vec::new(); num_envs],
            started: false,
        })
    }

    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Threads a step runs on.
    fn threads(&self) -> usize {
        self.crew.as_ref().map_or(1, Crew::threads)
    }

    /// (height, width) of a frame.
    fn frame_shape(&self) -> (u32, u32) {
        let c = &self.envs[0].shared().world.camera;
        (c.height_px, c.width_px)
    }

    /// Frame slots per environment in `frames` (the observation is `history_frames` of them
    /// from the offset `reset` and `advance` return).
    fn window(&self) -> usize {
        self.layout.window
    }

    fn scenario_json(&self) -> PyResult<String> {
        serde_json::to_string(self.envs[0].scenario()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// `bench`'s flight ids, in the order the environments take them.
    fn flight_ids(&self) -> Vec<u32> {
        self.queue.clone()
    }

    /// The shared arrays by name, as bytearrays (native-endian numbers; their shapes are
    /// `uavnav/env.py`'s). Python writes only `action`.
    fn buffers<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (name, pinned) in FIELDS.iter().zip(&self.buffers) {
            d.set_item(name, pinned.buffer.bind(py))?;
        }
        Ok(d)
    }

    /// Starts a flight in every environment, environment i with `seeds[i]` if given and
    /// flight `flights[i]` (a `bench` flight id) if given, else the queue's next; a seed starts
    /// the queue again from its first flight. Writes what they see, and returns the offset of
    /// the observation's window.
    #[pyo3(signature = (seeds=None, flights=None))]
    fn reset(
        &mut self,
        py: Python<'_>,
        seeds: Option<Vec<Option<u64>>>,
        flights: Option<Vec<Option<u32>>>,
    ) -> PyResult<usize> {
        let n = self.envs.len();
        for (what, len) in [("seeds", seeds.as_ref().map(Vec::len)), ("flights", flights.as_ref().map(Vec::len))] {
            if let Some(len) = len.filter(|&l| l != n) {
                return Err(PyValueError::new_err(format!("{len} {what} for {n} environments")));
            }
        }
        let layout = self.layout;
        let mut next = if seeds.as_ref().is_some_and(|s| s.iter().any(Option::is_some)) { 0 } else { self.next };
        let chosen: Vec<u32> = (0..n)
            .map(|i| flights.as_ref().and_then(|f| f[i]).unwrap_or_else(|| take_next(&self.queue, &mut next)))
            .collect();
        if layout.lasting {
            // Every environment writes its whole window and end frame from the front.
            self.renew(py, FRAMES)?;
            self.renew(py, END_FRAME)?;
        }
        let NativeVecEnv { envs, crew, buffers, done, .. } = self;
        // SAFETY: the buffers were made by this environment and are pinned by a view (see
        // `_pins`), so nothing resizes them; each is borrowed once here.
        let slices: Vec<&mut [u8]> = buffers.iter().map(|b| unsafe { b.buffer.bind(py).as_bytes_mut() }).collect();
        let run = || -> Result<(), EnvError> {
            let items: Vec<_> = envs.iter_mut().zip(rows(slices, &layout, n)).enumerate().collect();
            let ahead = crew.is_some();
            run_all(crew.as_ref(), items, |(i, (env, mut row))| {
                env.reset(seeds.as_ref().and_then(|s| s[i]), Some(chosen[i]))?;
                if ahead {
                    env.draw_ahead()?;
                }
                write_row(env, &mut row, &layout, 0, true, true);
                put_f64(row[REWARD], 0, 0.0);
                row[TERMINATED][0] = 0;
                row[TRUNCATED][0] = 0;
                Ok(())
            })
        };
        py.detach(run).map_err(error)?;
        done.iter_mut().for_each(|d| *d = false);
        self.next = next;
        self.slot = 0;
        self.started = true;
        Ok(0)
    }

    /// One step of every environment: one whose flight ended at the last step starts its next
    /// flight, the others move by their row of `action`. Returns the offset of the new
    /// observation's window and how many flights ended. A non-finite action is refused before
    /// any environment moves.
    fn advance(&mut self, py: Python<'_>) -> PyResult<(usize, usize)> {
        if !self.started {
            return Err(error(EnvError::NotStarted("")));
        }
        let n = self.envs.len();
        let layout = self.layout;
        let mut next = self.next;
        let moves: Vec<Move> = {
            let actions = self.buffers[ACTION].buffer.bind(py);
            // SAFETY: read with the GIL held; nothing else holds a Rust borrow of it.
            let bytes = unsafe { actions.as_bytes() };
            (0..n)
                .map(|i| {
                    if self.done[i] {
                        return Ok(Move::Restart(take_next(&self.queue, &mut next)));
                    }
                    let values: Vec<f64> = (0..layout.action).map(|j| get_f64(bytes, i * layout.action + j)).collect();
                    if values.iter().any(|v| !v.is_finite()) {
                        return Err(PyValueError::new_err(format!(
                            "invalid action for environment {i}: non-finite {} {values:?}",
                            self.kind
                        )));
                    }
                    Ok(Move::Step(match self.kind {
                        "heading" => Answer::Heading { heading_deg: values[0] },
                        _ => Answer::Position { position: MapPoint::new(values[0], values[1]) },
                    }))
                })
                .collect::<PyResult<_>>()?
        };
        let from = self.slot;
        let to = if from + layout.k < layout.window { from + 1 } else { 0 };
        if layout.lasting {
            // The window is K slots: every step writes it whole, and the end frame, into
            // arrays no view is left of.
            self.renew(py, FRAMES)?;
            self.renew(py, END_FRAME)?;
        }
        let NativeVecEnv { envs, crew, buffers, done, costs, frames: spares, .. } = self;
        // SAFETY: as in `reset`.
        let slices: Vec<&mut [u8]> = buffers.iter().map(|b| unsafe { b.buffer.bind(py).as_bytes_mut() }).collect();
        let run = || -> Result<(), EnvError> {
            let rows = rows(slices, &layout, n);
            match crew.as_ref() {
                Some(crew) => step_in_pieces(crew, envs, rows, done, moves, costs, spares, &layout, (to, from)),
                None => envs.iter_mut().zip(rows).zip(done.iter_mut().zip(moves)).try_for_each(
                    |((env, mut row), (done, action))| {
                        *done = advance_one(env, &mut row, &layout, to, from, action, false)?;
                        Ok(())
                    },
                ),
            }
        };
        let outcome = py.detach(run);
        if let Err(e) = outcome {
            // Some environments moved and others did not: the vector cannot go on.
            self.started = false;
            return Err(error(e));
        }
        self.slot = to;
        self.next = next;
        Ok((to, self.done.iter().filter(|&&d| d).count()))
    }

    /// The arrays a lasting env's observation is read from now: (`frames`, `end_frame`), laid
    /// out as in [`NativeVecEnv::buffers`]. They change at every reset and step.
    fn strips<'py>(&self, py: Python<'py>) -> (Bound<'py, PyByteArray>, Bound<'py, PyByteArray>) {
        (self.buffers[FRAMES].buffer.bind(py).clone(), self.buffers[END_FRAME].buffer.bind(py).clone())
    }

    /// Environment i's flight labels: (the trial set's name, the image effect's or None).
    fn labels(&self, i: usize) -> PyResult<(String, Option<String>)> {
        let env = self.env_at(i)?;
        let (flight, _, spec) = env.flight().ok_or_else(|| error(EnvError::NotStarted("")))?;
        Ok((env.scenario().sets[spec.set_index].name.clone(), flight.record().effect.clone()))
    }

    /// The briefing of environment i's flight as JSON (the `process` protocol's reset message
    /// without its `type` and `end_frame`).
    fn briefing_json(&self, i: usize) -> PyResult<String> {
        let (_, briefing, _) = self.env_at(i)?.flight().ok_or_else(|| error(EnvError::NotStarted("")))?;
        Ok(briefing_message(briefing).to_string())
    }

    /// The record of environment i's flight that just ended, as JSON (the `flights` entry of
    /// `bench`'s results.json), or None while a flight is in progress.
    fn record_json(&self, i: usize) -> PyResult<Option<String>> {
        self.env_at(i)?
            .finished()
            .map(|r| serde_json::to_string(r).map_err(|e| PyRuntimeError::new_err(e.to_string())))
            .transpose()
    }
}

impl NativeVecEnv {
    fn env_at(&self, i: usize) -> PyResult<&Env> {
        self.envs.get(i).ok_or_else(|| PyValueError::new_err(format!("environment {i} of {}", self.envs.len())))
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeVecEnv>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
