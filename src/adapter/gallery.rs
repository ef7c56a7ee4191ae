//! `gallery-fix`: a navigator for the `full` track that corrects dead reckoning with vision.
//! Its map is the train split: unaugmented frames with their recorded positions, headings and
//! altitudes (every [`GalleryOptions::every`]-th of a route, at half resolution). It never
//! sees a test route's frames.
//!
//! At each step the position estimate is carried by the commanded move. The current view is
//! then registered against the train frame nearest to the estimate (the ground-plane
//! registration of end-frame homing, [`crate::camera::registration`]), which gives where
//! that frame's centre lies from the view's, so where the view was taken. A fix is believed
//! as homing believes one: it must lie within a gate of the estimate that widens with every
//! step since the last accepted fix (the wind can have carried the UAV that far), and either
//! agree with the estimate or with the previous step's fix, so that a single look-alike does
//! not move it. The estimate then steers as `dead-reckoning` steers from its own: along the
//! planned route, then around the end point.

use std::path::Path;
use std::sync::Arc;

use image::RgbImage;
use indicatif::ProgressBar;
use rayon::prelude::*;

use super::builtin::DeadReckoning;
use super::{Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, SeenFrame, Track};
use crate::augment::Augmentation;
use crate::camera::registration::{EndTarget, HomingConfig};
use crate::camera::Camera;
use crate::dataset::{frames_file, tables, DatasetError, Split};
use crate::geo::MapPoint;

/// How the gallery is made and how fixes are believed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GalleryOptions {
    /// Keep every n-th frame of a train route (by frame index). Consecutive frames are a step
    /// (30 m) apart and a footprint is hundreds of metres wide, so most of them would overlap.
    pub every: i32,
    /// Gate around the estimate right after an accepted fix, footprint widths.
    pub gate_widths: f64,
    /// How much the gate widens per step without an accepted fix, metres (the strongest wind
    /// of the built-in scenarios carries the UAV up to 4 m per axis per step).
    pub gate_growth_m: f64,
    /// The widest gate, footprint widths.
    pub max_gate_widths: f64,
    /// A fix agrees with the estimate, or with the previous fix, within this, metres.
    pub agree_m: f64,
    /// Grid cells per footprint width of the registration.
    pub cells_per_width: f64,
    pub registration: HomingConfig,
}

impl Default for GalleryOptions {
    fn default() -> GalleryOptions {
        GalleryOptions {
            every: 4,
            gate_widths: 0.1,
            gate_growth_m: 6.0,
            max_gate_widths: 0.52,
            agree_m: 25.0,
            cells_per_width: 112.0,
            registration: HomingConfig::default(),
        }
    }
}

/// Why the gallery could not be made.
#[derive(Debug, thiserror::Error)]
pub enum GalleryError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{path}: frame_id {frame_id}: {reason}")]
    Picture { path: String, frame_id: i64, reason: String },
    #[error("{0}: no unaugmented train frames to make a gallery of")]
    Empty(String),
}

/// One train frame of the gallery.
pub(crate) struct Reference {
    pub(crate) position: MapPoint,
    pub(crate) heading_deg: f64,
    /// Ground size of a pixel of `image`, metres.
    pub(crate) metres_per_pixel: f64,
    pub(crate) image: RgbImage,
}

/// What [`Gallery::load_described`] computes from each kept frame (its encoded bytes, its
/// picture at full size and its recorded heading): a descriptor row, or why not.
pub type Describe<'a> = &'a (dyn Fn(&[u8], &RgbImage, f64) -> Result<Vec<f32>, String> + Sync);

/// The train split's frames that `gallery-fix` registers views against.
pub struct Gallery {
    pub(crate) references: Vec<Reference>,
    /// Where each unaugmented train route's first frame was taken, in the files' order.
    pub(crate) starts: Vec<MapPoint>,
}

impl Gallery {
    /// Reads the train split of `dataset`: every `options.every`-th unaugmented frame of each
    /// route, shrunk to half size.
    ///
    /// # Errors
    /// A missing or unreadable train frames file, a picture that does not decode, or no
    /// frame to keep.
    pub fn load(dataset: &Path, camera: &Camera, every: i32, progress: &ProgressBar) -> Result<Gallery, GalleryError> {
        Gallery::load_described(dataset, camera, every, None, progress).map(|(gallery, _)| gallery)
    }

    /// As [`Gallery::load`], and with `describe` each kept frame's descriptor, one row per
    /// reference in the gallery's order (none without).
    ///
    /// # Errors
    /// As [`Gallery::load`], and a frame `describe` refuses.
    pub fn load_described(
        dataset: &Path,
        camera: &Camera,
        every: i32,
        describe: Option<Describe<'_>>,
        progress: &ProgressBar,
    ) -> Result<(Gallery, Vec<f32>), GalleryError> {
        // A dataset's train frames file, or the one frames file of a 1.0.0 dataset.
        let parts: Vec<_> = crate::dataset::frame_parts(dataset)?
            .into_iter()
            .filter(|p| !p.ends_with(frames_file(Split::Test)))
            .collect();
        let mut rows = 0;
        for part in &parts {
            rows += tables::row_count(part)?;
        }
        progress.set_length(rows);
        let every = every.max(1);
        let mut references = Vec::new();
        let mut starts = Vec::new();
        let mut descriptors = Vec::new();
        for item in tables::frame_batches(&parts, None) {
            let (path, batch) = item?;
            let records = tables::frame_records(path, &batch)?;
            let images = tables::Columns::new(path, &batch).image_bytes()?;
            let kept: Vec<usize> = (0..records.len())
                .filter(|&i| {
                    let r = &records[i];
                    r.split == Split::Train && r.augmentation == Augmentation::None && r.frame_index % every == 0
                })
                .collect();
            starts.extend(kept.iter().map(|&i| &records[i]).filter(|r| r.frame_index == 0).map(|r| r.position));
            let decoded: Vec<Result<(Reference, Vec<f32>), GalleryError>> = kept
                .par_iter()
                .map(|&i| {
                    let record = &records[i];
                    let refused = |reason: String| GalleryError::Picture {
                        path: path.display().to_string(),
                        frame_id: record.frame_id,
                        reason,
                    };
                    let picture =
                        image::load_from_memory(images.value(i)).map_err(|e| refused(e.to_string()))?.to_rgb8();
                    let descriptor = match describe {
                        Some(describe) => describe(images.value(i), &picture, record.heading_deg).map_err(refused)?,
                        None => Vec::new(),
                    };
                    let (w, h) = ((picture.width() / 2).max(1), (picture.height() / 2).max(1));
                    let image = image::imageops::resize(&picture, w, h, image::imageops::FilterType::Triangle);
                    // The recorded altitude sets the frame's ground scale; the camera's width in
                    // pixels is the full frame's.
                    let metres_per_pixel = camera.footprint_m(record.altitude_m).0 / f64::from(w);
                    let reference = Reference {
                        position: record.position,
                        heading_deg: record.heading_deg,
                        metres_per_pixel,
                        image,
                    };
                    Ok((reference, descriptor))
                })
                .collect();
            for item in decoded {
                let (reference, descriptor) = item?;
                references.push(reference);
                descriptors.extend(descriptor);
            }
            progress.inc(records.len() as u64);
        }
        if references.is_empty() {
            return Err(GalleryError::Empty(dataset.display().to_string()));
        }
        Ok((Gallery { references, starts }, descriptors))
    }

    pub fn len(&self) -> usize {
        self.references.len()
    }

    pub fn is_empty(&self) -> bool {
        self.references.is_empty()
    }

    /// Gallery frame `index` prepared for registering views on it.
    pub(crate) fn target(&self, index: usize, config: HomingConfig) -> Option<EndTarget> {
        let frame = self.references.get(index)?;
        Some(EndTarget::new(&frame.image, frame.heading_deg, frame.metres_per_pixel, config))
    }

    /// Where gallery frame `index` was taken (the origin for an index out of range).
    pub fn position(&self, index: usize) -> MapPoint {
        self.references.get(index).map_or(MapPoint::new(0.0, 0.0), |r| r.position)
    }

    /// The one place every train route starts from, if they all start within `radius_m` of
    /// the mean of their starts (a shared-pair dataset, as the paper's): their mean.
    pub fn shared_start(&self, radius_m: f64) -> Option<MapPoint> {
        let n = self.starts.len();
        if n == 0 {
            return None;
        }
        let (x, y) = self.starts.iter().fold((0.0, 0.0), |(x, y), p| (x + p.x_m, y + p.y_m));
        let mean = MapPoint::new(x / n as f64, y / n as f64);
        self.starts.iter().all(|p| p.distance_to(mean) <= radius_m).then_some(mean)
    }

    /// The reference nearest to `point` (the first one on ties) and its distance.
    pub(crate) fn nearest(&self, point: MapPoint) -> Option<(usize, f64)> {
        self.references.iter().enumerate().map(|(i, r)| (i, r.position.distance_to(point))).reduce(|best, next| {
            if next.1 < best.1 {
                next
            } else {
                best
            }
        })
    }
}

/// Makes `gallery-fix` policies over one shared gallery.
pub struct GalleryFixFactory {
    gallery: Arc<Gallery>,
    options: GalleryOptions,
}

impl GalleryFixFactory {
    pub fn new(gallery: Gallery, options: GalleryOptions) -> GalleryFixFactory {
        GalleryFixFactory { gallery: Arc::new(gallery), options }
    }
}

impl PolicyFactory for GalleryFixFactory {
    fn name(&self) -> String {
        "gallery-fix".into()
    }
    fn needs(&self) -> Needs {
        // It flies the planned route from coordinates: the full track.
        Needs { track: Track::Full, ..Needs::default() }
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(GalleryFix {
            gallery: Arc::clone(&self.gallery),
            options: self.options,
            flight: None,
            targets: TargetCache::default(),
        }))
    }
}

/// Registration targets of the last few references used (a flight uses each for several
/// steps in a row).
const TARGETS_KEPT: usize = 4;

/// The gallery frames a flight registered on last, prepared, most recent last.
#[derive(Default)]
pub(crate) struct TargetCache {
    kept: Vec<(usize, f64, EndTarget)>,
}

impl TargetCache {
    /// Gallery frame `index` prepared with `config`: kept from before (at the same cell
    /// size), or prepared now in place of the least recently used. None for an index out of
    /// range.
    pub(crate) fn get(&mut self, gallery: &Gallery, index: usize, config: HomingConfig) -> Option<&EndTarget> {
        if let Some(at) = self.kept.iter().position(|(i, cell, _)| *i == index && *cell == config.cell_m) {
            let entry = self.kept.remove(at);
            self.kept.push(entry);
        } else {
            let target = gallery.target(index, config)?;
            if self.kept.len() >= TARGETS_KEPT {
                self.kept.remove(0);
            }
            self.kept.push((index, config.cell_m, target));
        }
        self.kept.last().map(|(_, _, target)| target)
    }
}

struct Flight {
    steer: DeadReckoning,
    /// Metres per pixel of the current view at the nominal altitude.
    metres_per_pixel: f64,
    width_m: f64,
    cell_m: f64,
    estimate: MapPoint,
    last_dr: Option<MapPoint>,
    /// The previous step's fix that did not agree with the estimate, carried to this step.
    pending: Option<MapPoint>,
    steps_since_fix: u32,
}

struct GalleryFix {
    gallery: Arc<Gallery>,
    options: GalleryOptions,
    flight: Option<Flight>,
    targets: TargetCache,
}

impl Policy for GalleryFix {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        let full = briefing.full()?;
        let mut steer = DeadReckoning::default();
        steer.reset(briefing)?;
        let width_m = briefing.camera.footprint_m(briefing.nominal_altitude_m).0;
        self.flight = Some(Flight {
            steer,
            metres_per_pixel: briefing.camera.metres_per_pixel(briefing.nominal_altitude_m),
            width_m,
            cell_m: width_m / self.options.cells_per_width,
            estimate: full.start,
            last_dr: None,
            pending: None,
            steps_since_fix: 0,
        });
        Ok(())
    }

    fn end_flight(&mut self) {
        self.flight = None;
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let options = self.options;
        let mut flight = self.flight.take().ok_or_else(|| PolicyError::Io("step before reset".into()))?;
        let Some(current) = observation.current() else {
            let answer = flight.steer.step(observation);
            self.flight = Some(flight);
            return answer;
        };
        let dr = current.position_dr;
        let (dx, dy) = flight.last_dr.map_or((0.0, 0.0), |last| (dr.x_m - last.x_m, dr.y_m - last.y_m));
        let carry = move |p: MapPoint| MapPoint::new(p.x_m + dx, p.y_m + dy);
        flight.pending = flight.pending.map(carry);
        flight.estimate = carry(flight.estimate);
        flight.last_dr = Some(dr);
        flight.steps_since_fix += 1;
        let gate_m = (options.gate_widths * flight.width_m + options.gate_growth_m * f64::from(flight.steps_since_fix))
            .min(options.max_gate_widths * flight.width_m);
        let near =
            self.gallery.nearest(flight.estimate).filter(|(_, d)| *d <= options.max_gate_widths * flight.width_m);
        if let Some((index, _)) = near {
            let reference_position = self.gallery.references[index].position;
            let config = HomingConfig { cell_m: flight.cell_m, ..options.registration };
            let fix = self
                .targets
                .get(&self.gallery, index, config)
                .and_then(|target| target.locate(&current.image, current.heading_deg, flight.metres_per_pixel));
            let seen = fix
                .map(|fix| MapPoint::new(reference_position.x_m - fix.offset.0, reference_position.y_m - fix.offset.1));
            if let Some(seen) = seen.filter(|p| p.distance_to(flight.estimate) <= gate_m) {
                let agrees = |p: Option<MapPoint>| p.is_some_and(|p| p.distance_to(seen) <= options.agree_m);
                if agrees(Some(flight.estimate)) || agrees(flight.pending) {
                    flight.estimate = seen;
                    flight.pending = None;
                    flight.steps_since_fix = 0;
                } else {
                    flight.pending = Some(seen);
                }
            }
        }
        // Steer as dead reckoning would from the estimate.
        let corrected = SeenFrame { position_dr: flight.estimate, ..current.clone() };
        let frames = [corrected];
        let answer = flight.steer.step(&Observation { frames: &frames, ..*observation });
        self.flight = Some(flight);
        answer
    }
}

#[cfg(test)]
mod tests {
    use image::RgbImage;

    use super::*;
    use crate::adapter::{steer_along, Coordinates};
    use crate::camera::registration::tests::texture_map;
    use crate::camera::{Pose, Renderer};
    use crate::route::Polyline;

    /// Flies a straight 1.2 km route east over the texture map in a wind of 4 m per step
    /// north, rendering each view, and returns the true track's largest distance from the
    /// route before the last step of it, and its closest approach to the end.
    fn fly(policy: &mut dyn Policy, renderer: &Renderer, camera: &Camera, altitude: f64) -> (f64, f64) {
        let (start, end) = (MapPoint::new(400.0, 1000.0), MapPoint::new(1600.0, 1000.0));
        let route = Polyline::new(vec![start, end]);
        let render = |p: MapPoint, heading: f64| {
            let pose = Pose { position: p, altitude_m: altitude, heading_deg: heading };
            Arc::new(renderer.render(camera, &pose).map(|(image, _)| image).unwrap())
        };
        let briefing = Briefing {
            flight_id: 0,
            seed: 0,
            route_id: 0,
            track: Track::Full,
            coordinates: Some(Coordinates { start, end, route: Arc::new(route.clone()), crs: String::new() }),
            end_frame: render(end, 0.0),
            camera: *camera,
            nominal_altitude_m: altitude,
            step_m: 30.0,
            history_frames: 1,
        };
        policy.reset(&briefing).unwrap();
        let (mut dr, mut truth, mut heading) = (start, start, 0.0);
        let (mut off_route, mut closest): (f64, f64) = (0.0, f64::INFINITY);
        for step in 0..45 {
            let frames = [SeenFrame { image: render(truth, heading), position_dr: dr, heading_deg: heading, step }];
            let observation = Observation { step, frames: &frames, candidates: None, truth: None };
            heading = match policy.step(&observation).unwrap() {
                Answer::Heading { heading_deg } => heading_deg,
                Answer::Position { position } => steer_along(&route, end, position, 30.0),
            };
            dr = dr.offset(heading, 30.0);
            let moved = truth.offset(heading, 30.0);
            truth = MapPoint::new(moved.x_m, moved.y_m + 4.0);
            if truth.x_m < end.x_m - 30.0 {
                off_route = off_route.max((truth.y_m - 1000.0).abs());
            }
            closest = closest.min(truth.distance_to(end));
        }
        (off_route, closest)
    }

    #[test]
    fn fixes_on_train_frames_hold_the_route_that_dead_reckoning_drifts_off() {
        let renderer = Renderer::new(&texture_map());
        let camera = Camera::paper();
        let altitude = 150.0;
        // Train frames every 60 m along a route 40 m south of the flown one, facing east.
        let references = (0..24)
            .map(|i| {
                let position = MapPoint::new(340.0 + 60.0 * f64::from(i), 960.0);
                let pose = Pose { position, altitude_m: altitude, heading_deg: 0.0 };
                let full = renderer.render(&camera, &pose).unwrap().0;
                let image = image::imageops::resize(&full, 160, 90, image::imageops::FilterType::Triangle);
                Reference {
                    position,
                    heading_deg: 0.0,
                    metres_per_pixel: camera.footprint_m(altitude).0 / 160.0,
                    image,
                }
            })
            .collect();
        let factory = GalleryFixFactory::new(Gallery { references, starts: Vec::new() }, GalleryOptions::default());
        let (off_route, from_end) = fly(factory.create().unwrap().as_mut(), &renderer, &camera, altitude);
        assert!(off_route < 10.0, "gallery-fix: {off_route:.1} m off the route");
        assert!(from_end < 25.0, "gallery-fix: {from_end:.1} m from the end at the closest");
        // Dead reckoning alone ends 45 steps x 4 m north of the route.
        let (off_route, _) = fly(&mut DeadReckoning::default(), &renderer, &camera, altitude);
        assert!(off_route > 150.0, "dead reckoning: {off_route:.1} m off the route");
        // Nothing to register against (a gallery far away): dead reckoning's track.
        let far = Reference {
            position: MapPoint::new(100.0, 100.0),
            heading_deg: 0.0,
            metres_per_pixel: 1.0,
            image: RgbImage::new(160, 90),
        };
        let factory =
            GalleryFixFactory::new(Gallery { references: vec![far], starts: Vec::new() }, GalleryOptions::default());
        let (alone, _) = fly(factory.create().unwrap().as_mut(), &renderer, &camera, altitude);
        assert!((alone - off_route).abs() < 1e-9, "{alone} against {off_route}");
    }

    #[test]
    fn routes_that_all_start_at_one_place_share_their_start_and_spread_ones_do_not() {
        let at = |points: &[(f64, f64)]| Gallery {
            references: Vec::new(),
            starts: points.iter().map(|&(x, y)| MapPoint::new(x, y)).collect(),
        };
        let shared = at(&[(1000.0, 2000.0), (1020.0, 2000.0), (1010.0, 2030.0)]).shared_start(100.0);
        let start = shared.expect("three starts within 30 m of each other");
        assert!(start.distance_to(MapPoint::new(1010.0, 2010.0)) < 1e-9);
        // One route of its own start is enough to make the place no one's.
        assert!(at(&[(1000.0, 2000.0), (1020.0, 2000.0), (1010.0, 2500.0)]).shared_start(100.0).is_none());
        assert!(at(&[]).shared_start(100.0).is_none());
    }
}
