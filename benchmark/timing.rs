//! Shared by the benchmark examples: the median wall time of a closure, alone or alternated
//! with another.

#![allow(dead_code)]

use std::time::Instant;

/// The median of `values` (the upper one of an even count).
pub fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[sorted.len() / 2]
}

/// Median milliseconds of `runs` calls of `f`, after two warm-up calls.
pub fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    let times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            1e3 * t.elapsed().as_secs_f64()
        })
        .collect();
    median(&times)
}

/// Medians of A and B timed in alternation, so that drifts of the machine hit both alike.
pub fn interleaved_ms(runs: usize, mut a: impl FnMut(), mut b: impl FnMut()) -> (f64, f64) {
    let time = |f: &mut dyn FnMut()| {
        let t = Instant::now();
        f();
        1e3 * t.elapsed().as_secs_f64()
    };
    for _ in 0..2 {
        a();
        b();
    }
    let (ta, tb): (Vec<f64>, Vec<f64>) = (0..runs).map(|_| (time(&mut a), time(&mut b))).unzip();
    (median(&ta), median(&tb))
}
