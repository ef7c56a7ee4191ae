//! Worker threads for a vector's steps that wait for the next step spinning, not asleep.
//!
//! A vector's step is a short fork and join (a few hundred microseconds per environment) that
//! comes back every step, with Python's bit of work in between. A pool whose workers fall
//! asleep between steps (rayon's) pays a wake-up at the fork and another at the join, tens of
//! microseconds each on a virtual machine: a tenth of a step. Here the caller and the workers
//! meet on atomics: a worker spins for the next batch for a while before it sleeps (so
//! Python's time between steps finds it awake), and the caller spins at the join.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a worker spins for the next batch before it sleeps: longer than Python's work
/// between two steps, short enough that a caller busy elsewhere (training a network) loses
/// little of a core to it. With more threads than cores nobody spins: a spinning thread would
/// take the core of one that has work.
const SPIN: Duration = Duration::from_micros(500);

/// The caller's batch, its lifetime erased: valid from the generation it was posted with
/// until every worker has reported it done ([`Crew::run`] waits for that).
#[derive(Clone, Copy)]
struct Job(*const (dyn Fn() + Sync));

// SAFETY: the pointee is `Sync`, and `Crew::run` keeps it alive until no worker uses it.
unsafe impl Send for Job {}

struct Shared {
    /// Bumped once per batch; a worker runs each generation's batch once.
    generation: AtomicU64,
    job: Mutex<Option<Job>>,
    /// Workers that have not finished the current batch.
    busy: AtomicUsize,
    /// A worker's batch panicked.
    panicked: AtomicBool,
    stop: AtomicBool,
    /// Workers asleep (or about to be): the caller wakes them only when there are some.
    sleepers: AtomicUsize,
    bell: Condvar,
    bell_lock: Mutex<()>,
    spin: Duration,
}

/// `count` worker threads beside the caller's.
pub struct Crew {
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
}

impl Crew {
    pub fn new(count: usize) -> std::io::Result<Crew> {
        let shared = Arc::new(Shared {
            generation: AtomicU64::new(0),
            job: Mutex::new(None),
            busy: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            sleepers: AtomicUsize::new(0),
            bell: Condvar::new(),
            bell_lock: Mutex::new(()),
            spin: if count < std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get) {
                SPIN
            } else {
                Duration::ZERO
            },
        });
        let mut crew = Crew { shared, handles: Vec::with_capacity(count) };
        for i in 0..count {
            let shared = Arc::clone(&crew.shared);
            let handle = std::thread::Builder::new().name(format!("uavnav-env-{i}")).spawn(move || work(&shared))?;
            crew.handles.push(handle);
        }
        Ok(crew)
    }

    /// Threads a batch runs on, the caller's included.
    pub fn threads(&self) -> usize {
        self.handles.len() + 1
    }

    /// Runs `batch` on the caller's thread and on every worker at once, and returns when all
    /// of them have returned from it. A panic in any of them is raised here, after all have
    /// returned.
    pub fn run(&self, batch: &(dyn Fn() + Sync)) {
        let s = &*self.shared;
        // SAFETY: only the lifetime is erased; the pointer is cleared below, after the wait
        // for every worker, before `batch` can go out of scope (a panic included).
        let job = Job(unsafe { std::mem::transmute::<*const (dyn Fn() + Sync + '_), *const (dyn Fn() + Sync)>(batch) });
        *s.job.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(job);
        s.busy.store(self.handles.len(), Ordering::SeqCst);
        s.generation.fetch_add(1, Ordering::SeqCst);
        if s.sleepers.load(Ordering::SeqCst) > 0 {
            let _guard = s.bell_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            s.bell.notify_all();
        }
        let mine = catch_unwind(AssertUnwindSafe(batch));
        let started = Instant::now();
        while s.busy.load(Ordering::Acquire) > 0 {
            if started.elapsed() < s.spin {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        *s.job.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = None;
        if let Err(panic) = mine {
            resume_unwind(panic);
        }
        if s.panicked.swap(false, Ordering::SeqCst) {
            panic!("a worker thread of the vector env panicked");
        }
    }
}

fn work(s: &Shared) {
    let mut seen = 0;
    loop {
        // Wait for the next generation: spin, then sleep until the caller rings.
        let started = Instant::now();
        while s.generation.load(Ordering::Acquire) == seen && !s.stop.load(Ordering::Relaxed) {
            if started.elapsed() < s.spin {
                std::hint::spin_loop();
                continue;
            }
            let mut guard = s.bell_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            s.sleepers.fetch_add(1, Ordering::SeqCst);
            while s.generation.load(Ordering::SeqCst) == seen && !s.stop.load(Ordering::SeqCst) {
                guard = s.bell.wait(guard).unwrap_or_else(std::sync::PoisonError::into_inner);
            }
            s.sleepers.fetch_sub(1, Ordering::SeqCst);
        }
        if s.stop.load(Ordering::SeqCst) {
            return;
        }
        seen = s.generation.load(Ordering::Acquire);
        let job = *s.job.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(Job(batch)) = job {
            // SAFETY: the caller posted `batch` for this generation and waits for `busy` to
            // reach 0 before it clears it or lets it go out of scope.
            if catch_unwind(AssertUnwindSafe(|| unsafe { (*batch)() })).is_err() {
                s.panicked.store(true, Ordering::SeqCst);
            }
        }
        s.busy.fetch_sub(1, Ordering::Release);
    }
}

impl Drop for Crew {
    fn drop(&mut self) {
        let s = &*self.shared;
        s.stop.store(true, Ordering::SeqCst);
        {
            let _guard = s.bell_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            s.bell.notify_all();
        }
        for handle in self.handles.drain(..) {
            let _ = handle.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_thread_runs_each_batch_once_and_the_caller_waits_for_all() {
        let crew = Crew::new(3).unwrap();
        for round in 0..2000u64 {
            let runs = AtomicUsize::new(0);
            let sum = AtomicU64::new(0);
            crew.run(&|| {
                runs.fetch_add(1, Ordering::SeqCst);
                sum.fetch_add(round, Ordering::SeqCst);
            });
            assert_eq!(runs.load(Ordering::SeqCst), 4, "round {round}");
            assert_eq!(sum.load(Ordering::SeqCst), 4 * round);
            if round % 500 == 0 {
                // Long enough for the workers to fall asleep: the next batch wakes them.
                std::thread::sleep(SPIN * 4);
            }
        }
    }

    #[test]
    fn a_panicking_batch_is_raised_in_the_caller_and_the_crew_goes_on() {
        let crew = Crew::new(1).unwrap();
        let caller = std::thread::current().id();
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            crew.run(&|| {
                if std::thread::current().id() != caller {
                    panic!("a worker's batch fails");
                }
            })
        }));
        assert!(outcome.is_err());
        let runs = AtomicUsize::new(0);
        crew.run(&|| {
            runs.fetch_add(1, Ordering::SeqCst);
        });
        assert_eq!(runs.load(Ordering::SeqCst), 2);
    }
}
