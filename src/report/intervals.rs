//! How far to trust a rate: 95 % intervals from a seeded bootstrap that resamples whole test
//! routes, paired differences between two runs of the same flights, and the spread of a rate
//! over repeats.
//!
//! Flights of one route succeed or fail together far more than flights of different routes
//! (the same terrain, the same end point), so the unit of resampling is the route: each of
//! [`RESAMPLES`] draws takes as many routes as the set has, with replacement, all flights of
//! each, and computes the rate over the flights drawn. The interval is the 2.5 % and 97.5 %
//! quantile of those rates (percentile bootstrap). A paired difference resamples routes the
//! same way over the per-flight differences of two runs that flew the same flights; its
//! two-sided p-value is twice the share of draws on the far side of zero, and the report
//! adjusts the p-values of all its comparisons together (Holm) before calling any significant.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::metrics::quantile;
use crate::seeding::{stream, Purpose};

/// Bootstrap draws per interval.
pub const RESAMPLES: usize = 2000;
/// Coverage of the intervals.
pub const CONFIDENCE: f64 = 0.95;
/// The level at which a (Holm-adjusted) p-value is called significant.
pub const ALPHA: f64 = 0.05;

/// A two-sided interval of a rate or difference (0-1, like the rate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

/// One route's flights: how many, and per quantity the sum of the flights' values.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteSums {
    pub flights: f64,
    pub sums: Vec<f64>,
}

/// Groups per-flight values by route (sorted by route id, so draws do not depend on the
/// order of the flights). Every item gives its route and one value per quantity.
pub fn by_route<'a>(items: impl Iterator<Item = (i32, &'a [f64])>) -> Vec<RouteSums> {
    let mut groups: std::collections::BTreeMap<i32, RouteSums> = std::collections::BTreeMap::new();
    for (route, values) in items {
        let group = groups.entry(route).or_insert_with(|| RouteSums { flights: 0.0, sums: vec![0.0; values.len()] });
        group.flights += 1.0;
        for (sum, value) in group.sums.iter_mut().zip(values) {
            *sum += value;
        }
    }
    groups.into_values().collect()
}

/// The bootstrap distribution of each quantity's mean over flights: `draws[q][b]`. Empty
/// input gives empty distributions.
pub fn resample(routes: &[RouteSums], quantities: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut draws = vec![Vec::with_capacity(RESAMPLES); quantities];
    if routes.is_empty() {
        return draws;
    }
    let mut rng = stream(seed, Purpose::Bootstrap, 0);
    let mut sums = vec![0.0; quantities];
    for _ in 0..RESAMPLES {
        let mut flights = 0.0;
        sums.iter_mut().for_each(|s| *s = 0.0);
        for _ in 0..routes.len() {
            let route = &routes[rng.random_range(0..routes.len())];
            flights += route.flights;
            for (sum, value) in sums.iter_mut().zip(&route.sums) {
                *sum += value;
            }
        }
        for (draw, sum) in draws.iter_mut().zip(&sums) {
            draw.push(sum / flights);
        }
    }
    draws
}

/// The percentile interval of a bootstrap distribution; `None` when it is empty.
pub fn percentile_interval(draws: &[f64]) -> Option<Interval> {
    let tail = (1.0 - CONFIDENCE) / 2.0;
    Some(Interval { lo: quantile(draws, tail)?, hi: quantile(draws, 1.0 - tail)? })
}

/// The interval of a rate that every flight of the set shares (all 0 or all 1), where the
/// bootstrap has nothing to resample: the exact (Clopper-Pearson) bound with the routes as the
/// independent trials, e.g. 0 % over 20 routes gives [0, 16.8 %].
pub fn unanimous_interval(routes: usize, rate: f64) -> Interval {
    let tail = (1.0 - CONFIDENCE) / 2.0;
    let bound = tail.powf(1.0 / routes.max(1) as f64);
    if rate >= 1.0 {
        Interval { lo: bound, hi: 1.0 }
    } else {
        Interval { lo: 0.0, hi: 1.0 - bound }
    }
}

/// The interval of a rate: the bootstrap's, or the exact bound when every flight agrees.
pub fn rate_interval(draws: &[f64], routes: usize, rate: f64) -> Option<Interval> {
    let ci = percentile_interval(draws)?;
    Some(if rate <= 0.0 || rate >= 1.0 { unanimous_interval(routes, rate) } else { ci })
}

/// Two-sided bootstrap p-value of "the difference is zero": twice the share of draws at or
/// beyond zero on the side away from the estimate, at most 1.
pub fn p_value(draws: &[f64]) -> f64 {
    if draws.is_empty() {
        return 1.0;
    }
    let n = draws.len() as f64;
    let at_or_below = draws.iter().filter(|d| **d <= 0.0).count() as f64 / n;
    let at_or_above = draws.iter().filter(|d| **d >= 0.0).count() as f64 / n;
    (2.0 * at_or_below.min(at_or_above)).min(1.0)
}

/// Holm's step-down adjustment of a family of p-values (same order as given).
pub fn holm(p: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..p.len()).collect();
    order.sort_by(|a, b| p[*a].total_cmp(&p[*b]).then(a.cmp(b)));
    let mut adjusted = vec![0.0; p.len()];
    let mut running: f64 = 0.0;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((p.len() - rank) as f64 * p[i]).min(1.0));
        adjusted[i] = running;
    }
    adjusted
}

/// Spread of a rate over repeats of the same flights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub min: f64,
    pub max: f64,
    /// Sample standard deviation (0 for a single repeat).
    pub sd: f64,
}

impl Spread {
    /// `None` without values.
    pub fn of(values: &[f64]) -> Option<Spread> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var =
            if values.len() > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
        Some(Spread {
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            sd: var.sqrt(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn routes(outcomes: &[(i32, f64)]) -> Vec<RouteSums> {
        let values: Vec<[f64; 1]> = outcomes.iter().map(|o| [o.1]).collect();
        by_route(outcomes.iter().zip(&values).map(|(o, v)| (o.0, v.as_slice())))
    }

    #[test]
    fn route_sums_group_and_sort() {
        let r = routes(&[(7, 1.0), (2, 0.0), (7, 1.0), (2, 1.0), (7, 0.0)]);
        assert_eq!(r, vec![RouteSums { flights: 2.0, sums: vec![1.0] }, RouteSums { flights: 3.0, sums: vec![2.0] }]);
    }

    #[test]
    fn interval_brackets_the_rate_and_widens_when_routes_fail_together() {
        // 40 flights, half succeed. Independent: alternate per route (10 routes x 4 flights, 2
        // successes each). Clustered: 5 routes all succeed, 5 all fail.
        let mixed: Vec<(i32, f64)> = (0..40).map(|i| (i / 4, (i % 2) as f64)).collect();
        let clustered: Vec<(i32, f64)> = (0..40).map(|i| (i / 4, if i / 4 < 5 { 1.0 } else { 0.0 })).collect();
        let a = percentile_interval(&resample(&routes(&mixed), 1, 3)[0]).unwrap();
        let b = percentile_interval(&resample(&routes(&clustered), 1, 3)[0]).unwrap();
        // Every route has the same rate: no route-to-route variation at all.
        assert_eq!((a.lo, a.hi), (0.5, 0.5));
        assert!(b.lo < 0.3 && b.hi > 0.7, "{b:?}");
        // All or nothing.
        // All or nothing: the bootstrap collapses, the exact bound over routes does not.
        let all: Vec<(i32, f64)> = (0..12).map(|i| (i % 3, 1.0)).collect();
        let draws = &resample(&routes(&all), 1, 3)[0];
        assert_eq!(percentile_interval(draws), Some(Interval { lo: 1.0, hi: 1.0 }));
        let ci = rate_interval(draws, 3, 1.0).unwrap();
        assert!((ci.lo - 0.025f64.powf(1.0 / 3.0)).abs() < 1e-12 && ci.hi == 1.0, "{ci:?}");
        let none = rate_interval(draws, 20, 0.0).unwrap();
        assert!(none.lo == 0.0 && (none.hi - 0.168).abs() < 1e-3, "{none:?}");
        assert_eq!(percentile_interval(&resample(&[], 1, 3)[0]), None);
    }

    #[test]
    fn draws_are_seeded() {
        let data: Vec<(i32, f64)> = (0..30).map(|i| (i % 6, ((i * 7) % 3 == 0) as u8 as f64)).collect();
        let r = routes(&data);
        assert_eq!(resample(&r, 1, 11), resample(&r, 1, 11));
        assert_ne!(resample(&r, 1, 11), resample(&r, 1, 12));
    }

    #[test]
    fn p_values_and_holm() {
        assert_eq!(p_value(&[0.1, 0.2, 0.3]), 0.0);
        assert_eq!(p_value(&[0.0, 0.0]), 1.0);
        assert!((p_value(&[-0.1, 0.1, 0.2, 0.3]) - 0.5).abs() < 1e-12);
        let adjusted = holm(&[0.01, 0.04, 0.03]);
        assert!((adjusted[0] - 0.03).abs() < 1e-12);
        assert!((adjusted[2] - 0.06).abs() < 1e-12);
        assert!((adjusted[1] - 0.06).abs() < 1e-12);
    }

    #[test]
    fn spread() {
        let s = Spread::of(&[0.2, 0.4, 0.3]).unwrap();
        assert_eq!((s.min, s.max), (0.2, 0.4));
        assert!((s.sd - 0.1).abs() < 1e-12);
        assert_eq!(Spread::of(&[0.5]).unwrap().sd, 0.0);
        assert!(Spread::of(&[]).is_none());
    }
}
