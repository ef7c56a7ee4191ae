//! Rollouts: training views from where a flying navigator actually ends up.
//!
//! Route frames are all on the route, heading along it, so a model trained on them alone has
//! never seen a view from beside the route, and in closed loop its first error compounds. Here
//! the simulator flies each train-split route and renders every step's frame as the benchmark
//! would, labelled with the heading the oracle would command from the true position. Two
//! pilots fly:
//! - the expert: the oracle's heading plus correlated noise and wind (DART, Laskey et al.
//!   2017: perturb the expert while it demonstrates);
//! - a trained navigator, steering by its own headings (DAgger, Ross et al. 2011: label the
//!   states the learner visits), so the views come from its own mistakes, including the ones
//!   past the end that it flies by.
//!
//! With `overshoot_steps`, a flight that reaches the end keeps going for a few steps before it
//! turns back, so training also sees views beyond the end, labelled toward it. The positions a
//! window's displacement guidance is built from are dead-reckoned, as in flight.
//!
//! A navigator's rollouts are closed-loop flights of it alone over the train routes, so how
//! they end ([`RolloutEnd`], the closest approach) also scores it there: DAgger chooses its
//! iteration by them ([`super::rollout_outcomes`]). A set of rollouts is flown once and kept
//! in a cache ([`super::rollout_cache`]), since every later iteration trains on it again.

use indicatif::ProgressBar;
use rand::Rng;

use crate::adapter::steer_along;
use crate::augment::Effect;
use crate::camera::Pose;
use crate::dataset::classes::Classes;
use crate::geo::MapPoint;
use crate::models::backbone::Frozen;
use crate::models::head::FlyingHead;
pub use crate::models::saved::RolloutOptions;
use crate::models::saved::StepWindow;
use crate::seeding::{standard_normal, stream, Purpose};
use crate::sim::scenario::Wind;
use crate::sim::world::{FlightRoute, World};

/// One rendered step of a rollout.
pub struct ExpertFrame {
    pub features: Vec<f32>,
    /// Dead-reckoned position (commanded moves only), what the policy would know.
    pub position_dr: MapPoint,
    pub truth: MapPoint,
    /// The oracle's heading from the true position: the label.
    pub expert_heading_deg: f64,
    pub class_id: i32,
    pub next_class_id: i32,
}

/// Who steers a rollout.
#[derive(Clone, Copy)]
pub enum Pilot<'a> {
    /// The oracle with AR(1) heading noise.
    Expert,
    /// A trained navigator; on a share `beta` of the steps the oracle's heading is flown instead.
    Navigator { model: &'a FlyingHead, beta: f64 },
}

/// How a rollout ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutEnd {
    /// Within one step of the end (after its overshoot, if it flew one).
    Reached,
    /// A navigator's flight that strayed past `dagger_corridor_m` from the planned route.
    LeftCorridor,
    /// The view's centre left the map, or the view could not be rendered.
    LeftMap,
    StepLimit,
}

impl RolloutEnd {
    pub const ALL: [RolloutEnd; 4] =
        [RolloutEnd::Reached, RolloutEnd::LeftCorridor, RolloutEnd::LeftMap, RolloutEnd::StepLimit];

    pub fn code(self) -> u8 {
        match self {
            RolloutEnd::Reached => 0,
            RolloutEnd::LeftCorridor => 1,
            RolloutEnd::LeftMap => 2,
            RolloutEnd::StepLimit => 3,
        }
    }

    pub fn from_code(code: u8) -> Option<RolloutEnd> {
        RolloutEnd::ALL.into_iter().find(|end| end.code() == code)
    }

    /// Its name in reports and JSON (the serde name).
    pub fn name(self) -> &'static str {
        match self {
            RolloutEnd::Reached => "reached",
            RolloutEnd::LeftCorridor => "left_corridor",
            RolloutEnd::LeftMap => "left_map",
            RolloutEnd::StepLimit => "step_limit",
        }
    }
}

/// One flight over a train route.
pub struct Rollout {
    pub route_id: i32,
    pub frames: Vec<ExpertFrame>,
    pub end: RolloutEnd,
    /// The closest the true positions came to the route's end, metres (the benchmark's
    /// closest approach: SR@25 counts the flights within 25 m).
    pub closest_m: f64,
}

/// Flies `per_route` rollouts of `pilot` over every route of `world`, each from its own seeded
/// stream (`stream_base` keeps different pilots' streams apart), one flight per thread as the
/// benchmark flies them, and returns them in (route, rollout) order. `end_features` holds each
/// route's end-frame token, which a navigator pilot needs.
///
/// # Errors
/// A backbone or model failure (a frame off the map ends its rollout instead).
#[allow(clippy::too_many_arguments)]
pub fn rollouts(
    world: &World,
    classes: &Classes,
    backbone: &Frozen,
    options: &RolloutOptions,
    pilot: Pilot<'_>,
    per_route: usize,
    end_features: &(dyn Fn(i32) -> Option<Vec<f32>> + Sync),
    (seed, stream_base): (u64, u64),
    progress: &ProgressBar,
) -> Result<Vec<Rollout>, String> {
    let jobs: Vec<(usize, usize)> = (0..world.routes.len()).flat_map(|r| (0..per_route).map(move |j| (r, j))).collect();
    progress.set_length(jobs.len() as u64);
    let flown = crate::sim::workers::map_on_workers(
        &jobs,
        || (),
        |(), &(r, j)| {
            let route = &world.routes[r];
            let id = stream_base + route.route_id as u64 * 1_000 + j as u64;
            let flight = Flight { world, route, classes, backbone, options };
            let rollout = flight.fly(pilot, end_features, stream(seed, Purpose::Rollout, id));
            progress.inc(1);
            Some(rollout)
        },
    )
    .map_err(|e| format!("rollout workers: {e}"))?;
    flown.into_iter().collect()
}

/// What one rollout flies over and with.
struct Flight<'a> {
    world: &'a World,
    route: &'a FlightRoute,
    classes: &'a Classes,
    backbone: &'a Frozen,
    options: &'a RolloutOptions,
}

impl Flight<'_> {
    fn fly(
        &self,
        pilot: Pilot<'_>,
        end_features: &(dyn Fn(i32) -> Option<Vec<f32>> + Sync),
        mut rng: rand_chacha::ChaCha8Rng,
    ) -> Result<Rollout, String> {
        let (world, route, options) = (self.world, self.route, self.options);
        let jitter = options.start_jitter_m;
        let mut truth = MapPoint::new(
            route.start.x_m + rng.random_range(-jitter..=jitter),
            route.start.y_m + rng.random_range(-jitter..=jitter),
        );
        let mut position_dr = route.start;
        let one_way = rng.random_bool(0.5);
        let signs = [if rng.random_bool(0.5) { 1.0 } else { -1.0 }, if rng.random_bool(0.5) { 1.0 } else { -1.0 }];
        let w = options.wind_m_per_step * rng.random_range(0.0..=1.0);
        let wind = if one_way { Wind::OneWay { max_m_per_step: w } } else { Wind::Random { max_m_per_step: w } };
        let effect = if rng.random_bool(options.effect_share.clamp(0.0, 1.0)) {
            let kinds = ["cutout", "rain", "snow", "fog", "bright"];
            Some(Effect::default_for(kinds[rng.random_range(0..kinds.len())]).map_err(|e| e.to_string())?)
        } else {
            None
        };
        let navigator = match pilot {
            Pilot::Expert => None,
            Pilot::Navigator { model, beta } => {
                let end = end_features(route.route_id)
                    .ok_or_else(|| format!("route {}: no end frame to fly a navigator to", route.route_id))?;
                Some((model, beta, model.frame_parts(&end)))
            }
        };
        let mut window = StepWindow::default();
        let sigma = options.heading_noise_deg.max(0.0) * 0.6;
        let mut drift = 0.0;
        let (mut coasting, mut overshot) = (0, false);
        let mut heading = route.plan.at(0.0).1;
        let mut frames = Vec::new();
        let mut closest_m = f64::INFINITY;
        let mut end = RolloutEnd::StepLimit;
        for _ in 0..options.max_steps {
            closest_m = closest_m.min(truth.distance_to(route.end));
            if !world.map.georef.contains(truth) {
                end = RolloutEnd::LeftMap;
                break;
            }
            if navigator.is_some() && route.plan.project(truth).0 > options.dagger_corridor_m {
                end = RolloutEnd::LeftCorridor;
                break;
            }
            if coasting == 0 && truth.distance_to(route.end) <= options.step_m {
                if overshot || options.overshoot_steps == 0 {
                    end = RolloutEnd::Reached;
                    break;
                }
                // Past the end on the heading that brought it there, then back. Drawn here, so
                // the flight up to the end is the one it would be without overshooting.
                overshot = true;
                coasting = rng.random_range(1..=options.overshoot_steps);
            }
            let altitude_m =
                route.altitude_m * (1.0 + rng.random_range(-options.altitude_fraction..=options.altitude_fraction));
            let pose = Pose { position: truth, altitude_m, heading_deg: heading };
            let Ok((mut image, _)) = world.renderer.render(&world.camera, &pose) else {
                end = RolloutEnd::LeftMap;
                break;
            };
            if let Some(effect) = &effect {
                effect.apply(&mut image, &mut rng).map_err(|e| e.to_string())?;
            }
            let expert = steer_along(&route.plan, route.end, truth, options.step_m);
            let features = self.backbone.features(&image).map_err(|e| e.to_string())?;
            if let Some((model, _, _)) = &navigator {
                window.push(model.frame_parts(&features), (position_dr.x_m, position_dr.y_m), model.config.frames);
            }
            let flown = if coasting > 0 {
                coasting -= 1;
                heading
            } else if let Some((model, beta, end)) = &navigator {
                let own = window.heading(model, end).map_err(|e| format!("navigator: {e}"))?;
                if rng.random_bool(beta.clamp(0.0, 1.0)) {
                    expert
                } else {
                    own
                }
            } else {
                drift = 0.8 * drift + sigma * standard_normal(&mut rng);
                crate::sim::flight::wrap_deg(expert + drift)
            };
            frames.push(ExpertFrame {
                features,
                position_dr,
                truth,
                expert_heading_deg: expert,
                class_id: self.classes.nearest(truth) as i32,
                next_class_id: self.classes.nearest(truth.offset(expert, options.step_m)) as i32,
            });
            heading = flown;
            let (wind_x, wind_y) = wind.step(signs, &mut rng);
            let moved = truth.offset(heading, options.step_m);
            truth = MapPoint::new(moved.x_m + wind_x, moved.y_m + wind_y);
            position_dr = position_dr.offset(heading, options.step_m);
        }
        if end == RolloutEnd::StepLimit {
            closest_m = closest_m.min(truth.distance_to(route.end));
        }
        Ok(Rollout { route_id: route.route_id, frames, end, closest_m })
    }
}

#[cfg(test)]
mod tests {
    use super::RolloutEnd;

    #[test]
    fn an_ending_names_itself_as_serde_does_and_its_code_reads_back() {
        for end in RolloutEnd::ALL {
            assert_eq!(serde_json::to_value(end).unwrap(), serde_json::Value::from(end.name()));
            assert_eq!(RolloutEnd::from_code(end.code()), Some(end));
        }
        assert_eq!(RolloutEnd::from_code(4), None);
    }
}
