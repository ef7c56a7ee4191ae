//! Position classes: seeded k-means (k-means++ start, Lloyd iterations) over frame positions
//! in map metres. The paper clustered (lat, lon) degrees; metres make clusters round on the
//! ground whatever the latitude.

use rand::Rng;
use rayon::prelude::*;

use super::DatasetError;
use crate::geo::MapPoint;
use crate::seeding::{stream, Purpose};

const MAX_ITERATIONS: usize = 100;
const CHUNK: usize = 4096;

/// Class centroids; class `i` is centroid `i`.
#[derive(Debug, Clone, PartialEq)]
pub struct Classes {
    pub centroids: Vec<MapPoint>,
}

impl Classes {
    pub fn len(&self) -> usize {
        self.centroids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centroids.is_empty()
    }

    /// The class whose centroid is nearest (lowest index on ties).
    pub fn nearest(&self, p: MapPoint) -> usize {
        nearest(&self.centroids, p).0
    }
}

fn squared(a: MapPoint, b: MapPoint) -> f64 {
    let (dx, dy) = (a.x_m - b.x_m, a.y_m - b.y_m);
    dx * dx + dy * dy
}

fn nearest(centroids: &[MapPoint], p: MapPoint) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (i, c) in centroids.iter().enumerate() {
        let d = squared(*c, p);
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

/// Clusters `points` into `k` classes. Deterministic for a seed at any thread count: the
/// assignment step runs in parallel, every sum in a fixed order.
///
/// # Errors
/// Fewer distinct points than classes.
pub fn kmeans(points: &[MapPoint], k: usize, seed: u64) -> Result<Classes, DatasetError> {
    let fail = |reason: &str| DatasetError::Classes { points: points.len(), classes: k, reason: reason.to_string() };
    if points.len() < k {
        return Err(fail("fewer frames than classes"));
    }
    let mut rng = stream(seed, Purpose::Classes, 0);
    // k-means++: each new centre drawn with probability proportional to squared distance.
    let mut centroids = vec![points[rng.random_range(0..points.len())]];
    let mut d2: Vec<f64> = points.iter().map(|p| squared(*p, centroids[0])).collect();
    while centroids.len() < k {
        let total: f64 = d2.iter().sum();
        if total <= 0.0 {
            return Err(fail("fewer distinct positions than classes"));
        }
        let mut target = rng.random_range(0.0..total);
        let mut chosen = points.len() - 1;
        for (i, d) in d2.iter().enumerate() {
            if target < *d {
                chosen = i;
                break;
            }
            target -= d;
        }
        let c = points[chosen];
        centroids.push(c);
        d2.par_iter_mut().zip(points.par_iter()).for_each(|(d, p)| *d = d.min(squared(*p, c)));
    }

    let mut assignment = vec![usize::MAX; points.len()];
    for _ in 0..MAX_ITERATIONS {
        let next: Vec<(usize, f64)> = points.par_iter().with_min_len(CHUNK).map(|p| nearest(&centroids, *p)).collect();
        let changed = next.iter().zip(&assignment).filter(|((a, _), b)| a != *b).count();
        for (slot, (a, _)) in assignment.iter_mut().zip(&next) {
            *slot = *a;
        }
        let mut sums = vec![(0.0f64, 0.0f64, 0usize); k];
        for (p, a) in points.iter().zip(&assignment) {
            sums[*a].0 += p.x_m;
            sums[*a].1 += p.y_m;
            sums[*a].2 += 1;
        }
        for (i, (sx, sy, n)) in sums.iter().enumerate() {
            if *n > 0 {
                centroids[i] = MapPoint::new(sx / *n as f64, sy / *n as f64);
            } else {
                // An empty class takes the point farthest from its own centre.
                let far = next
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1 .1.total_cmp(&b.1 .1).then(b.0.cmp(&a.0)))
                    .map(|(j, _)| j)
                    .unwrap_or(0);
                centroids[i] = points[far];
            }
        }
        if changed == 0 {
            break;
        }
    }
    Ok(Classes { centroids })
}

/// The classes table: each centroid with its lat/lon and how many frames it holds.
pub(crate) fn class_records(
    classes: &Classes,
    lat_lons: &[crate::geo::LatLon],
    frame_counts: &[i64],
) -> Vec<super::ClassRecord> {
    classes
        .centroids
        .iter()
        .zip(lat_lons)
        .enumerate()
        .map(|(i, (c, ll))| super::ClassRecord {
            class_id: i as i32,
            centroid: *c,
            lat_lon: *ll,
            frame_count: frame_counts.get(i).copied().unwrap_or(0),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_separated_blobs_and_is_reproducible() {
        let mut points = Vec::new();
        for (cx, cy) in [(0.0, 0.0), (1000.0, 0.0), (0.0, 1000.0)] {
            for i in 0..50 {
                let a = i as f64 * 0.7;
                points.push(MapPoint::new(cx + 10.0 * a.cos(), cy + 10.0 * a.sin()));
            }
        }
        let classes = kmeans(&points, 3, 11).unwrap();
        assert_eq!(classes, kmeans(&points, 3, 11).unwrap());
        let mut labels: Vec<usize> = (0..3).map(|b| classes.nearest(points[b * 50])).collect();
        labels.sort();
        assert_eq!(labels, vec![0, 1, 2]);
        for c in &classes.centroids {
            let near_blob = [(0.0, 0.0), (1000.0, 0.0), (0.0, 1000.0)]
                .iter()
                .any(|(x, y)| c.distance_to(MapPoint::new(*x, *y)) < 5.0);
            assert!(near_blob, "{c:?}");
        }
    }

    #[test]
    fn too_few_points_is_an_error() {
        let points = vec![MapPoint::new(0.0, 0.0); 5];
        assert!(kmeans(&points, 10, 0).is_err());
        assert!(kmeans(&points, 3, 0).is_err(), "identical points cannot make 3 classes");
    }
}
