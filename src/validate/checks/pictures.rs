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
//!   hide it entirely. Fog and real flight frames have the neighbour rule only (a camera is
//!   not the orthophoto).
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
//! All frames, or a seeded sample (`validate --sample N`).

use std::collections::BTreeMap;
use std::time::Instant;

use rayon::prelude::*;

use super::need;
use crate::augment::Augmentation;
use crate::camera::{Pose, Renderer};
use crate::dataset::manifest::sha256_file;
use crate::dataset::{FrameRecord, Source};
use crate::geo::{OpenOptions, Orthophoto};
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
        let map = match Orthophoto::open(&map_path, &OpenOptions::default()).or_else(|_| {
            Orthophoto::open(&map_path, &OpenOptions { crs_override: manifest.source_map.crs_code.clone() })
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
                let own = view(f).and_then(|v| compare(&picture.grey, &v.grey));
                let best_neighbour = [f.frame_index - 1, f.frame_index + 1]
                    .iter()
                    .filter_map(|index| by_position.get(&(f.route_id, *index)))
                    .filter_map(|g| Some((view(g).and_then(|v| similarity(&picture.grey, &v.grey))?, g.frame_index)))
                    .max_by(|a, b| a.0.total_cmp(&b.0));
                (i, Compared { own, best_neighbour })
            })
            .collect();
        let seconds = started.elapsed().as_secs_f64();

        let mut offenders = Vec::new();
        let mut lowest: BTreeMap<&'static str, f64> = BTreeMap::new();
        let (mut flat, mut hazy, mut buried) = (0usize, 0usize, 0usize);
        for (i, c) in &compared {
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
            if neighbour.is_some_and(|n| n.max(own.similarity) < INFORMATIVE) {
                hazy += 1;
            }
            let floor = match f.source {
                Source::Rendered => augmented_floor(f.augmentation),
                Source::Flight => None,
            };
            let augmented = kind == "augmented";
            match judge(own, neighbour, floor, augmented) {
                Verdict::Pass => {}
                Verdict::Buried => buried += 1,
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
        let sample = match context.options.sample {
            Some(n) if n < frames.len() => format!("a seeded sample of {} of {} frames", compared.len(), frames.len()),
            _ => format!("all {} frames", compared.len()),
        };
        let lows: Vec<String> = lowest.iter().map(|(kind, v)| format!("{kind} {v:.3}")).collect();
        let rate = compared.len() as f64 / seconds.max(1e-9);
        crate::validate::conclude(
            offenders,
            format!(
                "{sample} match the map at their poses (lowest similarity: {}{}{}{}), {rate:.0} frames/s",
                if lows.is_empty() { "-".to_string() } else { lows.join(", ") },
                if flat > 0 { format!("; {flat} flat pictures not compared") } else { String::new() },
                if hazy > 0 { format!("; {hazy} too hazy to tell from their neighbours") } else { String::new() },
                if buried > 0 {
                    format!("; {buried} augmented copies below their floor passed as buried under their effect")
                } else {
                    String::new()
                }
            ),
            "picture(s) not of their pose",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::{compare, judge, similarity, Comparison, Verdict};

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
    fn similarity_ignores_brightness_and_contrast_and_sees_a_shift() {
        let a: Vec<f32> = (0..400).map(|i| ((i * 37) % 101) as f32).collect();
        let brighter: Vec<f32> = a.iter().map(|v| 0.5 * v + 80.0).collect();
        assert!((similarity(&a, &brighter).unwrap() - 1.0).abs() < 1e-9);
        let shifted: Vec<f32> = a.iter().cycle().skip(7).take(400).copied().collect();
        assert!(similarity(&a, &shifted).unwrap() < 0.5);
        assert_eq!(similarity(&a, &[3.0; 400]), None);
    }
}
