//! Flight plans over a map: dataset presets, gently curving route polylines between start and
//! end points, and the frames captured along them. (Logs of real flights are
//! read by the `ingest` stage.)
//!
//! Two ways of choosing start/end points:
//! - `shared-pair` (the paper's protocol): every route joins the same start and end, placed
//!   symmetrically about the map centre along its diagonal, each route with its own speed,
//!   altitude and lateral wander;
//! - `many-pairs`: every route draws its own start/end pair at least a set distance apart, so a
//!   model must generalise to pairs it never saw.
//!
//! Every frame's whole footprint (at any heading) stays on the map, so rendered frames have no
//! fill pixels.

use std::path::Path;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::geo::{Georef, MapPoint};
pub use crate::seeding::Range;
use crate::seeding::{stream, Purpose};

/// Errors of planning routes.
#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    #[error("map of {width_m:.0} x {height_m:.0} m is too small for preset `{preset}`: {reason}")]
    MapTooSmall { preset: String, width_m: f64, height_m: f64, reason: String },
    #[error("preset `{preset}`: {reason}")]
    InvalidPreset { preset: String, reason: String },
    #[error("unknown preset `{0}` (known: paper, default, generalize, quick, nd)")]
    UnknownPreset(String),
    #[error("{path}: {reason}")]
    PresetFile { path: String, reason: String },
}

/// How routes choose their start and end points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PairMode {
    SharedPair,
    ManyPairs,
}

impl PairMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            PairMode::SharedPair => "shared-pair",
            PairMode::ManyPairs => "many-pairs",
        }
    }
}

/// Everything that decides the routes of a dataset, apart from the map and the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    pub name: String,
    pub mode: PairMode,
    /// Routes before augmentation.
    pub base_routes: usize,
    /// `shared-pair`: straight-line distance between the shared start and end, metres.
    pub pair_distance_m: f64,
    /// `many-pairs`: least straight-line distance between a route's start and end, metres.
    pub min_pair_distance_m: f64,
    /// Largest lateral offset of a route from the straight start-end line, metres.
    pub wander_m: f64,
    /// Least flown length of a route, metres.
    pub min_route_length_m: f64,
    /// Altitude above ground, drawn once per route, metres.
    pub altitude_m: Range,
    /// Ground speed, drawn once per route, metres per second.
    pub speed_mps: Range,
    /// Time between frames, seconds (frame spacing = speed x interval).
    pub capture_interval_s: f64,
    pub camera: Camera,
    /// Position classes (k-means clusters over all frame positions).
    pub classes: usize,
    /// Augmented copies of every base route (the paper: one each, 184 + 184 routes).
    #[serde(default)]
    pub augmented_copies: u32,
    /// Effects of the copies (imgaug defaults), assigned round-robin over the base routes.
    #[serde(default = "all_effects")]
    pub augment_kinds: Vec<crate::augment::Augmentation>,
}

fn all_effects() -> Vec<crate::augment::Augmentation> {
    crate::augment::Augmentation::EFFECTS.to_vec()
}

impl Preset {
    /// The paper's geometry (80 m camera, 60-100 m altitude, shared pair 5.7 km apart), for
    /// orthophotos of 0.5 m/px or finer.
    pub fn paper() -> Preset {
        Preset {
            name: "paper".into(),
            mode: PairMode::SharedPair,
            base_routes: 184,
            pair_distance_m: 5700.0,
            min_pair_distance_m: 5000.0,
            wander_m: 150.0,
            min_route_length_m: 5800.0,
            altitude_m: Range::new(60.0, 100.0),
            speed_mps: Range::new(5.0, 15.0),
            capture_interval_s: 3.0,
            camera: Camera::paper(),
            classes: 100,
            augmented_copies: 1,
            augment_kinds: all_effects(),
        }
    }

    /// The default map (4 m/px NAIP): same field of view, flown at 300-500 m (about 2 m per
    /// frame pixel), shared pair 5.7 km apart, 184 base routes.
    pub fn default_map() -> Preset {
        Preset {
            name: "default".into(),
            altitude_m: Range::new(300.0, 500.0),
            wander_m: 400.0,
            min_route_length_m: 5000.0,
            ..Preset::paper()
        }
    }

    /// The default map with a start/end pair of its own per route (at least 5 km apart).
    pub fn generalize() -> Preset {
        Preset { name: "generalize".into(), mode: PairMode::ManyPairs, wander_m: 300.0, ..Preset::default_map() }
    }

    /// A small shared-pair dataset on the default map, for the demo and tests: a pair 2.5 km
    /// apart (flights of about 85 steps) with 24 base routes, dense enough that the navigator
    /// learns the corridor in minutes (the demo trains it by DAgger).
    pub fn quick() -> Preset {
        Preset {
            name: "quick".into(),
            base_routes: 24,
            pair_distance_m: 2500.0,
            min_pair_distance_m: 2000.0,
            wander_m: 250.0,
            min_route_length_m: 2500.0,
            ..Preset::default_map()
        }
    }

    /// The North Dakota NAIP quarter quad of `../shared/maps/nd/` (5 m/px, 4.7 x 3.6 km), whose
    /// two years (2010, 2015) test flights over imagery of another year than the dataset's:
    /// same field of view, flown at 250-400 m, shared pair 3.5 km apart, 184 base routes.
    pub fn nd() -> Preset {
        Preset {
            name: "nd".into(),
            pair_distance_m: 3500.0,
            min_pair_distance_m: 3000.0,
            wander_m: 250.0,
            min_route_length_m: 3500.0,
            altitude_m: Range::new(250.0, 400.0),
            ..Preset::paper()
        }
    }

    /// A built-in preset by name.
    ///
    /// # Errors
    /// [`RouteError::UnknownPreset`].
    pub fn named(name: &str) -> Result<Preset, RouteError> {
        match name {
            "paper" => Ok(Preset::paper()),
            "default" => Ok(Preset::default_map()),
            "generalize" => Ok(Preset::generalize()),
            "quick" => Ok(Preset::quick()),
            "nd" => Ok(Preset::nd()),
            other => Err(RouteError::UnknownPreset(other.to_string())),
        }
    }

    /// A preset from a JSON file (the same fields as the manifest's `preset`).
    ///
    /// # Errors
    /// Unreadable file, unknown or missing fields, invalid values.
    pub fn from_file(path: &Path) -> Result<Preset, RouteError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| RouteError::PresetFile { path: path.display().to_string(), reason: e.to_string() })?;
        let preset: Preset = serde_json::from_str(&text)
            .map_err(|e| RouteError::PresetFile { path: path.display().to_string(), reason: e.to_string() })?;
        preset.validate()?;
        Ok(preset)
    }

    /// Frame spacing range implied by the speed range and capture interval, metres.
    pub fn spacing_m(&self) -> Range {
        Range::new(self.speed_mps.min * self.capture_interval_s, self.speed_mps.max * self.capture_interval_s)
    }

    /// Checks that every value is usable.
    ///
    /// # Errors
    /// [`RouteError::InvalidPreset`] naming the field.
    pub fn validate(&self) -> Result<(), RouteError> {
        let bad = |reason: String| Err(RouteError::InvalidPreset { preset: self.name.clone(), reason });
        if self.base_routes == 0 {
            return bad("base_routes must be at least 1".into());
        }
        if !self.altitude_m.within(f64::MIN_POSITIVE, f64::INFINITY) {
            return bad(format!("altitude_m {:?} must be a positive range", self.altitude_m));
        }
        if !self.speed_mps.within(f64::MIN_POSITIVE, f64::INFINITY) {
            return bad(format!("speed_mps {:?} must be a positive range", self.speed_mps));
        }
        if !(self.capture_interval_s.is_finite() && self.capture_interval_s > 0.0) {
            return bad(format!("capture_interval_s {} must be positive", self.capture_interval_s));
        }
        for (name, value) in [
            ("pair_distance_m", self.pair_distance_m),
            ("min_pair_distance_m", self.min_pair_distance_m),
            ("min_route_length_m", self.min_route_length_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return bad(format!("{name} {value} must be positive"));
            }
        }
        if !(self.wander_m.is_finite() && self.wander_m >= 0.0) {
            return bad(format!("wander_m {} must be zero or positive", self.wander_m));
        }
        let c = &self.camera;
        if !(c.hfov_deg > 0.0 && c.hfov_deg < 170.0) || c.width_px == 0 || c.height_px == 0 {
            return bad(format!("camera {c:?} is not usable"));
        }
        if self.classes < 2 {
            return bad(format!("classes {} must be at least 2", self.classes));
        }
        if self.augmented_copies > 0
            && (self.augment_kinds.is_empty() || self.augment_kinds.contains(&crate::augment::Augmentation::None))
        {
            return bad("augment_kinds must name effects (not `none`) when augmented_copies > 0".into());
        }
        Ok(())
    }
}

/// A polyline in map metres with arc-length lookups.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Polyline {
    vertices: Vec<MapPoint>,
    /// Arc length at each vertex.
    cumulative_m: Vec<f64>,
}

impl Polyline {
    /// A polyline through `vertices` (at least one).
    pub fn new(vertices: Vec<MapPoint>) -> Polyline {
        let mut cumulative_m = Vec::with_capacity(vertices.len());
        let mut total = 0.0;
        for (i, v) in vertices.iter().enumerate() {
            if i > 0 {
                total += vertices[i - 1].distance_to(*v);
            }
            cumulative_m.push(total);
        }
        Polyline { vertices, cumulative_m }
    }

    pub fn vertices(&self) -> &[MapPoint] {
        &self.vertices
    }

    pub fn length_m(&self) -> f64 {
        self.cumulative_m.last().copied().unwrap_or(0.0)
    }

    /// Index of the segment that holds arc length `s`.
    fn segment_at(&self, s: f64) -> usize {
        let last_segment = self.vertices.len().saturating_sub(2);
        match self.cumulative_m.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(last_segment),
            Err(i) => i.saturating_sub(1).min(last_segment),
        }
    }

    /// Point and heading (degrees, counter-clockwise from east) at arc length `s` (clamped).
    pub fn at(&self, s: f64) -> (MapPoint, f64) {
        if self.vertices.len() < 2 {
            return (self.vertices.first().copied().unwrap_or_default(), 0.0);
        }
        let s = s.clamp(0.0, self.length_m());
        let i = self.segment_at(s);
        let (a, b) = (self.vertices[i], self.vertices[i + 1]);
        let seg = self.cumulative_m[i + 1] - self.cumulative_m[i];
        let t = if seg > 0.0 { (s - self.cumulative_m[i]) / seg } else { 0.0 };
        let p = MapPoint::new(a.x_m + t * (b.x_m - a.x_m), a.y_m + t * (b.y_m - a.y_m));
        (p, a.bearing_to_deg(b))
    }

    /// Closest point of the polyline to `p`: (distance, arc length there).
    pub fn project(&self, p: MapPoint) -> (f64, f64) {
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..self.vertices.len().saturating_sub(1) {
            let (a, b) = (self.vertices[i], self.vertices[i + 1]);
            let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
            let len2 = dx * dx + dy * dy;
            let t =
                if len2 > 0.0 { (((p.x_m - a.x_m) * dx + (p.y_m - a.y_m) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
            let q = MapPoint::new(a.x_m + t * dx, a.y_m + t * dy);
            let d = q.distance_to(p);
            if d < best.0 {
                best = (d, self.cumulative_m[i] + t * len2.sqrt());
            }
        }
        if self.vertices.len() == 1 {
            best = (self.vertices[0].distance_to(p), 0.0);
        }
        best
    }
}

/// One planned route: its polyline and the parameters it is flown with.
#[derive(Debug, Clone, PartialEq)]
pub struct RoutePlan {
    /// Index among the base routes, 0-based.
    pub base_route_id: u32,
    pub start: MapPoint,
    pub end: MapPoint,
    pub path: Polyline,
    pub altitude_m: f64,
    pub speed_mps: f64,
    pub capture_interval_s: f64,
}

/// A frame planned along a route.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedFrame {
    pub position: MapPoint,
    /// Direction flown at the frame, degrees counter-clockwise from east.
    pub heading_deg: f64,
    pub distance_along_m: f64,
}

impl RoutePlan {
    /// Distance between consecutive frames, metres.
    pub fn spacing_m(&self) -> f64 {
        self.speed_mps * self.capture_interval_s
    }

    /// Frames every capture interval from the start, the last within one spacing of the end.
    pub fn frames(&self) -> Vec<PlannedFrame> {
        let spacing = self.spacing_m();
        let count = (self.path.length_m() / spacing).floor() as usize + 1;
        (0..count)
            .map(|i| {
                let s = i as f64 * spacing;
                let (position, heading_deg) = self.path.at(s);
                PlannedFrame { position, heading_deg, distance_along_m: s }
            })
            .collect()
    }
}

/// Where a frame centre may be so that its footprint at any heading lies on the map.
struct SafeArea<'a> {
    georef: &'a Georef,
    margin_m: f64,
}

impl SafeArea<'_> {
    fn contains(&self, p: MapPoint) -> bool {
        if !self.georef.contains(p) {
            return false;
        }
        (0..16).all(|k| self.georef.contains(p.offset(k as f64 * 22.5, self.margin_m / (11.25f64.to_radians().cos()))))
    }
}

const VERTICES_PER_ROUTE: usize = 121;
const PLAN_ATTEMPTS: usize = 64;

/// Plans the base routes of a preset over a map; route `i` depends only on `(seed, i)`.
///
/// # Errors
/// [`RouteError::MapTooSmall`] when the preset's geometry does not fit the map.
pub fn plan_routes(preset: &Preset, georef: &Georef, seed: u64) -> Result<Vec<RoutePlan>, RouteError> {
    preset.validate()?;
    let bounds = georef.bounds();
    let too_small = |reason: String| RouteError::MapTooSmall {
        preset: preset.name.clone(),
        width_m: bounds.width_m(),
        height_m: bounds.height_m(),
        reason,
    };
    let margin_m = preset.camera.footprint_radius_m(preset.altitude_m.max) + 1.0;
    let safe = SafeArea { georef, margin_m };
    let shared = match preset.mode {
        PairMode::SharedPair => {
            let centre = bounds.centre();
            let diagonal = bounds.height_m().atan2(bounds.width_m()).to_degrees();
            let start = centre.offset(diagonal + 180.0, preset.pair_distance_m / 2.0);
            let end = centre.offset(diagonal, preset.pair_distance_m / 2.0);
            if !safe.contains(start) || !safe.contains(end) {
                return Err(too_small(format!(
                    "a start/end pair {:.0} m apart along the diagonal does not fit with a {:.0} m footprint margin",
                    preset.pair_distance_m, margin_m
                )));
            }
            Some((start, end))
        }
        PairMode::ManyPairs => None,
    };
    (0..preset.base_routes)
        .map(|index| {
            let mut rng = stream(seed, Purpose::RoutePlan, index as u64);
            let altitude_m = preset.altitude_m.sample(&mut rng);
            let speed_mps = preset.speed_mps.sample(&mut rng);
            for attempt in 0..PLAN_ATTEMPTS {
                let (start, end) = match shared {
                    Some(pair) => pair,
                    None => draw_pair(preset, &safe, &bounds, &mut rng).ok_or_else(|| {
                        too_small(format!(
                            "no start/end pair at least {:.0} m apart fits with a {:.0} m footprint margin",
                            preset.min_pair_distance_m, margin_m
                        ))
                    })?,
                };
                // Later attempts wander less, so a route near an edge still finds a fit.
                let amplitude = preset.wander_m * (1.0 - attempt as f64 / PLAN_ATTEMPTS as f64);
                let path = wandering_path(start, end, amplitude, &mut rng);
                if path.length_m() >= preset.min_route_length_m && path.vertices().iter().all(|v| safe.contains(*v)) {
                    return Ok(RoutePlan {
                        base_route_id: index as u32,
                        start,
                        end,
                        path,
                        altitude_m,
                        speed_mps,
                        capture_interval_s: preset.capture_interval_s,
                    });
                }
            }
            Err(too_small(format!(
                "route {index}: no path of at least {:.0} m stays {:.0} m inside the map edge",
                preset.min_route_length_m, margin_m
            )))
        })
        .collect()
}

fn draw_pair(
    preset: &Preset,
    safe: &SafeArea,
    bounds: &crate::geo::MapBounds,
    rng: &mut impl Rng,
) -> Option<(MapPoint, MapPoint)> {
    let uniform = |rng: &mut dyn rand::RngCore| {
        MapPoint::new(
            rng.random_range(bounds.min_x_m..bounds.max_x_m),
            rng.random_range(bounds.min_y_m..bounds.max_y_m),
        )
    };
    for _ in 0..10_000 {
        let start = uniform(rng);
        let end = uniform(rng);
        if start.distance_to(end) >= preset.min_pair_distance_m && safe.contains(start) && safe.contains(end) {
            return Some((start, end));
        }
    }
    None
}

/// The straight start-end line bent by three sine modes that vanish at both ends.
fn wandering_path(start: MapPoint, end: MapPoint, amplitude_m: f64, rng: &mut impl Rng) -> Polyline {
    let modes: Vec<(f64, f64)> = (1..=3)
        .map(|k| {
            let a = amplitude_m / k as f64;
            (k as f64, if a > 0.0 { rng.random_range(-a..a) } else { 0.0 })
        })
        .collect();
    let (dx, dy) = (end.x_m - start.x_m, end.y_m - start.y_m);
    let length = dx.hypot(dy).max(1e-9);
    let normal = (-dy / length, dx / length);
    let vertices = (0..VERTICES_PER_ROUTE)
        .map(|i| {
            let s = i as f64 / (VERTICES_PER_ROUTE - 1) as f64;
            let offset: f64 = modes.iter().map(|(k, a)| a * (k * std::f64::consts::PI * s).sin()).sum();
            MapPoint::new(start.x_m + s * dx + offset * normal.0, start.y_m + s * dy + offset * normal.1)
        })
        .collect();
    Polyline::new(vertices)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_lookup_and_projection() {
        let line = Polyline::new(vec![MapPoint::new(0.0, 0.0), MapPoint::new(100.0, 0.0), MapPoint::new(100.0, 50.0)]);
        assert_eq!(line.length_m(), 150.0);
        let (p, h) = line.at(120.0);
        assert!((p.x_m - 100.0).abs() < 1e-9 && (p.y_m - 20.0).abs() < 1e-9 && (h - 90.0).abs() < 1e-9);
        let (d, s) = line.project(MapPoint::new(40.0, -7.0));
        assert!((d - 7.0).abs() < 1e-9 && (s - 40.0).abs() < 1e-9);
        let (p, _) = line.at(1e9);
        assert_eq!(p, MapPoint::new(100.0, 50.0));
    }

    #[test]
    fn frames_are_spaced_by_speed_times_interval() {
        let plan = RoutePlan {
            base_route_id: 0,
            start: MapPoint::new(0.0, 0.0),
            end: MapPoint::new(1000.0, 0.0),
            path: Polyline::new(vec![MapPoint::new(0.0, 0.0), MapPoint::new(1000.0, 0.0)]),
            altitude_m: 100.0,
            speed_mps: 10.0,
            capture_interval_s: 3.0,
        };
        let frames = plan.frames();
        assert_eq!(frames.len(), 34);
        assert!((frames[1].position.x_m - 30.0).abs() < 1e-9);
        assert!(frames.iter().all(|f| f.heading_deg.abs() < 1e-9));
    }

    #[test]
    fn built_in_presets_are_valid_and_spaced_15_to_45_m() {
        for name in ["paper", "default", "generalize", "quick"] {
            let preset = Preset::named(name).unwrap();
            preset.validate().unwrap();
            assert_eq!(preset.spacing_m(), Range::new(15.0, 45.0));
        }
        assert!(Preset::named("nope").is_err());
    }
}
