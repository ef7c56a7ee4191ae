//! Independent jobs (flights) spread over plain threads, each job's own parallel work kept on
//! the thread that runs it.
//!
//! A flight is a long chain of small parallel calls (the backbone's, tract's). Run as a rayon
//! job, a thread that waits inside one of them steals other pending jobs, so a flight stolen
//! that way is charged to the step that waits, and every call pays for the stealing. Here each
//! of the current pool's threads becomes a plain worker that takes the next job and runs it
//! inside a one-thread pool of its own, whose queue holds only that job's work.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Runs `work` on every item, on as many plain workers as the current rayon pool has threads
/// (at most one per item), each worker with a `state` of its own that it keeps from one item
/// to the next. `work` returning `None` stops the run: no worker takes another item. The
/// results come back in item order, so they do not depend on the thread count; with one
/// worker the items run on the calling thread, in the current pool.
///
/// # Errors
/// A worker's one-thread pool that cannot be built.
pub fn map_on_workers<T, S, R>(
    items: &[T],
    state: impl Fn() -> S + Sync,
    work: impl Fn(&mut S, &T) -> Option<R> + Sync,
) -> Result<Vec<R>, rayon::ThreadPoolBuildError>
where
    T: Sync,
    R: Send,
{
    let workers = rayon::current_num_threads().clamp(1, items.len().max(1));
    if workers == 1 {
        let mut own = state();
        return Ok(items.iter().map_while(|item| work(&mut own, item)).collect());
    }
    let (next, stop) = (AtomicUsize::new(0), AtomicBool::new(false));
    let worker = || -> Result<Vec<(usize, R)>, rayon::ThreadPoolBuildError> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
        Ok(pool.install(|| {
            let mut own = state();
            let mut done = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let index = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(index) else { break };
                match work(&mut own, item) {
                    Some(result) => done.push((index, result)),
                    None => stop.store(true, Ordering::Relaxed),
                }
            }
            done
        }))
    };
    let per_worker: Vec<Result<Vec<(usize, R)>, rayon::ThreadPoolBuildError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers).map(|_| scope.spawn(worker)).collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect()
    });
    let mut all = Vec::with_capacity(items.len());
    for done in per_worker {
        all.extend(done?);
    }
    all.sort_by_key(|(index, _)| *index);
    Ok(all.into_iter().map(|(_, result)| result).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
    }

    #[test]
    fn results_in_item_order_at_any_thread_count() {
        let items: Vec<u64> = (0..37).collect();
        let expected: Vec<u64> = items.iter().map(|x| x * x).collect();
        for threads in [1, 2, 3] {
            let squares = in_pool(threads, || map_on_workers(&items, || (), |(), x| Some(x * x)));
            assert_eq!(squares.unwrap(), expected);
        }
    }

    #[test]
    fn each_job_runs_in_a_pool_of_one_thread() {
        let items = [(); 6];
        let threads = in_pool(2, || map_on_workers(&items, || (), |(), ()| Some(rayon::current_num_threads())));
        assert_eq!(threads.unwrap(), vec![1; 6]);
    }

    #[test]
    fn none_stops_the_run() {
        let items: Vec<u32> = (0..1000).collect();
        for threads in [1, 2] {
            let done = in_pool(threads, || map_on_workers(&items, || (), |(), &x| (x != 10).then_some(x))).unwrap();
            // Items before the stop may still be taken by the other worker, never all of them.
            assert!(done.len() < items.len() && !done.contains(&10), "{threads} threads: {} done", done.len());
        }
    }
}
