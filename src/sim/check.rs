//! What `uavnav check` flies a submission through before a host spends hours on it: a short
//! probe flight of rendered views along a route, with its end frame and, for matching models,
//! a candidate set per step, asked of fresh policies twice so that answers can be compared.
//! Every answer, error and latency is kept; the command turns them into findings.

use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;

use crate::adapter::{
    candidate_offsets, Answer, Briefing, Candidate, CandidateSet, Coordinates, Observation, PolicyError, PolicyFactory,
    SeenFrame, Track,
};
use crate::camera::{Camera, Pose, Renderer};
use crate::geo::{MapPoint, Orthophoto};
use crate::route::Polyline;

/// The views of a probe flight.
pub struct Probe {
    pub camera: Camera,
    pub step_m: f64,
    pub history_frames: usize,
    pub altitude_m: f64,
    pub plan: Arc<Polyline>,
    pub crs: String,
    /// Each step's view, where it was taken and the heading it faced.
    pub frames: Vec<(Arc<RgbImage>, MapPoint, f64)>,
    pub end_frame: Arc<RgbImage>,
    /// One set per step, for matching models.
    pub candidates: Vec<CandidateSet>,
}

/// How a probe flight went: the reset's time and error, each step's answer and latency.
#[derive(Debug, Clone)]
pub struct ProbeRun {
    pub reset_s: f64,
    pub reset: Result<(), PolicyError>,
    pub answers: Vec<Result<Answer, PolicyError>>,
    pub latencies_ms: Vec<f64>,
}

fn view(renderer: &Renderer, map: &Orthophoto, camera: &Camera, pose: Pose) -> Result<RgbImage, String> {
    if !map.georef.contains(pose.position) {
        return Ok(RgbImage::from_pixel(camera.width_px, camera.height_px, image::Rgb([128, 128, 128])));
    }
    renderer.render(camera, &pose).map(|(image, _)| image).map_err(|e| e.to_string())
}

impl Probe {
    /// `steps` views every `step_m` along `plan` at `altitude_m`, each facing the plan's
    /// heading, the end frame at the plan's end, and with `candidates` a set of that many
    /// views per step (the closed loop's offsets, `spacing_m` apart).
    ///
    /// # Errors
    /// A view that cannot be rendered.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        map: &Orthophoto,
        renderer: &Renderer,
        camera: Camera,
        plan: Polyline,
        altitude_m: f64,
        steps: usize,
        step_m: f64,
        history_frames: usize,
        candidates: Option<(usize, f64)>,
    ) -> Result<Probe, String> {
        let mut frames = Vec::with_capacity(steps);
        let mut sets = Vec::new();
        for i in 0..steps {
            let (position, heading_deg) = plan.at(i as f64 * step_m);
            let image = view(renderer, map, &camera, Pose { position, altitude_m, heading_deg })?;
            frames.push((Arc::new(image), position, heading_deg));
            if let Some((count, spacing_m)) = candidates {
                let mut set = Vec::with_capacity(count);
                for (dx, dy) in candidate_offsets(count, spacing_m) {
                    let at = MapPoint::new(position.x_m + dx, position.y_m + dy);
                    let image = view(renderer, map, &camera, Pose { position: at, altitude_m, heading_deg })?;
                    set.push(Candidate { image: Arc::new(image), position: at, heading_deg });
                }
                sets.push(CandidateSet { route_id: 0, index: i as u32, candidates: set });
            }
        }
        let end = plan.vertices()[plan.vertices().len() - 1];
        let (_, last_heading) = plan.at(plan.length_m());
        let end_frame = view(renderer, map, &camera, Pose { position: end, altitude_m, heading_deg: last_heading })?;
        let crs = map.georef.crs_code.clone().unwrap_or_else(|| map.georef.crs_wkt.clone());
        Ok(Probe {
            camera,
            step_m,
            history_frames,
            altitude_m,
            plan: Arc::new(plan),
            crs,
            frames,
            end_frame: Arc::new(end_frame),
            candidates: sets,
        })
    }

    /// One probe flight on a fresh policy of `factory` (seeded by `seed`), on `track`;
    /// `ended` runs once the flight is over, before the policy is dropped (an external
    /// policy's folder, its stderr log among it, goes with it).
    ///
    /// # Errors
    /// The policy cannot be made.
    pub fn fly(
        &self,
        factory: &dyn PolicyFactory,
        track: Track,
        seed: u64,
        ended: &mut dyn FnMut(),
    ) -> Result<ProbeRun, PolicyError> {
        let mut policy = factory.create()?;
        let start = self.plan.vertices()[0];
        let end = self.plan.vertices()[self.plan.vertices().len() - 1];
        let briefing = Briefing {
            flight_id: 0,
            seed,
            route_id: 0,
            track,
            coordinates: (track == Track::Full).then(|| Coordinates {
                start,
                end,
                route: self.plan.clone(),
                crs: self.crs.clone(),
            }),
            end_frame: self.end_frame.clone(),
            camera: self.camera,
            nominal_altitude_m: self.altitude_m,
            step_m: self.step_m,
            history_frames: self.history_frames,
        };
        let started = Instant::now();
        let reset = policy.reset(&briefing);
        let reset_s = started.elapsed().as_secs_f64();
        let mut run = ProbeRun { reset_s, reset: reset.clone(), answers: Vec::new(), latencies_ms: Vec::new() };
        if reset.is_err() {
            policy.end_flight();
            ended();
            return Ok(run);
        }
        let origin = if track == Track::Full { MapPoint::new(0.0, 0.0) } else { start };
        let mut window: Vec<SeenFrame> = Vec::new();
        for (step, (image, position, heading_deg)) in self.frames.iter().enumerate() {
            window.push(SeenFrame {
                image: image.clone(),
                position_dr: MapPoint::new(position.x_m - origin.x_m, position.y_m - origin.y_m),
                heading_deg: *heading_deg,
                step: step as u32,
            });
            if window.len() > self.history_frames.max(1) {
                window.remove(0);
            }
            let observation = Observation {
                step: step as u32,
                frames: &window,
                candidates: self.candidates.get(step).filter(|_| factory.needs().candidates.is_some()),
                truth: factory.needs().truth.then_some(*position),
            };
            let started = Instant::now();
            let answer = policy.step(&observation);
            run.latencies_ms.push(started.elapsed().as_secs_f64() * 1e3);
            let failed = answer.is_err();
            run.answers.push(answer);
            if failed {
                break;
            }
        }
        policy.end_flight();
        ended();
        Ok(run)
    }
}
