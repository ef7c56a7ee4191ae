//! Built-in reference policies without vision: `oracle` (knows its true position: the upper
//! bound, and the proof that the loop can be flown) and `dead-reckoning` (believes the
//! commanded moves: the floor any vision method must beat).

use super::{steer_along, Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, Track};
use crate::geo::MapPoint;
use crate::route::Polyline;

/// Steers along the planned route from the true position.
#[derive(Debug, Default)]
pub struct Oracle;

impl Policy for Oracle {
    fn reset(&mut self, _briefing: &Briefing) -> Result<(), PolicyError> {
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let position =
            observation.truth.ok_or_else(|| PolicyError::Io("the oracle was given no true position".into()))?;
        Ok(Answer::Position { position })
    }
}

pub struct OracleFactory;

impl PolicyFactory for OracleFactory {
    fn name(&self) -> String {
        "oracle".into()
    }
    fn needs(&self) -> Needs {
        Needs { candidates: None, truth: true, ..Needs::default() }
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(Oracle))
    }
}

/// Half the side of the square searched around the end point, metres. Its four corners lie
/// within 25 m of every point of the +-25 m start-jitter square around the end, so a flight
/// whose only error is the start jitter passes within the arrival radius.
const SEARCH_HALF_SIDE_M: f64 = 15.0;

/// Flies the planned route by dead reckoning; once it believes it is at the end, it circles
/// a small square around it, so that the start jitter alone does not make it miss.
#[derive(Debug, Default)]
pub struct DeadReckoning {
    route: Option<(Polyline, MapPoint, f64)>,
    /// Index of the next search corner once searching.
    corner: Option<usize>,
    /// An intermediate point that makes the next corner exactly one step away.
    via: Option<MapPoint>,
}

impl DeadReckoning {
    fn corner_point(end: MapPoint, index: usize) -> MapPoint {
        let d = SEARCH_HALF_SIDE_M;
        let (dx, dy) = [(d, d), (-d, d), (-d, -d), (d, -d)][index % 4];
        MapPoint::new(end.x_m + dx, end.y_m + dy)
    }

    /// Heading from `from` towards `to` that lands on `to` in one or two steps when it is
    /// within two steps: returns the heading and whether `to` is reached by this step.
    fn hop(&mut self, from: MapPoint, to: MapPoint, step_m: f64) -> (f64, bool) {
        let d = from.distance_to(to);
        if (d - step_m).abs() < 1e-6 || d > 2.0 * step_m {
            return (from.bearing_to_deg(to), (d - step_m).abs() < 1e-6);
        }
        // Isosceles: two steps of `step_m` whose ends meet at `to`.
        let turn = (d / (2.0 * step_m)).clamp(-1.0, 1.0).acos().to_degrees();
        let heading = if d > 0.0 { from.bearing_to_deg(to) + turn } else { 90.0 };
        self.via = Some(from.offset(heading, step_m));
        (heading, false)
    }
}

impl Policy for DeadReckoning {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        let full = briefing.full()?;
        self.route = Some(((*full.route).clone(), full.end, briefing.step_m));
        self.corner = None;
        self.via = None;
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let Some((route, end, step_m)) = self.route.clone() else {
            return Err(PolicyError::Io("step before reset".into()));
        };
        let position = observation.current().map(|f| f.position_dr).unwrap_or(route.at(0.0).0);
        if self.corner.is_none() && position.distance_to(end) > step_m {
            return Ok(Answer::Heading { heading_deg: steer_along(&route, end, position, step_m) });
        }
        let corner = *self.corner.get_or_insert(0);
        let target = Self::corner_point(end, corner);
        if let Some(via) = self.via.take() {
            if via.distance_to(position) < 1e-6 {
                self.corner = Some(corner + 1);
                return Ok(Answer::Heading { heading_deg: position.bearing_to_deg(target) });
            }
        }
        let (heading_deg, reached) = self.hop(position, target, step_m);
        if reached {
            self.corner = Some(corner + 1);
        }
        Ok(Answer::Heading { heading_deg })
    }
}

pub struct DeadReckoningFactory;

impl PolicyFactory for DeadReckoningFactory {
    fn name(&self) -> String {
        "dead-reckoning".into()
    }
    fn needs(&self) -> Needs {
        // It flies the planned route: the full track.
        Needs { track: Track::Full, ..Needs::default() }
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(DeadReckoning::default()))
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use image::RgbImage;

    use super::*;
    use crate::adapter::{Coordinates, SeenFrame};
    use crate::camera::Camera;

    /// Flies `policy` kinematically (no rendering) from a start offset by `jitter` and returns
    /// the closest approach of the true track to the end.
    fn closest_approach(policy: &mut dyn Policy, jitter: (f64, f64)) -> f64 {
        let route =
            Polyline::new(vec![MapPoint::new(0.0, 0.0), MapPoint::new(900.0, 300.0), MapPoint::new(1500.0, 0.0)]);
        let end = MapPoint::new(1500.0, 0.0);
        let briefing = Briefing {
            flight_id: 0,
            seed: 0,
            route_id: 0,
            track: Track::Full,
            coordinates: Some(Coordinates {
                start: MapPoint::new(0.0, 0.0),
                end,
                route: Arc::new(route.clone()),
                crs: String::new(),
            }),
            end_frame: Arc::new(RgbImage::new(1, 1)),
            camera: Camera::paper(),
            nominal_altitude_m: 80.0,
            step_m: 30.0,
            history_frames: 1,
        };
        policy.reset(&briefing).unwrap();
        let (mut dr, mut truth) = (MapPoint::new(0.0, 0.0), MapPoint::new(jitter.0, jitter.1));
        let mut closest = f64::INFINITY;
        for step in 0..250 {
            let frames = [SeenFrame { image: Arc::new(RgbImage::new(1, 1)), position_dr: dr, heading_deg: 0.0, step }];
            let observation = Observation { step, frames: &frames, candidates: None, truth: Some(truth) };
            let heading = match policy.step(&observation).unwrap() {
                Answer::Heading { heading_deg } => heading_deg,
                Answer::Position { position } => steer_along(&route, end, position, 30.0),
            };
            dr = dr.offset(heading, 30.0);
            truth = truth.offset(heading, 30.0);
            closest = closest.min(truth.distance_to(end));
        }
        closest
    }

    #[test]
    fn dead_reckoning_search_covers_every_start_jitter() {
        for jitter in [(0.0, 0.0), (25.0, 25.0), (-25.0, 25.0), (25.0, -10.0), (-25.0, -25.0), (0.0, 25.0)] {
            let closest = closest_approach(&mut DeadReckoning::default(), jitter);
            assert!(closest < 25.0, "jitter {jitter:?}: closest {closest:.1} m");
        }
    }

    #[test]
    fn oracle_arrives_from_any_start_jitter() {
        for jitter in [(25.0, 25.0), (-25.0, -25.0)] {
            assert!(closest_approach(&mut Oracle, jitter) < 25.0);
        }
    }
}
