//! Per-frame labels of a route: class, next class along the route, the angle label and the
//! displacement to the next frame.
//!
//! The angle label is the unit vector (sin, cos) of the direction, counter-clockwise from
//! east, from a frame towards the centroid of the next class its route enters. Frames in the
//! route's last class have no next class: their next class is their own and their angle
//! points at the route's end point (the last frame itself uses its flown heading).

use super::classes::Classes;
use crate::geo::MapPoint;

/// Labels of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLabels {
    pub class_id: i32,
    pub next_class_id: i32,
    pub angle_deg: f64,
    pub angle_sin: f64,
    pub angle_cos: f64,
    pub dx_next_m: f64,
    pub dy_next_m: f64,
}

/// Labels every frame of one route, given its positions and flown headings in order.
pub fn label_route(positions: &[MapPoint], headings_deg: &[f64], end: MapPoint, classes: &Classes) -> Vec<FrameLabels> {
    let class_of: Vec<usize> = positions.iter().map(|p| classes.nearest(*p)).collect();
    // next[i]: the first class after frame i that differs from frame i's, if any.
    let mut next: Vec<Option<usize>> = vec![None; positions.len()];
    for i in (0..positions.len()).rev() {
        next[i] = match (class_of.get(i + 1), next.get(i + 1)) {
            (Some(&c), _) if c != class_of[i] => Some(c),
            (Some(_), Some(n)) => *n,
            _ => None,
        };
    }
    (0..positions.len())
        .map(|i| {
            let p = positions[i];
            let target = next[i].map_or(end, |c| classes.centroids[c]);
            let angle_deg = if p.distance_to(target) > 1e-6 { p.bearing_to_deg(target) } else { headings_deg[i] };
            let (dx_next_m, dy_next_m) = positions.get(i + 1).map_or((0.0, 0.0), |q| (q.x_m - p.x_m, q.y_m - p.y_m));
            let radians = angle_deg.to_radians();
            FrameLabels {
                class_id: class_of[i] as i32,
                next_class_id: next[i].unwrap_or(class_of[i]) as i32,
                angle_deg,
                angle_sin: radians.sin(),
                angle_cos: radians.cos(),
                dx_next_m,
                dy_next_m,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_points_at_the_next_class_then_the_end() {
        let classes = Classes { centroids: vec![MapPoint::new(0.0, 0.0), MapPoint::new(100.0, 100.0)] };
        let positions = vec![MapPoint::new(0.0, 0.0), MapPoint::new(10.0, 0.0), MapPoint::new(100.0, 90.0)];
        let labels = label_route(&positions, &[0.0, 0.0, 90.0], MapPoint::new(100.0, 130.0), &classes);
        assert_eq!(labels[0].class_id, 0);
        assert_eq!(labels[0].next_class_id, 1);
        assert!((labels[0].angle_deg - 45.0).abs() < 1e-9);
        assert!((labels[0].angle_sin - 45f64.to_radians().sin()).abs() < 1e-12);
        assert_eq!((labels[0].dx_next_m, labels[0].dy_next_m), (10.0, 0.0));
        // The last class has no next one: its own id, pointing at the end point (north).
        assert_eq!(labels[2].next_class_id, 1);
        assert!((labels[2].angle_deg - 90.0).abs() < 1e-9);
        assert_eq!((labels[2].dx_next_m, labels[2].dy_next_m), (0.0, 0.0));
        for l in &labels {
            assert!((l.angle_sin.hypot(l.angle_cos) - 1.0).abs() < 1e-12);
        }
    }
}
