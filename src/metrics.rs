//! Navigation metrics over flight records (pure functions): SR@25 and SR@50, MEPE, MRE, MRD,
//! inference latency (median and p95) and storage.
//!
//! Definitions, and where they differ from the paper's reference harness:
//! - SR@r: share of flights that came within `r` metres of the end point at some step.
//! - MEPE: mean distance to the end point at the closest approach, over flights that
//!   succeeded at 25 m.
//! - MRE: per flight, the mean distance of the flown positions from the ideal route polyline,
//!   taken up to the first position outside a 200 m corridor; averaged over flights. The
//!   reference harness compared latitudes after interpolating the route on longitude, which
//!   is only right for routes monotonic in longitude; this is the true point-to-polyline
//!   distance in metres.
//! - MRD: per flight, the along-route progress (arc length of the closest route point) reached
//!   before the first exit from the corridor; averaged over flights. The paper reports distance
//!   flown within the corridor, which rewards circling; progress along the route does not.

use serde::{Deserialize, Serialize};

use crate::geo::MapPoint;
use crate::route::Polyline;

/// Half-width of the corridor around the ideal route for MRE and MRD, metres.
pub const CORRIDOR_M: f64 = 200.0;

/// How a flight ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Termination {
    /// Within the arrival radius of the end point.
    Arrived,
    /// The step limit was reached.
    StepLimit,
    /// The view centre left the map.
    LeftMap,
    /// The policy failed (timeout, crash, malformed answer); the reason is kept.
    PolicyFailed { reason: String },
}

/// What the metrics need of one flight.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightTrack<'a> {
    /// True positions, from the (jittered) start to the last position flown.
    pub positions: &'a [MapPoint],
    pub end: MapPoint,
    pub ideal: &'a Polyline,
    /// Milliseconds the policy took at each step.
    pub latencies_ms: &'a [f64],
}

/// The metrics of a set of flights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub flights: usize,
    /// Share of flights within 25 m of the end at some step, 0-1.
    pub sr25: f64,
    /// Share of flights within 50 m of the end at some step, 0-1.
    pub sr50: f64,
    /// Mean closest-approach distance of the flights that succeeded at 25 m; `None` if none did.
    pub mepe_m: Option<f64>,
    /// Mean distance from the ideal route inside the corridor; `None` without flights.
    pub mre_m: Option<f64>,
    /// Mean along-route progress before leaving the corridor; `None` without flights.
    pub mrd_m: Option<f64>,
    pub latency_median_ms: Option<f64>,
    pub latency_p95_ms: Option<f64>,
    /// Data the policy needs beyond its weights (candidate images), megabytes.
    pub storage_mb: f64,
}

/// Closest approach of a track to a point, metres (infinite for an empty track).
pub fn closest_approach_m(positions: &[MapPoint], point: MapPoint) -> f64 {
    positions.iter().map(|p| p.distance_to(point)).fold(f64::INFINITY, f64::min)
}

/// Mean distance from the route and along-route progress, over the positions before the first
/// one outside the corridor: `(mre, mrd)`, or `None` for an empty track.
pub fn route_adherence(positions: &[MapPoint], ideal: &Polyline, corridor_m: f64) -> Option<(f64, f64)> {
    let mut sum = 0.0;
    let mut count = 0usize;
    let mut progress: f64 = 0.0;
    for p in positions {
        let (distance, along) = ideal.project(*p);
        if distance > corridor_m {
            break;
        }
        sum += distance;
        count += 1;
        progress = progress.max(along);
    }
    if positions.is_empty() {
        return None;
    }
    // A flight that leaves the corridor at once has no in-corridor distance to average: it
    // counts as far off as the corridor is wide, with no progress.
    Some(if count == 0 { (corridor_m, 0.0) } else { (sum / count as f64, progress) })
}

/// The `q`-quantile (0-1) of values by linear interpolation between order statistics.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return None;
    }
    sorted.sort_by(f64::total_cmp);
    let position = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    Some(sorted[lo] + (position - lo as f64) * (sorted[hi] - sorted[lo]))
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Metrics of a set of flights.
pub fn compute(flights: &[FlightTrack], storage_mb: f64) -> Metrics {
    let closest: Vec<f64> = flights.iter().map(|f| closest_approach_m(f.positions, f.end)).collect();
    let share = |radius: f64| {
        if flights.is_empty() {
            0.0
        } else {
            closest.iter().filter(|d| **d <= radius).count() as f64 / flights.len() as f64
        }
    };
    let adherence: Vec<(f64, f64)> =
        flights.iter().filter_map(|f| route_adherence(f.positions, f.ideal, CORRIDOR_M)).collect();
    let latencies: Vec<f64> = flights.iter().flat_map(|f| f.latencies_ms.iter().copied()).collect();
    Metrics {
        flights: flights.len(),
        sr25: share(25.0),
        sr50: share(50.0),
        mepe_m: mean(closest.iter().copied().filter(|d| *d <= 25.0)),
        mre_m: mean(adherence.iter().map(|a| a.0)),
        mrd_m: mean(adherence.iter().map(|a| a.1)),
        latency_median_ms: quantile(&latencies, 0.5),
        latency_p95_ms: quantile(&latencies, 0.95),
        storage_mb,
    }
}

/// DenseUAV's SDM@K constant in metres: its code weighs a result `d` degrees of latitude and
/// longitude from the truth by `exp(-5000 d)`; a degree of latitude being 111,320 m, that is
/// `exp(-d_m / SDM_SCALE_M)` with this scale. (It measured degrees of longitude alike, which at
/// its site, 30 degrees north, are 15 % shorter; here every metre counts the same.)
pub const SDM_SCALE_M: f64 = 111_320.0 / 5000.0;

/// The radii of the offline track's hits, metres: a prediction within one of them is a hit at it.
pub const HIT_RADII_M: [f64; 2] = [25.0, 50.0];

/// Whether any of the first `k` predictions lies within `radius_m` of `truth` (Recall@K's hit).
pub fn hit_at(predictions: &[MapPoint], truth: MapPoint, k: usize, radius_m: f64) -> bool {
    predictions.iter().take(k).any(|p| p.distance_to(truth) <= radius_m)
}

/// SDM@K of one query as DenseUAV defines it: the mean over the first `k` results of
/// `exp(-d_i / SDM_SCALE_M)`, result `i` (from 1) weighted by `1 - (i - 1) / k`. A model that
/// gives fewer than `k` results scores 0 for each missing one (it is infinitely far).
pub fn sdm_at(predictions: &[MapPoint], truth: MapPoint, k: usize) -> f64 {
    if k == 0 {
        return 0.0;
    }
    let mut score = 0.0;
    let mut weights = 0.0;
    for i in 0..k {
        let weight = 1.0 - i as f64 / k as f64;
        weights += weight;
        if let Some(p) = predictions.get(i) {
            score += weight * (-p.distance_to(truth) / SDM_SCALE_M).exp();
        }
    }
    score / weights
}

/// The absolute difference of two headings, degrees in [0, 180].
pub fn heading_error_deg(answer_deg: f64, target_deg: f64) -> f64 {
    let d = (answer_deg - target_deg).rem_euclid(360.0);
    d.min(360.0 - d)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1 km route due east.
    fn east() -> Polyline {
        Polyline::new(vec![MapPoint::new(0.0, 0.0), MapPoint::new(1000.0, 0.0)])
    }

    fn track(points: &[(f64, f64)]) -> Vec<MapPoint> {
        points.iter().map(|(x, y)| MapPoint::new(*x, *y)).collect()
    }

    #[test]
    fn success_rates_and_end_point_error() {
        let route = east();
        let end = MapPoint::new(1000.0, 0.0);
        // Arrives 10 m short; passes 40 m off the end; never gets closer than 300 m.
        let a = track(&[(0.0, 0.0), (500.0, 0.0), (990.0, 0.0)]);
        let b = track(&[(0.0, 0.0), (500.0, 20.0), (1000.0, 40.0), (1100.0, 40.0)]);
        let c = track(&[(0.0, 0.0), (300.0, 0.0), (700.0, 0.0)]);
        let flights: Vec<FlightTrack> =
            [&a, &b, &c].iter().map(|p| FlightTrack { positions: p, end, ideal: &route, latencies_ms: &[] }).collect();
        let m = compute(&flights, 0.0);
        assert_eq!(m.flights, 3);
        assert!((m.sr25 - 1.0 / 3.0).abs() < 1e-12);
        assert!((m.sr50 - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.mepe_m, Some(10.0));
    }

    #[test]
    fn route_error_and_progress_stop_at_the_first_corridor_exit() {
        let route = east();
        // 100 m off for two steps, then 300 m off (exit), then back on the route at 900 m:
        // what comes after the exit does not count.
        let p = track(&[(0.0, 100.0), (200.0, 100.0), (400.0, 300.0), (900.0, 0.0)]);
        let (mre, mrd) = route_adherence(&p, &route, CORRIDOR_M).unwrap();
        assert!((mre - 100.0).abs() < 1e-9);
        assert!((mrd - 200.0).abs() < 1e-9);
        // A route that is not monotonic in x: distances are to the polyline, not per column.
        let hook = Polyline::new(vec![
            MapPoint::new(0.0, 0.0),
            MapPoint::new(500.0, 0.0),
            MapPoint::new(500.0, 500.0),
            MapPoint::new(0.0, 500.0),
        ]);
        let along = track(&[(0.0, 0.0), (500.0, 250.0), (250.0, 510.0)]);
        let (mre, mrd) = route_adherence(&along, &hook, CORRIDOR_M).unwrap();
        assert!((mre - 10.0 / 3.0).abs() < 1e-9, "{mre}");
        assert!((mrd - 1250.0).abs() < 1e-9, "{mrd}");
        assert_eq!(route_adherence(&track(&[(0.0, 500.0)]), &route, CORRIDOR_M), Some((CORRIDOR_M, 0.0)));
        assert_eq!(route_adherence(&[], &route, CORRIDOR_M), None);
    }

    #[test]
    fn latency_quantiles() {
        let values: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&values, 0.5), Some(50.5));
        assert!((quantile(&values, 0.95).unwrap() - 95.05).abs() < 1e-9);
        assert_eq!(quantile(&[], 0.5), None);
        let route = east();
        let p = track(&[(0.0, 0.0)]);
        let lat = [2.0, 4.0, 9.0];
        let m = compute(
            &[FlightTrack { positions: &p, end: MapPoint::new(1000.0, 0.0), ideal: &route, latencies_ms: &lat }],
            12.5,
        );
        assert_eq!(m.latency_median_ms, Some(4.0));
        assert_eq!(m.storage_mb, 12.5);
        assert_eq!(m.mepe_m, None);
    }

    #[test]
    fn termination_serialises_with_its_reason() {
        let t = Termination::PolicyFailed { reason: "timeout after 5 s".into() };
        let json = serde_json::to_string(&t).unwrap();
        assert_eq!(json, r#"{"kind":"policy_failed","reason":"timeout after 5 s"}"#);
        assert_eq!(serde_json::from_str::<Termination>(&json).unwrap(), t);
    }

    #[test]
    fn offline_hits_sdm_and_heading_errors_are_as_defined() {
        let truth = MapPoint::new(0.0, 0.0);
        let predictions = [MapPoint::new(30.0, 0.0), MapPoint::new(0.0, 10.0), MapPoint::new(100.0, 0.0)];
        assert!(!hit_at(&predictions, truth, 1, 25.0) && hit_at(&predictions, truth, 1, 50.0));
        assert!(hit_at(&predictions, truth, 2, 25.0) && !hit_at(&[], truth, 5, 25.0));
        // One exact result: SDM@1 is 1; at 5 the missing four count as infinitely far.
        assert!((sdm_at(&[truth], truth, 1) - 1.0).abs() < 1e-12);
        assert!((sdm_at(&[truth], truth, 5) - 1.0 / 3.0).abs() < 1e-12, "weights 1, .8, .6, .4, .2");
        // DenseUAV's 5000 per degree: a result 0.001 degrees of latitude off weighs exp(-5).
        let off = MapPoint::new(0.0, 111.32);
        assert!((sdm_at(&[off], truth, 1) - (-5.0f64).exp()).abs() < 1e-9);
        let two = sdm_at(&[truth, off], truth, 2);
        assert!((two - (1.0 + 0.5 * (-5.0f64).exp()) / 1.5).abs() < 1e-12);
        assert_eq!(sdm_at(&predictions, truth, 0), 0.0);
        assert!((heading_error_deg(170.0, -170.0) - 20.0).abs() < 1e-12);
        assert!((heading_error_deg(10.0, 350.0) - 20.0).abs() < 1e-12);
        assert!((heading_error_deg(90.0, -90.0) - 180.0).abs() < 1e-12);
        assert_eq!(heading_error_deg(45.0, 45.0), 0.0);
    }
}
