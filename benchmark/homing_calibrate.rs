//! How well end-frame homing registers views, on a dataset's train-split routes (never the
//! test split the benchmark flies): views rendered at random offsets from each route's end,
//! at random headings, at the nominal or a disturbed altitude, under each image effect. It
//! prints, per condition, the share of near views (within `radius` m) that get a correct fix
//! (within 15 m), the share of fixes that are wrong (over 30 m off), the share of far views
//! (700-1500 m away) that get any fix, and the time per registration.
//!
//! cargo run --release --example homing_calibrate -- DATASET [VIEWS_PER_ROUTE] [RADIUS_M]

#![allow(clippy::print_stdout)]

use std::path::Path;
use std::time::Instant;

use rand::Rng;
use uavnav::augment::Effect;
use uavnav::camera::registration::{EndTarget, HomingConfig};
use uavnav::camera::Pose;
use uavnav::dataset::Split;
use uavnav::geo::MapPoint;
use uavnav::seeding::{stream, Purpose};
use uavnav::sim::world::World;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dataset = args.get(1).ok_or("usage: homing_calibrate DATASET [VIEWS_PER_ROUTE] [RADIUS_M]")?;
    let per_route: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(12);
    let radius: f64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(250.0);
    let world = World::open_split(Path::new(dataset), None, None, Split::Train, true)?;
    let config = HomingConfig::default();
    let kinds = ["none", "cutout", "rain", "snow", "fog", "bright"];
    println!(
        "{} train routes, {per_route} near and {per_route} far views each per condition, near = within {radius} m",
        world.routes.len()
    );
    println!("condition        near-correct  near-wrong  far-fixed  ms/registration  correct-score p10/p50");
    for altitude_jitter in [false, true] {
        for kind in kinds {
            let effect = (kind != "none").then(|| Effect::default_for(kind)).transpose()?;
            let mut rng = stream(11, Purpose::Rollout, u64::from(altitude_jitter) * 10 + kinds.len() as u64);
            let (mut near, mut correct, mut wrong, mut far, mut far_fixed) = (0, 0, 0, 0, 0);
            let mut scores = Vec::new();
            let mut seconds = 0.0;
            for route in &world.routes {
                let (_, end_heading) = route.plan.at(route.plan.length_m());
                let gpp = world.camera.metres_per_pixel(route.altitude_m);
                // The cell size the homing policy uses: a 112th of the footprint's width.
                let cell_m = world.camera.footprint_m(route.altitude_m).0 / 112.0;
                let target = EndTarget::new(&route.end_frame, end_heading, gpp, HomingConfig { cell_m, ..config });
                for v in 0..2 * per_route {
                    let is_near = v < per_route;
                    let (lo, hi) = if is_near { (0.0, radius) } else { (700.0, 1500.0) };
                    let distance = lo + (hi - lo) * rng.random::<f64>().sqrt();
                    let bearing = rng.random_range(-180.0..180.0f64);
                    let offset = MapPoint::new(0.0, 0.0).offset(bearing, distance);
                    let position = MapPoint::new(route.end.x_m - offset.x_m, route.end.y_m - offset.y_m);
                    if !world.map.georef.contains(position) {
                        continue;
                    }
                    let heading = rng.random_range(-180.0..180.0f64);
                    let factor = if altitude_jitter { rng.random_range(0.5..1.5) } else { 1.0 };
                    let pose = Pose { position, altitude_m: route.altitude_m * factor, heading_deg: heading };
                    let Ok((mut view, _)) = world.renderer.render(&world.camera, &pose) else { continue };
                    if let Some(effect) = &effect {
                        effect.apply(&mut view, &mut rng)?;
                    }
                    let started = Instant::now();
                    let fix = target.locate(&view, heading, gpp);
                    seconds += started.elapsed().as_secs_f64();
                    if is_near {
                        near += 1;
                        if let Some(fix) = fix {
                            let error = (fix.offset.0 - offset.x_m).hypot(fix.offset.1 - offset.y_m);
                            if error <= 15.0 {
                                correct += 1;
                                scores.push(fix.score);
                            } else if error > 30.0 {
                                wrong += 1;
                            }
                        }
                    } else {
                        far += 1;
                        far_fixed += usize::from(fix.is_some());
                    }
                }
            }
            scores.sort_by(f64::total_cmp);
            let q =
                |p: f64| if scores.is_empty() { f64::NAN } else { scores[((scores.len() - 1) as f64 * p) as usize] };
            let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
            println!(
                "{:<16} {:>10.1} % {:>9.1} % {:>8.1} % {:>14.2} {:>12.2}/{:.2}",
                format!("{kind}{}", if altitude_jitter { "+altitude" } else { "" }),
                pct(correct, near),
                pct(wrong, correct + wrong),
                pct(far_fixed, far),
                1e3 * seconds / (near + far).max(1) as f64,
                q(0.1),
                q(0.5)
            );
        }
    }
    Ok(())
}
