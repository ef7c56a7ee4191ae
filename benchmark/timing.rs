//! Shared by the benchmark examples: the median wall time of a closure, alone or alternated
//! with another.

#![allow(dead_code)]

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
    let (mut ta, mut tb): (Vec<f64>, Vec<f64>) = (0..runs).map(|_| (time(&mut a), time(&mut b))).unzip();
    ta.sort_by(f64::total_cmp);
    tb.sort_by(f64::total_cmp);
    (ta[runs / 2], tb[runs / 2])
}
