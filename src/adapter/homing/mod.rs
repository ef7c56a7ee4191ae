//! `--homing`: end-frame homing around any policy. Near the end (by dead reckoning), every
//! frame is registered against the end frame ([`registration`]). Two consecutive
//! fixes that agree (after the commanded move between them) lock on; from then the UAV steers
//! straight at the end from its visual position estimate, which later fixes keep correcting
//! and commanded moves carry between them. A single fix that contradicts the lock is ignored;
//! two in a row that agree with each other move it. Until the lock the wrapped policy flies, and it
//! sees every step either way.
//!
//! The paper's model has no such stage. It uses only what every policy is given (the frames,
//! their commanded headings and dead-reckoned positions, the end frame, the route), so it can
//! wrap built-in and external policies alike, and results name it (`MODEL+homing`).

pub use crate::camera::registration;

use super::{Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, Track};
use crate::camera::registration::{EndTarget, HomingConfig, CELLS_PER_WIDTH};
use crate::geo::MapPoint;

/// When homing looks and what it trusts. Distances given in footprint widths scale with the
/// camera's nominal ground footprint (670 m at the `default` presets' 400 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingOptions {
    /// Register frames once the dead-reckoned position is this close to the end, footprint
    /// widths.
    pub trigger_widths: f64,
    /// Two fixes agree when their position estimates differ by at most this, metres.
    pub agree_m: f64,
    /// A fix whose position estimate lies further than this from the dead-reckoned position is
    /// refused, footprint widths. Look-alike ground makes false fixes that repeat from step to
    /// step, so agreement alone cannot refuse them; the wind's drift (at most about 270 m over
    /// a `default` route under one-way wind) stays inside this.
    pub max_drift_widths: f64,
    /// Grid cells per footprint width: sets the registration grid's cell size.
    pub cells_per_width: f64,
    pub registration: HomingConfig,
}

impl Default for HomingOptions {
    fn default() -> HomingOptions {
        HomingOptions {
            trigger_widths: 0.9,
            agree_m: 25.0,
            max_drift_widths: 0.52,
            cells_per_width: CELLS_PER_WIDTH,
            registration: HomingConfig::default(),
        }
    }
}

/// Wraps a factory's policies with homing.
pub struct HomingFactory {
    inner: Box<dyn PolicyFactory>,
    options: HomingOptions,
}

impl HomingFactory {
    pub fn new(inner: Box<dyn PolicyFactory>, options: HomingOptions) -> HomingFactory {
        HomingFactory { inner, options }
    }
}

impl PolicyFactory for HomingFactory {
    fn name(&self) -> String {
        format!("{}+homing", self.inner.name())
    }
    fn needs(&self) -> Needs {
        // Homing steers at the end point and reads the route's last leg: the full track.
        Needs { track: Track::Full, ..self.inner.needs() }
    }
    fn runtime(&self) -> Option<String> {
        self.inner.runtime()
    }
    fn containment(&self) -> Option<crate::adapter::sandbox::Containment> {
        self.inner.containment()
    }
    fn model_files(&self) -> std::collections::BTreeMap<String, String> {
        self.inner.model_files()
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(Homing { inner: self.inner.create()?, options: self.options, flight: None }))
    }
}

/// The state of one flight.
struct Flight {
    target: EndTarget,
    end: MapPoint,
    metres_per_pixel: f64,
    trigger_m: f64,
    max_drift_m: f64,
    /// The dead-reckoned position of the previous step, to carry estimates across the move.
    last_dr: Option<MapPoint>,
    /// An unconfirmed fix's position estimate, carried to the current step.
    pending: Option<MapPoint>,
    /// The visual position estimate once locked, carried to the current step.
    locked: Option<MapPoint>,
}

struct Homing {
    inner: Box<dyn Policy>,
    options: HomingOptions,
    flight: Option<Flight>,
}

impl Policy for Homing {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        self.inner.reset(briefing)?;
        let full = briefing.full()?;
        let (_, end_heading) = full.route.at(full.route.length_m());
        let metres_per_pixel = briefing.camera.metres_per_pixel(briefing.nominal_altitude_m);
        let width_m = briefing.camera.footprint_m(briefing.nominal_altitude_m).0;
        let registration = HomingConfig { cell_m: width_m / self.options.cells_per_width, ..self.options.registration };
        let target = EndTarget::new(&briefing.end_frame, end_heading, metres_per_pixel, registration);
        self.flight = Some(Flight {
            target,
            end: full.end,
            metres_per_pixel,
            trigger_m: self.options.trigger_widths * width_m,
            max_drift_m: self.options.max_drift_widths * width_m,
            last_dr: None,
            pending: None,
            locked: None,
        });
        Ok(())
    }

    fn end_flight(&mut self) {
        self.inner.end_flight();
        self.flight = None;
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let answer = self.inner.step(observation)?;
        let flight = self.flight.as_mut().ok_or_else(|| PolicyError::Io("step before reset".into()))?;
        let Some(current) = observation.current() else { return Ok(answer) };
        let dr = current.position_dr;
        if let Some(last) = flight.last_dr {
            let (dx, dy) = (dr.x_m - last.x_m, dr.y_m - last.y_m);
            let carry = |p: MapPoint| MapPoint::new(p.x_m + dx, p.y_m + dy);
            flight.pending = flight.pending.map(carry);
            flight.locked = flight.locked.map(carry);
        }
        flight.last_dr = Some(dr);
        if flight.locked.is_none() && dr.distance_to(flight.end) > flight.trigger_m {
            return Ok(answer);
        }
        let fix = flight.target.locate(&current.image, current.heading_deg, flight.metres_per_pixel);
        let seen = fix.map(|fix| MapPoint::new(flight.end.x_m - fix.offset.0, flight.end.y_m - fix.offset.1));
        if let Some(seen) = seen.filter(|p| p.distance_to(dr) <= flight.max_drift_m) {
            let agrees = |p: Option<MapPoint>| p.is_some_and(|p| p.distance_to(seen) <= self.options.agree_m);
            if flight.locked.is_some() && agrees(flight.locked) {
                flight.locked = Some(seen);
                flight.pending = None;
            } else if agrees(flight.pending) {
                // Two fixes in a row agree: lock on, or move a lock that they both contradict.
                flight.locked = Some(seen);
            } else {
                flight.pending = Some(seen);
            }
        }
        Ok(match flight.locked {
            Some(here) => Answer::Heading { heading_deg: here.bearing_to_deg(flight.end) },
            None => answer,
        })
    }
}
