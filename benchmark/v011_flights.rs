//! What `validate`'s picture check (V011) sees of flight frames, for calibrating its flight
//! rules: a camera's photo is stood in for by a view of another map of the same ground (another
//! year's imagery, or the dataset's own map), compared with the dataset map's view at the pose
//! an ingest would have recorded, correctly or with one of the errors a wrong ingest makes.
//!
//! For a seeded sample of a dataset's routes (their unaugmented rendered frames, each route
//! taken as one flight) it prints, per case: the median frame's similarity with its recorded
//! pose's view; percentiles over routes of the route's median; of how far the best perturbed
//! pose's median beats it; the share of frames too plain to judge; percentiles over routes of
//! the route's median registration offset (where its photos match the map best, from their
//! recorded positions) and the routes beyond the misplaced limit; and the routes V011 fails
//! (by its perturbed-pose rules or as misplaced).
//!
//! cargo run --release --example v011_flights -- DATASET CAMERA_MAP|same [ROUTES] [FRAMES_PER_ROUTE] [SEED]

#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use uavnav::augment::Augmentation;
use uavnav::camera::{Pose, Renderer};
use uavnav::dataset::manifest::Manifest;
use uavnav::dataset::{tables, FrameRecord, Source};
use uavnav::geo::{MapPoint, OpenOptions, Orthophoto};
use uavnav::validate::checks::pictures::{
    compare, flight_frame_verdict, median, misplaced_limit_m, perturbed_poses, register_route, route_verdict, texture,
    FlightView, Perturbation, RouteOffset, RouteVerdict, Verdict, MISPLACED_GAIN,
};
use uavnav::validate::Thumbnail;

/// What the ingest got wrong: the photo's true pose -> the pose it recorded.
#[derive(Clone, Copy)]
enum Case {
    Correct,
    /// The photo shows `k` times the footprint's width (its lens `k` times wider in tangent
    /// than the dataset camera's, ignored).
    LensIgnored(f64),
    /// The height recorded `m` metres too high (a sea-level altitude taken as the height).
    HeightHigh(f64),
    /// The position recorded `m` metres north of the truth.
    North(f64),
    /// The heading recorded `d` degrees off (a yaw ignored).
    Heading(f64),
}

impl Case {
    fn name(&self) -> String {
        match self {
            Case::Correct => "correct".into(),
            Case::LensIgnored(k) => format!("lens ignored (x{k:.2})"),
            Case::HeightHigh(m) => format!("height +{m:.0} m"),
            Case::North(m) => format!("{m:.0} m north"),
            Case::Heading(d) => format!("heading {d:+.0} deg"),
        }
    }

    /// (the pose the photo was taken from, the pose recorded) for a frame's true pose.
    fn poses(&self, truth: Pose) -> (Pose, Pose) {
        match *self {
            Case::Correct => (truth, truth),
            Case::LensIgnored(k) => (Pose { altitude_m: truth.altitude_m * k, ..truth }, truth),
            Case::HeightHigh(m) => (truth, Pose { altitude_m: truth.altitude_m + m, ..truth }),
            Case::North(m) => {
                (truth, Pose { position: MapPoint::new(truth.position.x_m, truth.position.y_m + m), ..truth })
            }
            Case::Heading(d) => (truth, Pose { heading_deg: truth.heading_deg + d, ..truth }),
        }
    }
}

/// A route under one case: its judged frames' own similarities, each perturbation's, the frames
/// too plain to judge, its frames, its registration offset and the ground sampling of its
/// median frame.
type RouteRun = (Vec<f64>, Vec<(Perturbation, Vec<f64>)>, usize, usize, Option<RouteOffset>, f64);

fn percentile(values: &mut [f64], p: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        return f64::NAN;
    }
    values[((values.len() - 1) as f64 * p).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: v011_flights DATASET CAMERA_MAP [ROUTES] [FRAMES_PER_ROUTE] [SEED]";
    let dataset = Path::new(args.get(1).ok_or(usage)?);
    let camera_map = Path::new(args.get(2).ok_or(usage)?);
    let route_count: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(40);
    let per_route: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let manifest = Manifest::read(dataset)?;
    let camera = manifest.preset.camera;
    let map_path = manifest.source_map.locate().ok_or("the dataset's map is not there")?;
    let map = Orthophoto::open(&map_path, &OpenOptions::default())?;
    // `same`: the dataset's own map is the camera.
    let camera_map = if camera_map == Path::new("same") { map_path.as_path() } else { camera_map };
    let other = Orthophoto::open(camera_map, &OpenOptions::default())?;
    let (views, photos) = (Renderer::new(&map), Renderer::new(&other));
    let mut by_route: BTreeMap<i32, Vec<FrameRecord>> = BTreeMap::new();
    for f in tables::read_frame_records_in(dataset)? {
        if f.source == Source::Rendered && f.augmentation == Augmentation::None {
            by_route.entry(f.route_id).or_default().push(f);
        }
    }
    let mut routes: Vec<Vec<FrameRecord>> = by_route.into_values().collect();
    routes.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    routes.truncate(route_count);
    for frames in &mut routes {
        frames.sort_by_key(|f| f.frame_index);
        let step = (frames.len() / per_route.max(1)).max(1);
        *frames = frames.iter().step_by(step).take(per_route).cloned().collect();
    }
    let thumbnail = |renderer: &Renderer, pose: &Pose| -> Option<Thumbnail> {
        let (image, stats) = renderer.render(&camera, pose).ok()?;
        (stats.outside_pixels == 0).then(|| Thumbnail::of_rgb(image.as_raw(), image.width(), image.height()))
    };
    println!(
        "{} routes of {} ({} frames each at most, seed {seed}); photos from {}, views from {}",
        routes.len(),
        dataset.display(),
        per_route,
        camera_map.display(),
        map_path.display()
    );
    let cases = [
        Case::Correct,
        Case::LensIgnored(1.025),
        Case::LensIgnored(1.38),
        Case::HeightHigh(35.0),
        Case::HeightHigh(400.0),
        Case::North(10.0),
        Case::North(20.0),
        Case::North(30.0),
        Case::Heading(30.0),
    ];
    println!(
        "{:<22} {:>11} {:>6} {:>6} {:>11} {:>6} {:>7} {:>10} {:>6} {:>9} {:>8}",
        "case",
        "frame p50",
        "route p5",
        "p50",
        "best-own p50",
        "p95",
        "plain",
        "offset p50",
        "p95",
        "misplaced",
        "fail"
    );
    for case in cases {
        // Per route: judged frames' own similarities and each perturbation's; plain frames.
        let judged: Vec<RouteRun> = routes
            .par_iter()
            .map(|frames| {
                let mut own = Vec::new();
                let mut perturbed: Vec<(Perturbation, Vec<f64>)> = Vec::new();
                let mut plain = 0;
                let mut pairs: Vec<(Thumbnail, Thumbnail, f64, f64)> = Vec::new();
                for f in frames {
                    let truth = Pose { position: f.position, altitude_m: f.altitude_m, heading_deg: f.heading_deg };
                    let (taken, recorded) = case.poses(truth);
                    let Some(photo) = thumbnail(&photos, &taken) else { continue };
                    let Some(view) = thumbnail(&views, &recorded) else { continue };
                    let Some(c) = compare(&photo.grey, &view.grey) else { continue };
                    if flight_frame_verdict(c, None, texture(&photo.grey)) == Verdict::Plain {
                        plain += 1;
                        continue;
                    }
                    own.push(c.similarity);
                    pairs.push((photo.clone(), view.clone(), recorded.heading_deg, recorded.altitude_m));
                    let poses = perturbed_poses(&camera, &recorded);
                    if perturbed.is_empty() {
                        perturbed = poses.iter().map(|(what, _)| (*what, Vec::new())).collect();
                    }
                    for ((_, pose), (_, values)) in poses.iter().zip(perturbed.iter_mut()) {
                        values.extend(
                            thumbnail(&views, pose).and_then(|v| compare(&photo.grey, &v.grey)).map(|c| c.similarity),
                        );
                    }
                }
                let views: Vec<FlightView> = pairs
                    .iter()
                    .map(|(picture, view, heading_deg, altitude)| FlightView {
                        picture,
                        view,
                        heading_deg: *heading_deg,
                        metres_per_pixel: camera.metres_per_pixel(*altitude),
                    })
                    .collect();
                let altitudes: Vec<f64> = pairs.iter().map(|p| p.3).collect();
                let altitude = median(&altitudes).unwrap_or(0.0);
                let (_, offset) = register_route(
                    &views,
                    camera.footprint_m(altitude).0 / uavnav::camera::registration::CELLS_PER_WIDTH,
                );
                (own, perturbed, plain, frames.len(), offset, camera.metres_per_pixel(altitude))
            })
            .collect();
        let mut frame_own: Vec<f64> = judged.iter().flat_map(|r| r.0.iter().copied()).collect();
        let mut route_own: Vec<f64> = judged.iter().filter_map(|r| median(&r.0)).collect();
        let mut gap: Vec<f64> = judged
            .iter()
            .filter_map(|(own, perturbed, ..)| {
                let best = perturbed.iter().filter_map(|(_, v)| median(v)).fold(f64::NEG_INFINITY, f64::max);
                Some(best - median(own)?)
            })
            .collect();
        let verdicts: Vec<RouteVerdict> = judged.iter().map(|r| route_verdict(&r.0, &r.1)).collect();
        // Each route's median registration offset, and whether it is beyond the limit.
        let offsets: Vec<Option<(f64, bool)>> = judged
            .iter()
            .map(|r| {
                let o = r.4?;
                let offset = o.distance_m();
                Some((offset, offset > misplaced_limit_m(r.5) && o.score - o.at_zero >= MISPLACED_GAIN))
            })
            .collect();
        let misplaced = offsets.iter().filter(|o| o.is_some_and(|(_, beyond)| beyond)).count();
        let fails = verdicts
            .iter()
            .zip(&offsets)
            .filter(|(v, o)| **v != RouteVerdict::Pass || o.is_some_and(|(_, beyond)| beyond))
            .count();
        if matches!(case, Case::Correct) {
            for verdict in verdicts.iter().filter(|v| **v != RouteVerdict::Pass) {
                println!("  correct route failed: {verdict:?}");
            }
            for (offset, _) in offsets.iter().flatten().filter(|(_, beyond)| *beyond) {
                println!("  correct route misplaced: median offset {offset:.1} m");
            }
        }
        let mut route_offsets: Vec<f64> = offsets.iter().flatten().map(|(o, _)| *o).collect();
        let plain: usize = judged.iter().map(|r| r.2).sum();
        let frames: usize = judged.iter().map(|r| r.3).sum();
        println!(
            "{:<22} {:>11.3} {:>6.3} {:>6.3} {:>11.3} {:>6.3} {:>6.1}% {:>9.1}m {:>5.1}m {:>5}/{:<3} {:>3}/{:<3}",
            case.name(),
            percentile(&mut frame_own, 0.5),
            percentile(&mut route_own, 0.05),
            percentile(&mut route_own, 0.5),
            percentile(&mut gap, 0.5),
            percentile(&mut gap, 0.95),
            100.0 * plain as f64 / frames.max(1) as f64,
            percentile(&mut route_offsets, 0.5),
            percentile(&mut route_offsets, 0.95),
            misplaced,
            route_offsets.len(),
            fails,
            judged.len()
        );
    }
    Ok(())
}
