//! Shared by the benchmark examples: the median wall time of a closure.

use std::time::Instant;

/// Median milliseconds of `runs` calls of `f`, after two warm-up calls.
pub fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            1e3 * t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}
