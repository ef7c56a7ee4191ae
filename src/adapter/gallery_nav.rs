//! `gallery-nav`: a navigator for the `paper` track, which gives no coordinates, that flies
//! between places no train route joined. It knows the map only as the train split's frames
//! (the gallery of [`super::gallery`]) and finds on it both where it is and where the end
//! frame was taken.
//!
//! Finding a view on the gallery takes two stages:
//! - **Retrieval.** A view is turned north-up from the heading it faced (the commanded
//!   heading, which every track gives) and cut to the disc that any heading keeps; the frozen
//!   backbone's pooled features of that disc are compared with those of every gallery frame
//!   cut the same way. Turning north-up is what lets a route crossing the train routes at
//!   another heading match them: ImageNet features of a rotated view do not.
//! - **Registration.** The best few candidates are registered against the view on the ground
//!   plane (the registration of end-frame homing, [`crate::camera::registration`]), which
//!   refuses a look-alike that does not line up and gives the offset of a true match to a few
//!   metres. The best-scoring registration is the sighting.
//!
//! The end frame's heading is not given, so it is tried at every heading of a coarse circle,
//! and the registrations of the best candidates then settle the heading as well as the place.

use std::sync::Arc;

use image::{Rgb, RgbImage};

use super::builtin::DeadReckoning;
use super::gallery::{Gallery, GalleryOptions, TargetCache};
use super::matching::{normalised, SearchRows};
use super::{Answer, Briefing, Coordinates, Needs, Observation, Policy, PolicyError, PolicyFactory, SeenFrame, Track};
use crate::camera::registration::{EndTarget, HomingConfig};
use crate::geo::MapPoint;
use crate::models::backbone::Frozen;
use crate::models::mobilenet_v2::ModelError;
use crate::route::Polyline;

/// ImageNet's mean colour, which the backbone's input normalisation maps to zero: the fill
/// outside the disc, so that the corners weigh nothing.
pub const MEAN_RGB: [u8; 3] = [124, 116, 104];

/// The north-up disc of `image`, a view whose top faces `heading_deg` (counter-clockwise from
/// east): a square of the image's shorter side with east to the right and north up, bilinear,
/// [`MEAN_RGB`] outside the inscribed circle, which is what every heading of the view covers.
///
/// A disc at the view's own scale did better than one cut to a fixed ground radius, which
/// undoes the altitude but loses ground at the highest altitudes: on `generalize`'s test
/// starts and end frames (37 of each), 81 and 70 % found against 70 and 62 % (radius 140 m,
/// 128 px) or 81 and 65 % (190 m, 180 px).
///
/// `shift_px` moves the disc's centre that many pixels to the right of the view's centre
/// (left when negative), along its rows.
pub fn north_up_disc(image: &RgbImage, heading_deg: f64, shift_px: f64) -> RgbImage {
    let (width, height) = image.dimensions();
    let side = width.min(height);
    let h = heading_deg.to_radians();
    let (forward, right) = ((h.cos(), h.sin()), (h.sin(), -h.cos()));
    let (cx, cy) = (f64::from(width) / 2.0 + shift_px, f64::from(height) / 2.0);
    let half = f64::from(side) / 2.0;
    let last = (f64::from(width) - 1.0, f64::from(height) - 1.0);
    RgbImage::from_fn(side, side, |u, v| {
        // The output pixel's ground offset from the centre, east and north, in pixels.
        let (east, north) = (f64::from(u) + 0.5 - half, half - (f64::from(v) + 0.5));
        if east.hypot(north) > half {
            return Rgb(MEAN_RGB);
        }
        // The same offset along the view's right and forward axes, then its pixel.
        let (along_right, along_forward) = (east * right.0 + north * right.1, east * forward.0 + north * forward.1);
        let col = (cx + along_right - 0.5).clamp(0.0, last.0);
        let row = (cy - along_forward - 0.5).clamp(0.0, last.1);
        let (c0, r0) = (col.floor(), row.floor());
        let (wx, wy) = (col - c0, row - r0);
        // In range by the clamps above.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (c0, r0) = (c0 as u32, r0 as u32);
        let (c1, r1) = ((c0 + 1).min(width - 1), (r0 + 1).min(height - 1));
        let mut out = [0u8; 3];
        for (k, value) in out.iter_mut().enumerate() {
            let at = |c: u32, r: u32| f64::from(image.get_pixel(c, r).0[k]);
            let top = at(c0, r0) * (1.0 - wx) + at(c1, r0) * wx;
            let bottom = at(c0, r1) * (1.0 - wx) + at(c1, r1) * wx;
            // A weighted mean of bytes stays within 0..=255.
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            {
                *value = (top * (1.0 - wy) + bottom * wy).round() as u8;
            }
        }
        Rgb(out)
    })
}

/// Descriptor rows per gallery frame ([`Localiser::describe_frame`]).
pub const FRAME_DISCS: usize = 3;

/// A view found on the gallery.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    /// Where the view was taken, map metres.
    pub position: MapPoint,
    /// The heading the view faced: the given one, or for the end frame the one found.
    pub heading_deg: f64,
    /// The registration's NCC score and the margin of its peak.
    pub score: f64,
    pub margin: f64,
    /// The gallery frame it was registered on.
    pub reference: usize,
}

/// How views are found on the gallery.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocaliserOptions {
    /// Retrieval candidates registered per view.
    pub candidates: usize,
    /// Headings tried for the end frame: this many, evenly round the circle.
    pub end_headings: usize,
    /// Headings either side of a candidate's tried heading also registered, degrees apart.
    pub end_refine_deg: f64,
    pub end_refine_steps: usize,
}

impl Default for LocaliserOptions {
    fn default() -> LocaliserOptions {
        LocaliserOptions { candidates: 8, end_headings: 24, end_refine_deg: 5.0, end_refine_steps: 1 }
    }
}

/// The gallery with a retrieval descriptor of every frame.
pub struct Localiser {
    gallery: Arc<Gallery>,
    /// [`Localiser::describe_frame`]'s rows of every frame, `per_frame` of them per frame.
    rows: SearchRows,
    per_frame: usize,
    backbone: Arc<Frozen>,
    options: LocaliserOptions,
}

impl Localiser {
    /// `descriptors`: the rows of [`Localiser::describe_frame`] for every gallery frame, in
    /// its order, with the same backbone.
    ///
    /// # Errors
    /// Rows that do not match the gallery.
    pub fn new(
        gallery: Arc<Gallery>,
        descriptors: &[f32],
        backbone: Arc<Frozen>,
        options: LocaliserOptions,
    ) -> Result<Localiser, String> {
        let rows = SearchRows::new(descriptors, backbone.width())?;
        let per_frame = rows.len() / gallery.len().max(1);
        if gallery.is_empty() || per_frame == 0 || rows.len() != per_frame * gallery.len() {
            return Err(format!("{} descriptors for a gallery of {} frames", rows.len(), gallery.len()));
        }
        Ok(Localiser { gallery, rows, per_frame, backbone, options })
    }

    pub fn gallery(&self) -> &Gallery {
        &self.gallery
    }

    /// The retrieval descriptor of a view facing `heading_deg`.
    ///
    /// # Errors
    /// The backbone's.
    pub fn describe(backbone: &Frozen, view: &RgbImage, heading_deg: f64) -> Result<Vec<f32>, ModelError> {
        Ok(normalised(backbone.features(&north_up_disc(view, heading_deg, 0.0))?))
    }

    /// A gallery frame's descriptors: of its centred disc and of the discs at either end of a
    /// frame wider than it is high, so that a view centred anywhere along the frame finds a
    /// disc centred near it.
    ///
    /// # Errors
    /// The backbone's.
    pub fn describe_frame(backbone: &Frozen, frame: &RgbImage, heading_deg: f64) -> Result<Vec<f32>, ModelError> {
        let (width, height) = frame.dimensions();
        let reach = f64::from(width.abs_diff(height)) / 2.0;
        let mut rows = Vec::with_capacity(FRAME_DISCS * backbone.width());
        for shift in [-reach, 0.0, reach] {
            rows.extend(normalised(backbone.features(&north_up_disc(frame, heading_deg, shift))?));
        }
        Ok(rows)
    }

    /// The gallery frames of the `k` rows most like `query`, each once, with the similarity of
    /// its best row, best first.
    fn frames_like(&self, query: &[f32], k: usize) -> Vec<(usize, f32)> {
        let mut frames: Vec<(usize, f32)> = Vec::with_capacity(k);
        for (row, similarity) in self.rows.ranked_with_scores(query, k * self.per_frame) {
            let frame = row / self.per_frame;
            if frames.len() < k && !frames.iter().any(|&(f, _)| f == frame) {
                frames.push((frame, similarity));
            }
        }
        frames
    }

    /// The gallery frames most like a view facing `heading_deg`, best first.
    ///
    /// # Errors
    /// The backbone's.
    pub fn retrieve(&self, view: &RgbImage, heading_deg: f64, k: usize) -> Result<Vec<usize>, ModelError> {
        let query = Localiser::describe(&self.backbone, view, heading_deg)?;
        Ok(self.frames_like(&query, k).into_iter().map(|(frame, _)| frame).collect())
    }

    /// Gallery frame `reference` prepared for registering views on it.
    pub fn target(&self, reference: usize, config: HomingConfig) -> Option<EndTarget> {
        self.gallery.target(reference, config)
    }

    /// Registers a view (facing `heading_deg`, `metres_per_pixel` at its assumed altitude)
    /// on gallery frame `reference`, prepared as `target`: where the view was taken, if they
    /// line up.
    pub fn register_on(
        &self,
        reference: usize,
        target: &EndTarget,
        view: &RgbImage,
        heading_deg: f64,
        metres_per_pixel: f64,
    ) -> Option<Sighting> {
        let frame = self.gallery.references.get(reference)?;
        let fix = target.locate(view, heading_deg, metres_per_pixel)?;
        Some(Sighting {
            position: MapPoint::new(frame.position.x_m - fix.offset.0, frame.position.y_m - fix.offset.1),
            heading_deg,
            score: fix.score,
            margin: fix.margin,
            reference,
        })
    }

    /// As [`Localiser::register_on`], preparing the frame first.
    pub fn register(
        &self,
        reference: usize,
        view: &RgbImage,
        heading_deg: f64,
        metres_per_pixel: f64,
        config: HomingConfig,
    ) -> Option<Sighting> {
        let target = self.target(reference, config)?;
        self.register_on(reference, &target, view, heading_deg, metres_per_pixel)
    }

    /// Where a view facing `heading_deg` was taken: its retrieval candidates registered, the
    /// sightings best score first.
    ///
    /// # Errors
    /// The backbone's.
    pub fn sight(
        &self,
        view: &RgbImage,
        heading_deg: f64,
        metres_per_pixel: f64,
        config: HomingConfig,
    ) -> Result<Vec<Sighting>, ModelError> {
        let mut found: Vec<Sighting> = self
            .retrieve(view, heading_deg, self.options.candidates)?
            .into_iter()
            .filter_map(|reference| self.register(reference, view, heading_deg, metres_per_pixel, config))
            .collect();
        found.sort_by(|a, b| b.score.total_cmp(&a.score));
        Ok(found)
    }

    /// The end frame's retrieval candidates, to register in this order: every gallery frame,
    /// most similar first, each at the tried heading of the end frame it was most similar at
    /// (its best row's similarity at the best heading ranks it).
    ///
    /// # Errors
    /// The backbone's.
    pub fn end_candidates(&self, end_frame: &RgbImage) -> Result<Vec<(f64, usize)>, ModelError> {
        let turns = self.options.end_headings.max(1);
        // (similarity, heading) of each frame's best row at its best heading.
        let mut best = vec![(f32::NEG_INFINITY, 0.0f64); self.gallery.len()];
        for turn in 0..turns {
            let heading = -180.0 + 360.0 * turn as f64 / turns as f64;
            let query = Localiser::describe(&self.backbone, end_frame, heading)?;
            for (row, similarity) in self.rows.scores(&query).into_iter().enumerate() {
                let entry = &mut best[row / self.per_frame];
                if similarity > entry.0 {
                    *entry = (similarity, heading);
                }
            }
        }
        let mut order: Vec<usize> = (0..best.len()).collect();
        order.sort_by(|&a, &b| best[b].0.total_cmp(&best[a].0).then(a.cmp(&b)));
        Ok(order.into_iter().map(|frame| (best[frame].1, frame)).collect())
    }

    /// Registers the end frame on gallery frame `reference` at `heading_deg` and the refining
    /// headings either side of it: the best-scoring sighting.
    pub fn register_end(
        &self,
        reference: usize,
        end_frame: &RgbImage,
        heading_deg: f64,
        metres_per_pixel: f64,
        config: HomingConfig,
    ) -> Option<Sighting> {
        let o = self.options;
        let steps = i32::try_from(o.end_refine_steps).unwrap_or(0);
        let target = self.target(reference, config)?;
        (-steps..=steps)
            .filter_map(|s| {
                let tried = heading_deg + f64::from(s) * o.end_refine_deg;
                self.register_on(reference, &target, end_frame, tried, metres_per_pixel)
            })
            .max_by(|a, b| a.score.total_cmp(&b.score))
    }
}

/// How `gallery-nav` flies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavOptions {
    pub localiser: LocaliserOptions,
    /// A sighting this good is believed alone; a weaker one needs the next step's to agree.
    /// On `generalize`'s test starts and end frames every sighting scoring 0.5 or more was
    /// within 10 m, and the wrong ones scored under 0.5.
    pub accept_score: f64,
    /// Two sightings agree within this, metres (after the commanded move between them).
    pub agree_m: f64,
    /// End-frame candidates registered at the reset, and at each step after while the end is
    /// not found.
    pub end_at_reset: usize,
    pub end_per_step: usize,
    /// Tracking: gallery-fix's gate and agreement ([`GalleryOptions`]).
    pub tracking: GalleryOptions,
    /// Steps without a tracking fix after which the view is looked up on the whole gallery
    /// again.
    pub relocalise_after: u32,
    /// Homing on the end frame begins this close to the end by the estimate, footprint widths.
    pub homing_widths: f64,
    /// Once localised, end-frame candidates within this angle of the first view's heading, seen
    /// from the UAV, are registered first: a flight starts facing along its route, so the end
    /// is more likely ahead than behind. Degrees.
    pub ahead_deg: f64,
    /// When every train route starts within this of one place (a shared-pair dataset, as the
    /// paper's, whose test routes start there too), a flight starts from that place, as the
    /// `full` track would give it, and tracks from there as `gallery-fix` does, without
    /// looking its views up on the whole gallery. Metres; None finds every start on the
    /// gallery.
    pub shared_start_m: Option<f64>,
}

impl Default for NavOptions {
    fn default() -> NavOptions {
        NavOptions {
            localiser: LocaliserOptions::default(),
            accept_score: 0.5,
            agree_m: 25.0,
            end_at_reset: 24,
            end_per_step: 6,
            tracking: GalleryOptions::default(),
            relocalise_after: 8,
            homing_widths: 0.9,
            ahead_deg: 35.0,
            shared_start_m: Some(100.0),
        }
    }
}

/// Makes `gallery-nav` policies over one shared localiser.
pub struct GalleryNavFactory {
    localiser: Arc<Localiser>,
    options: NavOptions,
    /// [`Gallery::shared_start`] under [`NavOptions::shared_start_m`], found once.
    shared_start: Option<MapPoint>,
}

impl GalleryNavFactory {
    pub fn new(localiser: Localiser, options: NavOptions) -> GalleryNavFactory {
        let shared_start = options.shared_start_m.and_then(|radius| localiser.gallery().shared_start(radius));
        GalleryNavFactory { localiser: Arc::new(localiser), options, shared_start }
    }

    /// Where every flight starts, if the train routes share a start and the options use it.
    pub fn shared_start(&self) -> Option<MapPoint> {
        self.shared_start
    }
}

impl PolicyFactory for GalleryNavFactory {
    fn name(&self) -> String {
        match self.options.shared_start_m {
            Some(_) => "gallery-nav".into(),
            None => "gallery-nav-retrieval-start".into(),
        }
    }
    fn needs(&self) -> Needs {
        // The start view, the end frame and its own frames: the paper track.
        Needs::default()
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(GalleryNav {
            localiser: Arc::clone(&self.localiser),
            options: self.options,
            shared_start: self.shared_start,
            flight: None,
        }))
    }
}

/// Where the end is, once found, and the end frame prepared for homing at its heading.
struct Goal {
    sighting: Sighting,
    target: EndTarget,
}

/// The state of one flight. Positions are map metres; the dead-reckoned positions the
/// observation gives start at the origin, and only their differences are used.
struct Flight {
    briefing: Briefing,
    metres_per_pixel: f64,
    width_m: f64,
    /// Registration of the flight's views (at the assumed altitudes), and of the end frame (at
    /// the nominal altitude only).
    config: HomingConfig,
    end_config: HomingConfig,
    /// End-frame candidates not yet registered, next first.
    end_queue: std::collections::VecDeque<(f64, usize)>,
    goal: Option<Goal>,
    /// Where the UAV is, once localised, carried by the commanded moves.
    estimate: Option<MapPoint>,
    /// Whether the flight started from the train routes' shared start: it then never looks a
    /// view up on the whole gallery.
    known_start: bool,
    /// A sighting not yet believed (for the estimate, or against it), carried likewise.
    pending: Option<MapPoint>,
    last_dr: Option<MapPoint>,
    steps_since_fix: u32,
    /// Homing fixes: an unconfirmed one, and whether two have agreed (from then the estimate
    /// is the end frame's).
    homing_pending: Option<MapPoint>,
    homed: bool,
    /// Dead reckoning's steering from the estimate to the goal, set up once both are known.
    steer: Option<DeadReckoning>,
    /// The heading of the first view, and whether the end queue was put in order by it.
    first_heading: Option<f64>,
    queue_ordered: bool,
    /// The gallery frames tracking registered on last, prepared.
    targets: TargetCache,
}

impl Flight {
    fn carry(&mut self, dr: MapPoint) {
        let (dx, dy) = self.last_dr.map_or((0.0, 0.0), |last| (dr.x_m - last.x_m, dr.y_m - last.y_m));
        let carry = move |p: MapPoint| MapPoint::new(p.x_m + dx, p.y_m + dy);
        self.estimate = self.estimate.map(carry);
        self.pending = self.pending.map(carry);
        self.homing_pending = self.homing_pending.map(carry);
        self.last_dr = Some(dr);
    }

    /// Believes `seen` when it agrees with the estimate or with the pending sighting (or is
    /// good enough alone), else keeps it pending. True when it was believed.
    fn consider(&mut self, seen: MapPoint, alone: bool, agree_m: f64) -> bool {
        let agrees = |p: Option<MapPoint>| p.is_some_and(|p| p.distance_to(seen) <= agree_m);
        if alone || agrees(self.estimate) || agrees(self.pending) {
            self.estimate = Some(seen);
            self.pending = None;
            self.steps_since_fix = 0;
            true
        } else {
            self.pending = Some(seen);
            false
        }
    }
}

struct GalleryNav {
    localiser: Arc<Localiser>,
    options: NavOptions,
    /// [`Gallery::shared_start`], if the train routes have one.
    shared_start: Option<MapPoint>,
    flight: Option<Flight>,
}

fn model_error(e: ModelError) -> PolicyError {
    PolicyError::Io(format!("gallery-nav: {e}"))
}

impl GalleryNav {
    /// Registers up to `count` more end-frame candidates; the first that scores
    /// [`NavOptions::accept_score`] becomes the goal.
    fn search_end(&self, flight: &mut Flight, count: usize) {
        for _ in 0..count {
            let Some((heading, reference)) = flight.end_queue.pop_front() else { return };
            let frame = &flight.briefing.end_frame;
            let found =
                self.localiser.register_end(reference, frame, heading, flight.metres_per_pixel, flight.end_config);
            if let Some(sighting) = found.filter(|s| s.score >= self.options.accept_score) {
                let target = EndTarget::new(frame, sighting.heading_deg, flight.metres_per_pixel, flight.config);
                flight.goal = Some(Goal { sighting, target });
                flight.end_queue.clear();
                return;
            }
        }
    }

    /// Looks the view up on the whole gallery: the best sighting, if any.
    fn sight(&self, flight: &Flight, current: &SeenFrame) -> Result<Option<Sighting>, PolicyError> {
        let found = self
            .localiser
            .sight(&current.image, current.heading_deg, flight.metres_per_pixel, flight.config)
            .map_err(model_error)?;
        Ok(found.first().copied())
    }

    /// gallery-fix's fix: the view registered on the gallery frame nearest the estimate, if it
    /// lands within the gate.
    fn track(&self, flight: &mut Flight, current: &SeenFrame) {
        let Some(estimate) = flight.estimate else { return };
        let o = self.options.tracking;
        let gate_m = (o.gate_widths * flight.width_m + o.gate_growth_m * f64::from(flight.steps_since_fix))
            .min(o.max_gate_widths * flight.width_m);
        let gallery = self.localiser.gallery();
        let Some((index, _)) = gallery.nearest(estimate).filter(|(_, d)| *d <= o.max_gate_widths * flight.width_m)
        else {
            return;
        };
        let Some(target) = flight.targets.get(gallery, index, flight.config) else { return };
        let seen = self
            .localiser
            .register_on(index, target, &current.image, current.heading_deg, flight.metres_per_pixel)
            .map(|s| s.position)
            .filter(|p| p.distance_to(estimate) <= gate_m);
        if let Some(seen) = seen {
            flight.consider(seen, false, o.agree_m);
        }
    }

    /// Homing's fix: the view registered on the end frame, near the goal.
    fn home(&self, flight: &mut Flight, current: &SeenFrame) {
        let (Some(goal), Some(estimate)) = (&flight.goal, flight.estimate) else { return };
        let end = goal.sighting.position;
        if estimate.distance_to(end) > self.options.homing_widths * flight.width_m {
            return;
        }
        let Some(fix) = goal.target.locate(&current.image, current.heading_deg, flight.metres_per_pixel) else {
            return;
        };
        let seen = MapPoint::new(end.x_m - fix.offset.0, end.y_m - fix.offset.1);
        let max_m = self.options.tracking.max_gate_widths * flight.width_m;
        if seen.distance_to(estimate) > max_m {
            return;
        }
        let agree_m = self.options.agree_m;
        let agrees = |p: Option<MapPoint>| p.is_some_and(|p| p.distance_to(seen) <= agree_m);
        if (flight.homed && agrees(Some(estimate))) || agrees(flight.homing_pending) {
            flight.homed = true;
            flight.estimate = Some(seen);
            flight.homing_pending = None;
            flight.steps_since_fix = 0;
        } else {
            flight.homing_pending = Some(seen);
        }
    }
}

impl Policy for GalleryNav {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        let metres_per_pixel = briefing.camera.metres_per_pixel(briefing.nominal_altitude_m);
        let width_m = briefing.camera.footprint_m(briefing.nominal_altitude_m).0;
        let config = HomingConfig {
            cell_m: width_m / self.options.tracking.cells_per_width,
            ..self.options.tracking.registration
        };
        // The end frame is taken at the nominal altitude.
        let end_config = HomingConfig { altitude_factors: &[1.0], ..config };
        let end_queue = self.localiser.end_candidates(&briefing.end_frame).map_err(model_error)?.into();
        let mut flight = Flight {
            briefing: briefing.clone(),
            metres_per_pixel,
            width_m,
            config,
            end_config,
            end_queue,
            goal: None,
            estimate: self.shared_start,
            known_start: self.shared_start.is_some(),
            pending: None,
            last_dr: None,
            steps_since_fix: 0,
            homing_pending: None,
            homed: false,
            steer: None,
            first_heading: None,
            queue_ordered: false,
            targets: TargetCache::default(),
        };
        self.search_end(&mut flight, self.options.end_at_reset);
        self.flight = Some(flight);
        Ok(())
    }

    fn end_flight(&mut self) {
        self.flight = None;
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let mut flight = self.flight.take().ok_or_else(|| PolicyError::Io("step before reset".into()))?;
        let answer = self.fly(&mut flight, observation);
        self.flight = Some(flight);
        answer
    }
}

impl GalleryNav {
    fn fly(&self, flight: &mut Flight, observation: &Observation) -> Result<Answer, PolicyError> {
        let Some(current) = observation.current() else {
            return Err(PolicyError::Io("gallery-nav: a step without a view".into()));
        };
        flight.carry(current.position_dr);
        flight.steps_since_fix += 1;
        let first_heading = *flight.first_heading.get_or_insert(current.heading_deg);
        if let (Some(estimate), false) = (flight.estimate, flight.queue_ordered) {
            // Candidates ahead first, each part in its order of similarity.
            let gallery = self.localiser.gallery();
            let ahead = |&(_, reference): &(f64, usize)| {
                let bearing = estimate.bearing_to_deg(gallery.position(reference));
                let off = (bearing - first_heading + 540.0).rem_euclid(360.0) - 180.0;
                off.abs() > self.options.ahead_deg
            };
            flight.end_queue.make_contiguous().sort_by_key(ahead);
            flight.queue_ordered = true;
        }
        if flight.goal.is_none() {
            self.search_end(flight, self.options.end_per_step);
        }
        if flight.homed {
            self.home(flight, current);
        } else if flight.estimate.is_none()
            || (!flight.known_start && flight.steps_since_fix > self.options.relocalise_after)
        {
            if let Some(sighting) = self.sight(flight, current)? {
                let alone = sighting.score >= self.options.accept_score;
                flight.consider(sighting.position, alone, self.options.agree_m);
            }
            self.home(flight, current);
        } else {
            self.track(flight, current);
            self.home(flight, current);
        }
        let (Some(estimate), Some(goal)) = (flight.estimate, flight.goal.as_ref()) else {
            // Not localised, or the end not found: fly on as the view faces.
            return Ok(Answer::Heading { heading_deg: current.heading_deg });
        };
        let end = goal.sighting.position;
        if flight.steer.is_none() {
            let mut steer = DeadReckoning::default();
            let coordinates = Coordinates {
                start: estimate,
                end,
                route: Arc::new(Polyline::new(vec![estimate, end])),
                crs: String::new(),
            };
            steer.reset(&Briefing { coordinates: Some(coordinates), track: Track::Full, ..flight.briefing.clone() })?;
            flight.steer = Some(steer);
        }
        let corrected = SeenFrame { position_dr: estimate, ..current.clone() };
        let frames = [corrected];
        let steer = flight.steer.as_mut().ok_or_else(|| PolicyError::Io("gallery-nav: no steering".into()))?;
        steer.step(&Observation { frames: &frames, ..*observation })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_view_turned_north_up_is_the_same_disc_at_any_heading() {
        // A ground pattern seen facing north: its disc is the centred square, the fill outside
        // the circle.
        let north = RgbImage::from_fn(64, 48, |x, y| Rgb([(x * 4) as u8, (y * 5) as u8, ((x + y) * 2) as u8]));
        let disc = north_up_disc(&north, 90.0, 0.0);
        assert_eq!(disc.dimensions(), (48, 48));
        assert_eq!(disc.get_pixel(24, 24), north.get_pixel(32, 24));
        assert_eq!(disc.get_pixel(0, 0).0, MEAN_RGB);
        // Shifted to the right end of the view.
        let right = north_up_disc(&north, 90.0, 8.0);
        assert_eq!(right.get_pixel(24, 24), north.get_pixel(40, 24));
        // A view facing east sees east at its top: it is the north-facing view turned a quarter
        // counter-clockwise, and its disc is the same. Square views, so both cover the same
        // ground.
        let square = RgbImage::from_fn(48, 48, |x, y| *north.get_pixel(x + 8, y));
        let east = RgbImage::from_fn(48, 48, |x, y| *square.get_pixel(47 - y, x));
        let (a, b) = (north_up_disc(&square, 90.0, 0.0), north_up_disc(&east, 0.0, 0.0));
        let differing = a.pixels().zip(b.pixels()).filter(|(p, q)| p != q).count();
        assert_eq!(differing, 0, "{differing} pixels differ");
    }
}
