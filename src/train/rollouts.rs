//! Expert rollouts: training views from where a flying navigator actually ends up.
//!
//! Route frames are all on the route, heading along it, so a model trained on them alone has
//! never seen a view from beside the route, and in closed loop its first error compounds. Here
//! the simulator flies each train-split route with the oracle's heading plus correlated noise
//! and wind (DART, Laskey et al. 2017: perturb the expert while it demonstrates), renders
//! every step's frame as the benchmark would, and labels it with the heading the oracle
//! would command from the true position. The positions a window's displacement guidance is
//! built from are dead-reckoned, as in flight.

use indicatif::ProgressBar;
use rand::Rng;
use rayon::prelude::*;

use super::features::FeatureCache;
use crate::adapter::steer_along;
use crate::augment::Effect;
use crate::camera::Pose;
use crate::dataset::classes::Classes;
use crate::geo::MapPoint;
use crate::models::backbone::Frozen;
pub use crate::models::saved::RolloutOptions;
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

/// One expert flight over a train route.
pub struct Rollout {
    pub route_id: i32,
    pub frames: Vec<ExpertFrame>,
}

/// Flies `options.per_route` noisy expert rollouts over every route of `world`, in parallel,
/// each from its own seeded stream, and returns them in (route, rollout) order.
///
/// # Errors
/// A backbone or feature-cache failure (a frame off the map ends its rollout instead).
pub fn expert_rollouts(
    world: &World,
    classes: &Classes,
    backbone: &Frozen,
    cache: &FeatureCache,
    options: &RolloutOptions,
    seed: u64,
    progress: &ProgressBar,
) -> Result<Vec<Rollout>, String> {
    let jobs: Vec<(usize, usize)> =
        (0..world.routes.len()).flat_map(|r| (0..options.per_route).map(move |j| (r, j))).collect();
    progress.set_length(jobs.len() as u64);
    jobs.par_iter()
        .map(|&(r, j)| {
            let route = &world.routes[r];
            let id = route.route_id as u64 * 1_000 + j as u64;
            let rollout =
                fly_expert(world, route, classes, backbone, cache, options, stream(seed, Purpose::Rollout, id));
            progress.inc(1);
            rollout
        })
        .collect()
}

fn fly_expert(
    world: &World,
    route: &FlightRoute,
    classes: &Classes,
    backbone: &Frozen,
    cache: &FeatureCache,
    options: &RolloutOptions,
    mut rng: rand_chacha::ChaCha8Rng,
) -> Result<Rollout, String> {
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
    let sigma = options.heading_noise_deg.max(0.0) * 0.6;
    let mut drift = 0.0;
    let mut heading = route.plan.at(0.0).1;
    let mut frames = Vec::new();
    for _ in 0..options.max_steps {
        if truth.distance_to(route.end) <= options.step_m || !world.map.georef.contains(truth) {
            break;
        }
        let altitude_m =
            route.altitude_m * (1.0 + rng.random_range(-options.altitude_fraction..=options.altitude_fraction));
        let pose = Pose { position: truth, altitude_m, heading_deg: heading };
        let Ok((mut image, _)) = world.renderer.render(&world.camera, &pose) else { break };
        if let Some(effect) = &effect {
            effect.apply(&mut image, &mut rng).map_err(|e| e.to_string())?;
        }
        let expert = steer_along(&route.plan, route.end, truth, options.step_m);
        frames.push(ExpertFrame {
            features: cache.features_of_pixels(backbone, &image)?,
            position_dr,
            truth,
            expert_heading_deg: expert,
            class_id: classes.nearest(truth) as i32,
            next_class_id: classes.nearest(truth.offset(expert, options.step_m)) as i32,
        });
        drift = 0.8 * drift + sigma * standard_normal(&mut rng);
        heading = crate::sim::flight::wrap_deg(expert + drift);
        let (wind_x, wind_y) = wind.step(signs, &mut rng);
        let moved = truth.offset(heading, options.step_m);
        truth = MapPoint::new(moved.x_m + wind_x, moved.y_m + wind_y);
        position_dr = position_dr.offset(heading, options.step_m);
    }
    Ok(Rollout { route_id: route.route_id, frames })
}
