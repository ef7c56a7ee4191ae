//! V011: every picture shows the ground at its recorded pose. The map is rendered at the
//! frame's pose and at the poses of its route's previous and next frames, and the picture is
//! compared with each as a grey thumbnail (zero-mean normalised cross-correlation, which a
//! brightness or contrast change leaves intact). A frame fails when
//! - it resembles a neighbour's view more than its own (two pictures exchanged, a route
//!   re-exported out of order; for pictures that resemble some view at all, [`INFORMATIVE`]),
//!   or
//! - its similarity with its own view is below the floor of its kind: rendered frames
//!   without augmentation are re-rendered almost exactly ([`RENDERED_FLOOR`]); augmented
//!   copies keep the scene under their effect ([`augmented_floor`]), except fog, which can
//!   hide it entirely, so fog copies have the neighbour rule only.
//!
//! Real flight frames (a camera is not the orthophoto: another year, another sun) are judged
//! as well, by what an ingest gets wrong. A picture with too little texture of its own to be
//! placed ([`PLAIN_TEXTURE`]) is counted, not judged; the others have the neighbour rule, and
//! their route is judged as a whole ([`route_verdict`]): its pictures must resemble the views
//! at their recorded poses more than the views at [`perturbed_poses`] (the height a quarter
//! higher or a fifth lower, the position moved, the heading turned), and reach a floor, both
//! on the route's medians. A lens, height, heading or position read wrong is wrong at every
//! frame; another year's crops differ here and there.
//!
//! Both rules allow for how much of the picture its views do not explain, which is large on
//! low-texture maps (fields, lakes), where snow, rain or fog is most of what the picture shows:
//! - the neighbour must win by more than [`MARGIN`] plus [`NOISE_MARGIN`] times that
//!   unexplained share (`sqrt(1 - s^2)` of the picture's contrast, `s` the better similarity);
//! - below its floor, an augmented copy still passes when its view's pattern is in it at
//!   [`BURIED_GAIN`] of the view's contrast or more (the slope of picture on view, which an
//!   added effect leaves unchanged while it lowers the correlation) and its similarity is at
//!   least [`BURIED_FLOOR`]. Such copies are counted in the check's line.
//!
//! A flight picture is also registered against the map around its recorded pose (the
//! homing policy's ground-plane registration, [`register_route`]): the offset at which it
//! matches the map best. A route's pictures are registered together, on the mean of their
//! correlation surfaces (its GNSS error is the same at every frame, and frames too weak to place
//! alone add up); a route whose pictures match farther than [`misplaced_limit_m`] from their
//! recorded positions, by at least [`MISPLACED_GAIN`] of correlation, fails, named with the
//! offset and its direction (positions read from a GNSS that was off, or a map that is).
//! `validate --registration FILE` writes each route's offset and every flight frame's own (where
//! it alone is a confident match) as CSV.
//!
//! All frames, or a seeded sample (`validate --sample N`).

use std::collections::BTreeMap;
use std::time::Instant;

use rayon::prelude::*;

use super::need;
use crate::augment::Augmentation;
use crate::camera::registration::{EndTarget, HomingConfig, Surface, CELLS_PER_WIDTH};
use crate::camera::{Camera, Pose, Renderer};
use crate::dataset::manifest::sha256_file;
use crate::dataset::{FrameRecord, Source};
use crate::geo::{MapPoint, Orthophoto};
use crate::validate::{frame_label, Check, Context, Outcome, Thumbnail};

/// Least similarity of an unaugmented rendered frame with the map rendered at its pose.
pub const RENDERED_FLOOR: f64 = 0.95;
/// Least similarity of an augmented copy with its pose's view, per effect: `None` for fog,
/// whose densest draws leave nothing of the scene (similarity about 0 on `quick`). The others
/// kept at least 0.67 (snow) on `quick`'s 4870 frames.
pub fn augmented_floor(effect: Augmentation) -> Option<f64> {
    match effect {
        Augmentation::Fog => None,
        Augmentation::None => Some(RENDERED_FLOOR),
        Augmentation::Cutout | Augmentation::Rain | Augmentation::Snow | Augmentation::Bright => Some(0.5),
    }
}

/// The neighbour rule needs the picture to resemble some view at least this much: below it
/// (the densest fog) the picture tells nothing about where it was taken.
pub const INFORMATIVE: f64 = 0.3;
/// How much more a neighbour's view must resemble the picture than its own to fail it, at
/// the least (a picture its views explain entirely).
pub const MARGIN: f64 = 0.01;
/// What the margin grows by per unit of the picture's unexplained share `sqrt(1 - s^2)`. On
/// `nd`'s 46,890 frames, correct fog copies needed up to 0.104 (a neighbour's view ahead by
/// 0.09 at similarities near 0.5); twice that is taken.
pub const NOISE_MARGIN: f64 = 0.2;
/// Least slope of an augmented picture's grey on its view's grey for a copy below its floor
/// to pass as buried under its effect. Correct snow copies on `nd` keep 0.81 or more, rain
/// 0.39; a picture of another place has a slope of chance size (median 0.0 on `nd`).
pub const BURIED_GAIN: f64 = 0.35;
/// Least similarity of a copy passed as buried (the lowest correct one on `nd`: 0.247, snow).
pub const BURIED_FLOOR: f64 = 0.2;

/// Least median similarity of a flight route's pictures with their poses' views (a camera is
/// not the orthophoto: another season, another sun, parallax). Calibrated in
/// `benchmark/v011_flights.rs`.
pub const FLIGHT_FLOOR: f64 = 0.2;
/// How much more a perturbation's median similarity may exceed the own views' median on a
/// flight route before its poses are called wrong, at the least (pictures their views explain
/// entirely).
pub const ROUTE_MARGIN: f64 = 0.02;
/// What that margin grows by per unit of the pictures' unexplained share `sqrt(1 - s^2)` (`s`
/// the better median). Correct routes of `nd`'s 2015 imagery against its 2010 map had views
/// a quarter higher ahead by up to 0.09 at medians near 0.3 (where fields changed crops).
pub const ROUTE_NOISE_MARGIN: f64 = 0.1;
/// The least offset at which a flight route's pictures are misplaced, metres. A GNSS fix is good
/// to a few metres, but orthophotos are not: over `nd`, photos of the 2015 imagery registered
/// on the 2010 map sit a median 5 m and at the 95th percentile 16 m from their true positions
/// (docs/results/v011-flights.md), so a route is called misplaced from 20 m (UAV-VisLoc's
/// users report 24-48 m).
pub const MISPLACED_MIN_M: f64 = 20.0;
/// ... and, at coarse ground sampling, the least offset in frame pixels.
pub const MISPLACED_PIXELS: f64 = 6.0;

/// The offset beyond which a flight route's median registration says its positions are off,
/// metres, for frames of `metres_per_pixel`.
pub fn misplaced_limit_m(metres_per_pixel: f64) -> f64 {
    MISPLACED_MIN_M.max(MISPLACED_PIXELS * metres_per_pixel)
}

/// Where a flight picture matches the map best, relative to its recorded position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Registration {
    /// Map metres east and north of the recorded position.
    pub east_m: f64,
    pub north_m: f64,
    /// Normalised cross-correlation at the match.
    pub score: f64,
}

impl Registration {
    pub fn distance_m(&self) -> f64 {
        self.east_m.hypot(self.north_m)
    }
}

/// A grey thumbnail as the RGB image the registration reads.
fn grey_image(thumbnail: &Thumbnail) -> Option<image::RgbImage> {
    let rgb: Vec<u8> = thumbnail.grey.iter().flat_map(|&g| [g.round().clamp(0.0, 255.0) as u8; 3]).collect();
    image::RgbImage::from_raw(thumbnail.width, thumbnail.height, rgb)
}

/// The least gain of a route's registration peak over its pictures' match at their recorded
/// positions (mean NCC) for the peak to say they are elsewhere: below it, the pictures match the
/// map about as well everywhere near (plain fields, haze) and the peak is chance.
pub const MISPLACED_GAIN: f64 = 0.02;

/// A flight picture with the map's view at its recorded pose, as the registration takes them.
pub struct FlightView<'a> {
    pub picture: &'a Thumbnail,
    pub view: &'a Thumbnail,
    /// Both face it, degrees counter-clockwise from east.
    pub heading_deg: f64,
    /// Of the frame (not the thumbnail).
    pub metres_per_pixel: f64,
}

/// Where a route's pictures, together, match the map best relative to their recorded positions:
/// the peak of the mean of their NCC surfaces (a route's GNSS error is the same at every frame,
/// so frames too weak alone add up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteOffset {
    pub east_m: f64,
    pub north_m: f64,
    /// Mean NCC at the peak, and at the recorded positions (no shift).
    pub score: f64,
    pub at_zero: f64,
}

impl RouteOffset {
    pub fn distance_m(&self) -> f64 {
        self.east_m.hypot(self.north_m)
    }
}

/// Registers a route's pictures against the map's views at their recorded poses, on ground grids
/// of `cell_m` metres (the homing policy's registration, at thumbnail scale and one altitude):
/// each picture's own offset when it alone is a confident match, and the route's offset from the
/// mean of their surfaces (where at least half of them overlap), when there is one.
pub fn register_route(frames: &[FlightView], cell_m: f64) -> (Vec<Option<Registration>>, Option<RouteOffset>) {
    let config = HomingConfig { cell_m, altitude_factors: &[1.0], ..HomingConfig::default() };
    let thumb = f64::from(crate::validate::THUMBNAIL_FACTOR);
    let surfaces: Vec<Option<Surface>> = frames
        .iter()
        .map(|f| {
            let mpp = f.metres_per_pixel * thumb;
            let target = EndTarget::new(&grey_image(f.view)?, f.heading_deg, mpp, config);
            target.surface(&grey_image(f.picture)?, f.heading_deg, mpp)
        })
        .collect();
    // A surface's peak is the recorded position's offset from where the picture was taken.
    let own = surfaces
        .iter()
        .map(|surface| {
            let (offset, score, margin) = surface.as_ref()?.peak(config.exclusion_cells)?;
            (score >= config.min_score && margin >= config.min_margin).then_some(Registration {
                east_m: -offset.0,
                north_m: -offset.1,
                score,
            })
        })
        .collect();
    let defined: Vec<Surface> = surfaces.into_iter().flatten().collect();
    let route = Surface::mean(&defined, frames.len().div_ceil(2)).and_then(|mean| {
        let (offset, score, _) = mean.peak(config.exclusion_cells)?;
        Some(RouteOffset { east_m: -offset.0, north_m: -offset.1, score, at_zero: mean.at_zero()? })
    });
    (own, route)
}

/// The compass point of an offset east and north (`N`, `NNE`, ...), and its bearing, degrees.
pub fn compass(east_m: f64, north_m: f64) -> (&'static str, f64) {
    const POINTS: [&str; 16] =
        ["N", "NNE", "NE", "ENE", "E", "ESE", "SE", "SSE", "S", "SSW", "SW", "WSW", "W", "WNW", "NW", "NNW"];
    let bearing = east_m.atan2(north_m).to_degrees().rem_euclid(360.0);
    (POINTS[((bearing / 22.5).round() as usize) % 16], bearing)
}

/// Least texture ([`texture`]) of a flight frame's picture for it to be judged; below, it is
/// counted as too plain to place.
pub const PLAIN_TEXTURE: f64 = 3.0;

pub struct PicturesMatchPoses;

/// Zero-mean normalised cross-correlation of two thumbnails of one size; `None` when either is
/// flat (nothing to compare).
pub fn similarity(a: &[f32], b: &[f32]) -> Option<f64> {
    compare(a, b).map(|c| c.similarity)
}

/// A picture's thumbnail against a view's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Comparison {
    /// Zero-mean normalised cross-correlation.
    pub similarity: f64,
    /// Least-squares slope of the picture's grey on the view's: how strongly the view's
    /// pattern is in the picture, whatever else is added to it.
    pub gain: f64,
}

/// Compares a picture's thumbnail (`a`) with a view's (`b`); `None` when either is flat.
pub fn compare(a: &[f32], b: &[f32]) -> Option<Comparison> {
    let n = a.len().min(b.len()) as f64;
    if n == 0.0 {
        return None;
    }
    let mean = |v: &[f32]| v.iter().map(|x| f64::from(*x)).sum::<f64>() / n;
    let (ma, mb) = (mean(a), mean(b));
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (f64::from(*x) - ma, f64::from(*y) - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    (aa > 1e-6 * n && bb > 1e-6 * n).then(|| Comparison { similarity: ab / (aa * bb).sqrt(), gain: ab / bb })
}

/// What comparing one frame found.
struct Compared {
    own: Option<Comparison>,
    best_neighbour: Option<(f64, i32)>,
    /// Flight frames: the similarity with each perturbed pose's view, in [`perturbed_poses`]'
    /// order (`None`: a flat view).
    perturbed: Vec<(Perturbation, Option<f64>)>,
    /// The picture's own texture ([`texture`]).
    texture: f64,
    /// Flight frames: the map's view at the recorded pose, for the registration.
    view: Option<Thumbnail>,
}

/// A pose near a flight frame's recorded one, as a wrong ingest would have recorded it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Perturbation {
    /// The height times this (a wrong height, or a lens not allowed for).
    Height(f64),
    /// The position moved this far east and north, metres.
    Shift(f64, f64),
    /// The heading turned by this, degrees.
    Turn(f64),
}

impl Perturbation {
    pub fn describe(&self) -> String {
        match self {
            Perturbation::Height(k) => format!("{k}x its recorded height"),
            Perturbation::Shift(east, north) => {
                format!("{east:+.0} m east, {north:+.0} m north of its recorded position")
            }
            Perturbation::Turn(d) => format!("its recorded heading turned {d:+.0} deg"),
        }
    }
}

/// The poses a flight frame's picture is also compared at: its height a quarter higher and a
/// fifth lower (what a sea-level altitude taken as the height, or a lens not allowed for, does
/// to the scale), its position a quarter of the footprint's height away in each direction, its
/// heading 20 degrees either way (a yaw ignored). A correctly ingested picture resembles its own
/// view best.
pub fn perturbed_poses(camera: &Camera, pose: &Pose) -> Vec<(Perturbation, Pose)> {
    let step = camera.footprint_m(pose.altitude_m).1 / 4.0;
    let mut out = Vec::with_capacity(8);
    for k in [1.25, 0.8] {
        out.push((Perturbation::Height(k), Pose { altitude_m: pose.altitude_m * k, ..*pose }));
    }
    for (east, north) in [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)] {
        let position = MapPoint::new(pose.position.x_m + east, pose.position.y_m + north);
        out.push((Perturbation::Shift(east, north), Pose { position, ..*pose }));
    }
    for d in [20.0, -20.0] {
        out.push((Perturbation::Turn(d), Pose { heading_deg: pose.heading_deg + d, ..*pose }));
    }
    out
}

/// A picture's own texture: the standard deviation of its grey thumbnail, grey levels (0-255).
/// Fog, glare or a lens cap leave little; the ground's own pattern gives tens.
pub fn texture(grey: &[f32]) -> f64 {
    let n = grey.len().max(1) as f64;
    let mean = grey.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
    (grey.iter().map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// What the rules make of one frame's comparisons.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Verdict {
    Pass,
    /// An augmented copy below its floor, passed as buried under its effect.
    Buried,
    /// The neighbour's view (its similarity) resembles the picture more than its own.
    Neighbour(f64),
    /// Below the floor of its kind (the floor).
    Floor(f64),
    /// A flight frame whose picture has too little texture of its own to place.
    Plain,
}

/// Judges a frame from its similarity and gain with its own view, the best similarity with a
/// neighbour's view, and its floor (`None`: the neighbour rule only).
pub fn judge(own: Comparison, neighbour: Option<f64>, floor: Option<f64>, augmented: bool) -> Verdict {
    if let Some(neighbour) = neighbour {
        let unexplained = (1.0 - own.similarity.max(neighbour).powi(2)).max(0.0).sqrt();
        if neighbour >= INFORMATIVE && neighbour > own.similarity + MARGIN + NOISE_MARGIN * unexplained {
            return Verdict::Neighbour(neighbour);
        }
    }
    match floor {
        Some(floor) if own.similarity < floor => {
            if augmented && own.gain >= BURIED_GAIN && own.similarity >= BURIED_FLOOR {
                Verdict::Buried
            } else {
                Verdict::Floor(floor)
            }
        }
        _ => Verdict::Pass,
    }
}

/// Judges one flight frame: by its own texture first ([`PLAIN_TEXTURE`]), then by the neighbour
/// rule of rendered frames. Its pose is judged with its route's ([`route_verdict`]).
pub fn flight_frame_verdict(own: Comparison, neighbour: Option<f64>, texture: f64) -> Verdict {
    if texture < PLAIN_TEXTURE {
        return Verdict::Plain;
    }
    judge(own, neighbour, None, false)
}

/// What the pose rules make of a flight route's frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RouteVerdict {
    Pass,
    /// The pictures resemble the views at a perturbed pose (median similarity) more than at
    /// their own (median).
    Perturbed(Perturbation, f64, f64),
    /// The pictures' median similarity with their own views is below [`FLIGHT_FLOOR`].
    Floor(f64),
}

/// The median of a list of similarities; `None` when empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some(0.5 * (sorted[n / 2 - 1] + sorted[n / 2])),
    }
}

/// Judges a flight route's poses from its judged frames' similarities with their own views
/// (`own`) and with each perturbation's views. A wrong ingest (a lens, height, heading or
/// position misread) is wrong at every frame, while a camera's picture differs from another
/// year's map here and there: so the route's medians are compared, never a frame's alone. The
/// best perturbation must not beat the own views' median by more than [`ROUTE_MARGIN`] plus
/// [`ROUTE_NOISE_MARGIN`] times the unexplained share, and that median must reach
/// [`FLIGHT_FLOOR`].
pub fn route_verdict(own: &[f64], perturbed: &[(Perturbation, Vec<f64>)]) -> RouteVerdict {
    let Some(own_median) = median(own) else { return RouteVerdict::Pass };
    let best =
        perturbed.iter().filter_map(|(what, values)| Some((*what, median(values)?))).max_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((what, best)) = best {
        let unexplained = (1.0 - best.max(own_median).powi(2)).max(0.0).sqrt();
        if best > own_median + ROUTE_MARGIN + ROUTE_NOISE_MARGIN * unexplained {
            return RouteVerdict::Perturbed(what, best, own_median);
        }
    }
    if own_median < FLIGHT_FLOOR {
        return RouteVerdict::Floor(own_median);
    }
    RouteVerdict::Pass
}

impl Check for PicturesMatchPoses {
    fn code(&self) -> &'static str {
        "V011"
    }
    fn name(&self) -> &'static str {
        "pictures"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let thumbnails = need!(context.thumbnails, "frames table");
        let manifest = need!(context.manifest, "manifest");
        let map_path = context
            .options
            .map
            .clone()
            .or_else(|| manifest.source_map.locate())
            .unwrap_or_else(|| std::path::PathBuf::from(&manifest.source_map.path));
        if !map_path.exists() {
            return Outcome::Skip(format!(
                "the dataset's map {} is not there; pass --map with its path",
                map_path.display()
            ));
        }
        match sha256_file(&map_path) {
            Ok((sha, _)) if sha == manifest.source_map.sha256 => {}
            Ok((sha, _)) => {
                let line = format!(
                    "{}: sha256 {sha}, the manifest records {}: not the dataset's map",
                    map_path.display(),
                    manifest.source_map.sha256
                );
                return Outcome::Fail(line.clone(), vec![line]);
            }
            Err(e) => return Outcome::Skip(format!("{}: {e}", map_path.display())),
        }
        let map = match Orthophoto::open(&map_path, &manifest.source_map.open_options(None)).or_else(|_| {
            Orthophoto::open(&map_path, &manifest.source_map.open_options(manifest.source_map.crs_code.clone()))
        }) {
            Ok(map) => map,
            Err(e) => return Outcome::Skip(format!("{}: {e}", map_path.display())),
        };
        let renderer = Renderer::new(&map);
        let camera = manifest.preset.camera;
        let by_position: BTreeMap<(i32, i32), &FrameRecord> =
            frames.iter().map(|f| ((f.route_id, f.frame_index), f)).collect();
        let view = |f: &FrameRecord| -> Option<Thumbnail> {
            let pose = Pose { position: f.position, altitude_m: f.altitude_m, heading_deg: f.heading_deg };
            let (image, _) = renderer.render(&camera, &pose).ok()?;
            Some(Thumbnail::of_rgb(image.as_raw(), image.width(), image.height()))
        };
        let started = Instant::now();
        let compared: Vec<(usize, Compared)> = thumbnails
            .par_iter()
            .enumerate()
            .filter_map(|(i, t)| t.as_ref().map(|t| (i, t)))
            .map(|(i, picture)| {
                let f = &frames[i];
                let own_view = view(f);
                let own = own_view.as_ref().and_then(|v| compare(&picture.grey, &v.grey));
                let picture_texture = texture(&picture.grey);
                let best_neighbour = [f.frame_index - 1, f.frame_index + 1]
                    .iter()
                    .filter_map(|index| by_position.get(&(f.route_id, *index)))
                    .filter_map(|g| Some((view(g).and_then(|v| similarity(&picture.grey, &v.grey))?, g.frame_index)))
                    .max_by(|a, b| a.0.total_cmp(&b.0));
                let perturbed = match f.source {
                    Source::Flight => {
                        let pose = Pose { position: f.position, altitude_m: f.altitude_m, heading_deg: f.heading_deg };
                        perturbed_poses(&camera, &pose)
                            .into_iter()
                            .map(|(what, pose)| {
                                let view = renderer
                                    .render(&camera, &pose)
                                    .ok()
                                    .map(|(image, _)| Thumbnail::of_rgb(image.as_raw(), image.width(), image.height()));
                                (what, view.and_then(|v| similarity(&picture.grey, &v.grey)))
                            })
                            .collect()
                    }
                    Source::Rendered => Vec::new(),
                };
                let view = if f.source == Source::Flight { own_view } else { None };
                (i, Compared { own, best_neighbour, perturbed, texture: picture_texture, view })
            })
            .collect();
        let seconds = started.elapsed().as_secs_f64();

        let mut offenders = Vec::new();
        let mut lowest: BTreeMap<&'static str, f64> = BTreeMap::new();
        let (mut flat, mut hazy, mut buried, mut plain) = (0usize, 0usize, 0usize, 0usize);
        // Flight routes: their judged frames' own similarities and each perturbation's.
        type RouteSimilarities = (Vec<f64>, Vec<(Perturbation, Vec<f64>)>);
        let mut flight_routes: BTreeMap<i32, RouteSimilarities> = BTreeMap::new();
        // Flight routes: their judged frames (index into `compared`).
        let mut judged_frames: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
        for (k, (i, c)) in compared.iter().enumerate() {
            let f = &frames[*i];
            let Some(own) = c.own else {
                flat += 1;
                continue;
            };
            let kind = match (f.source, f.augmentation) {
                (Source::Flight, _) => "flight",
                (Source::Rendered, Augmentation::None) => "rendered",
                (Source::Rendered, _) => "augmented",
            };
            let entry = lowest
                .entry(if kind == "augmented" { f.augmentation.as_str() } else { kind })
                .or_insert(own.similarity);
            *entry = entry.min(own.similarity);
            let neighbour = c.best_neighbour.map(|(similarity, _)| similarity);
            let verdict = match f.source {
                Source::Rendered => {
                    if neighbour.is_some_and(|n| n.max(own.similarity) < INFORMATIVE) {
                        hazy += 1;
                    }
                    judge(own, neighbour, augmented_floor(f.augmentation), kind == "augmented")
                }
                Source::Flight => {
                    let verdict = flight_frame_verdict(own, neighbour, c.texture);
                    if verdict != Verdict::Plain {
                        let (owns, perturbed) = flight_routes.entry(f.route_id).or_insert_with(|| {
                            (Vec::new(), c.perturbed.iter().map(|(what, _)| (*what, Vec::new())).collect())
                        });
                        owns.push(own.similarity);
                        for ((_, values), (_, value)) in perturbed.iter_mut().zip(&c.perturbed) {
                            values.extend(*value);
                        }
                        judged_frames.entry(f.route_id).or_default().push(k);
                    }
                    verdict
                }
            };
            match verdict {
                Verdict::Pass => {}
                Verdict::Buried => buried += 1,
                Verdict::Plain => plain += 1,
                Verdict::Neighbour(neighbour) => {
                    let index = c.best_neighbour.map_or(f.frame_index, |(_, index)| index);
                    offenders.push(format!(
                        "{}: the picture resembles the view at frame {index} of its route ({neighbour:.3}) more than \
                         the view at its own pose ({:.3})",
                        frame_label(f),
                        own.similarity
                    ));
                }
                Verdict::Floor(floor) => offenders.push(format!(
                    "{}: the picture matches the map at its pose with similarity {:.3}, below {floor} for {kind} frames",
                    frame_label(f),
                    own.similarity
                )),
            }
        }
        for (route_id, (owns, perturbed)) in &flight_routes {
            match route_verdict(owns, perturbed) {
                RouteVerdict::Pass => {}
                RouteVerdict::Perturbed(what, best, own) => offenders.push(format!(
                    "flight route {route_id}: its {} pictures resemble the map at {} (median similarity {best:.3}) more \
                     than at their own poses ({own:.3}): its positions, heights, headings or lens were read wrong",
                    owns.len(),
                    what.describe()
                )),
                RouteVerdict::Floor(own) => offenders.push(format!(
                    "flight route {route_id}: its {} pictures match the map at their poses with median similarity \
                     {own:.3}, below {FLIGHT_FLOOR}: they are not of their poses",
                    owns.len()
                )),
            }
        }
        // Each flight route's registration.
        let registered: Vec<RoutePlacement> = judged_frames
            .par_iter()
            .map(|(route_id, members)| {
                let (indices, views): (Vec<usize>, Vec<FlightView>) = members
                    .iter()
                    .filter_map(|&k| {
                        let (i, c) = &compared[k];
                        let f = &frames[*i];
                        let view = FlightView {
                            picture: thumbnails[*i].as_ref()?,
                            view: c.view.as_ref()?,
                            heading_deg: f.heading_deg,
                            metres_per_pixel: camera.metres_per_pixel(f.altitude_m),
                        };
                        Some((*i, view))
                    })
                    .unzip();
                let altitudes: Vec<f64> = indices.iter().map(|i| frames[*i].altitude_m).collect();
                let altitude = median(&altitudes).unwrap_or(0.0);
                let (own, offset) = register_route(&views, camera.footprint_m(altitude).0 / CELLS_PER_WIDTH);
                let per_frame = indices.into_iter().zip(own).collect();
                RoutePlacement {
                    route_id: *route_id,
                    frames: per_frame,
                    offset,
                    metres_per_pixel: camera.metres_per_pixel(altitude),
                }
            })
            .collect();
        let mut route_offsets: Vec<(i32, f64)> = Vec::new();
        for RoutePlacement { route_id, frames: per_frame, offset, metres_per_pixel: mpp } in &registered {
            let Some(offset) = offset else { continue };
            let distance = offset.distance_m();
            route_offsets.push((*route_id, distance));
            let limit = misplaced_limit_m(*mpp);
            if distance > limit && offset.score - offset.at_zero >= MISPLACED_GAIN {
                let (point, bearing) = compass(offset.east_m, offset.north_m);
                let alone = per_frame.iter().filter(|(_, r)| r.is_some()).count();
                offenders.push(format!(
                    "flight route {route_id}: its pictures match the map {distance:.1} m {point} (bearing {bearing:.0} deg) \
                     of their recorded positions (mean NCC {:.3} there, {:.3} at their positions, over {} pictures; {alone} \
                     of them place themselves alone), beyond {limit:.0} m: its positions (or its map) are off",
                    offset.score,
                    offset.at_zero,
                    per_frame.len()
                ));
            }
        }
        if let Some(path) = &context.options.registration {
            if let Err(e) = write_registrations(path, frames, &registered) {
                offenders.push(format!("{}: the registrations could not be written: {e}", path.display()));
            }
        }
        let registered_note = match route_offsets.iter().max_by(|a, b| a.1.total_cmp(&b.1)) {
            Some((route, offset)) => format!(
                "; {} flight route(s) registered against the map, largest median offset {offset:.1} m (route {route})",
                route_offsets.len()
            ),
            None => String::new(),
        };
        let sample = match context.options.sample {
            Some(n) if n < frames.len() => format!("a seeded sample of {} of {} frames", compared.len(), frames.len()),
            _ => format!("all {} frames", compared.len()),
        };
        let lows: Vec<String> = lowest.iter().map(|(kind, v)| format!("{kind} {v:.3}")).collect();
        let rate = compared.len() as f64 / seconds.max(1e-9);
        crate::validate::conclude(
            offenders,
            format!(
                "{sample} match the map at their poses (lowest similarity: {}{}{}{}{}{}), {rate:.0} frames/s",
                if lows.is_empty() { "-".to_string() } else { lows.join(", ") },
                if flat > 0 { format!("; {flat} flat pictures not compared") } else { String::new() },
                if hazy > 0 { format!("; {hazy} too hazy to tell from their neighbours") } else { String::new() },
                if plain > 0 {
                    format!("; {plain} flight pictures too plain to place (texture below {PLAIN_TEXTURE})")
                } else {
                    String::new()
                },
                if buried > 0 {
                    format!("; {buried} augmented copies below their floor passed as buried under their effect")
                } else {
                    String::new()
                },
                registered_note
            ),
            "picture(s) or flight route(s) not of their poses",
        )
    }
}

/// A flight route's registration, as V011 judges and writes it.
struct RoutePlacement {
    route_id: i32,
    /// Its judged frames (index into the frames) with their own registrations.
    frames: Vec<(usize, Option<Registration>)>,
    offset: Option<RouteOffset>,
    /// Of its median frame.
    metres_per_pixel: f64,
}

/// Every judged flight frame's registration, and each route's, as CSV (a route's row has no
/// frame), written through a temporary file.
fn write_registrations(
    path: &std::path::Path,
    frames: &[FrameRecord],
    registered: &[RoutePlacement],
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut text = String::from("route_id,frame_index,frame_id,east_m,north_m,offset_m,score\n");
    for RoutePlacement { route_id, frames: per_frame, offset, .. } in registered {
        if let Some(o) = offset {
            let _ =
                writeln!(text, "{route_id},,,{:.2},{:.2},{:.2},{:.3}", o.east_m, o.north_m, o.distance_m(), o.score);
        }
        for (i, r) in per_frame {
            let f = &frames[*i];
            let _ = match r {
                Some(r) => writeln!(
                    text,
                    "{},{},{},{:.2},{:.2},{:.2},{:.3}",
                    f.route_id,
                    f.frame_index,
                    f.frame_id,
                    r.east_m,
                    r.north_m,
                    r.distance_m(),
                    r.score
                ),
                None => writeln!(text, "{},{},{},,,,", f.route_id, f.frame_index, f.frame_id),
            };
        }
    }
    let name = path.file_name().map_or("registrations".into(), |n| n.to_string_lossy().into_owned());
    let temporary = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    std::fs::write(&temporary, text)?;
    std::fs::rename(&temporary, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&temporary);
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn own(similarity: f64, gain: f64) -> Comparison {
        Comparison { similarity, gain }
    }

    #[test]
    fn the_gain_is_the_views_pattern_in_the_picture_whatever_is_added_to_it() {
        let view: Vec<f32> = (0..400).map(|i| ((i * 37) % 101) as f32).collect();
        // Half the view's contrast plus a pattern of its own that it does not share.
        let noise: Vec<f32> = (0..400).map(|i| if (i * 53) % 7 < 3 { 60.0 } else { 0.0 }).collect();
        let picture: Vec<f32> = view.iter().zip(&noise).map(|(v, n)| 0.5 * v + n + 10.0).collect();
        let c = compare(&picture, &view).unwrap();
        assert!((c.gain - 0.5).abs() < 0.1, "{c:?}");
        assert!(c.similarity < 0.8, "{c:?}");
    }

    #[test]
    fn the_rules_allow_for_what_the_views_do_not_explain_and_nothing_more() {
        // Two exchanged unaugmented pictures: the neighbour's view is the picture, its own
        // pose's view only overlaps it; even 0.03 apart that fails.
        assert_eq!(judge(own(0.97, 0.97), Some(1.0), Some(0.95), false), Verdict::Neighbour(1.0));
        // A fog copy on `nd` whose neighbour's view scores 0.09 higher at similarities near
        // 0.5: within what the unexplained 84 % of the picture can do by chance.
        assert_eq!(judge(own(0.46, 0.3), Some(0.545), None, true), Verdict::Pass);
        // The same gap in a picture its views explain (similarity 0.99) is not chance.
        assert_eq!(judge(own(0.90, 0.9), Some(0.99), Some(0.5), true), Verdict::Neighbour(0.99));
        // Snow over a field: the correlation falls below the floor, the view's pattern is
        // there at full strength.
        assert_eq!(judge(own(0.343, 0.81), Some(0.30), Some(0.5), true), Verdict::Buried);
        // A picture of another place, under snow or not: no gain, it fails its floor.
        assert_eq!(judge(own(0.25, 0.1), Some(0.2), Some(0.5), true), Verdict::Floor(0.5));
        assert_eq!(judge(own(0.1, 0.9), None, Some(0.5), true), Verdict::Floor(0.5));
        // Unaugmented frames are never passed as buried.
        assert_eq!(judge(own(0.9, 1.0), None, Some(0.95), false), Verdict::Floor(0.95));
    }

    #[test]
    fn a_flight_route_fails_when_its_pictures_resemble_a_perturbed_pose_or_nothing() {
        let higher = Perturbation::Height(1.25);
        let route = |own: f64, perturbed: f64| route_verdict(&[own; 9], &[(higher, vec![perturbed; 9])]);
        // Pictures their views explain: a lead of 0.03 is no chance.
        assert_eq!(route(0.95, 0.99), RouteVerdict::Perturbed(higher, 0.99, 0.95));
        assert_eq!(route(0.99, 0.95), RouteVerdict::Pass);
        // Another year's farmland (medians near 0.3): a lead of 0.09 is within chance; 0.2 is not.
        assert_eq!(route(0.29, 0.36), RouteVerdict::Pass);
        assert_eq!(route(0.24, 0.44), RouteVerdict::Perturbed(higher, 0.44, 0.24));
        // Nothing resembles the pictures: below the floor.
        assert_eq!(route(0.1, 0.05), RouteVerdict::Floor(0.1));
        // The medians, not single frames, decide.
        let own = [0.9, 0.9, 0.9, 0.9, 0.1];
        assert_eq!(route_verdict(&own, &[(higher, vec![0.5, 0.5, 0.5, 0.5, 0.99])]), RouteVerdict::Pass);
        assert_eq!(route_verdict(&[], &[]), RouteVerdict::Pass);
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), Some(2.5));
    }

    #[test]
    fn a_flight_picture_too_plain_to_place_is_counted_not_judged() {
        let flat_fog: Vec<f32> = (0..400).map(|i| 200.0 + (i % 3) as f32).collect();
        assert!(texture(&flat_fog) < PLAIN_TEXTURE);
        assert_eq!(flight_frame_verdict(own(0.0, 0.0), Some(0.9), texture(&flat_fog)), Verdict::Plain);
        let ground: Vec<f32> = (0..400).map(|i| ((i * 37) % 101) as f32).collect();
        assert!(texture(&ground) > 20.0);
        // A textured picture is held to the neighbour rule.
        assert_eq!(flight_frame_verdict(own(0.5, 0.5), Some(0.9), texture(&ground)), Verdict::Neighbour(0.9));
        assert_eq!(flight_frame_verdict(own(0.5, 0.5), Some(0.5), texture(&ground)), Verdict::Pass);
    }

    #[test]
    fn perturbed_poses_are_a_quarter_of_the_footprint_away() {
        let camera = Camera::paper();
        let pose = Pose { position: MapPoint::new(100.0, 200.0), altitude_m: 80.0, heading_deg: 10.0 };
        let poses = perturbed_poses(&camera, &pose);
        assert_eq!(poses.len(), 8);
        let step = camera.footprint_m(80.0).1 / 4.0;
        assert!(poses
            .iter()
            .any(|(what, p)| *what == Perturbation::Shift(0.0, step) && p.position.y_m == 200.0 + step));
        assert!(poses.iter().any(|(what, p)| *what == Perturbation::Height(0.8) && p.altitude_m == 64.0));
        assert!(poses.iter().any(|(what, p)| *what == Perturbation::Turn(-20.0) && p.heading_deg == -10.0));
    }

    #[test]
    fn similarity_ignores_brightness_and_contrast_and_sees_a_shift() {
        let a: Vec<f32> = (0..400).map(|i| ((i * 37) % 101) as f32).collect();
        let brighter: Vec<f32> = a.iter().map(|v| 0.5 * v + 80.0).collect();
        assert!((similarity(&a, &brighter).unwrap() - 1.0).abs() < 1e-9);
        let shifted: Vec<f32> = a.iter().cycle().skip(7).take(400).copied().collect();
        assert!(similarity(&a, &shifted).unwrap() < 0.5);
        assert_eq!(similarity(&a, &[3.0; 400]), None);
    }
}
