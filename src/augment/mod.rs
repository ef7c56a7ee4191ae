//! Image effects equivalent to the imgaug 0.4.0 augmenters the paper used: `Cutout`, `Rain`,
//! `Snowflakes` (here `snow`), `Fog` and `imgcorruptlike.Brightness` (here `bright`), each with
//! imgaug's default parameters, every parameter overridable, every draw from an explicit seed.
//!
//! Equivalence is statistical, checked by `../shared/tools/augment_stats.py` against imgaug's
//! own outputs; the algorithms are ports of imgaug's, not fits to the statistics. An
//! [`Pipeline`] describes a composition (one of, sequence, with probability) in config.

pub mod brightness;
pub mod cutout;
pub mod filters;
pub mod fog;
pub mod io;
pub mod particles;
pub mod tag;

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

pub use brightness::BrightParams;
pub use cutout::CutoutParams;
pub use fog::FogParams;
pub use particles::{RainParams, SnowParams};
pub use tag::Augmentation;

/// Errors of configuring or applying an effect.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AugmentError {
    #[error("unknown augmentation kind `{0}` (known: cutout, rain, snow, fog, bright)")]
    UnknownKind(String),
    #[error("{kind}: parameter `{name}`: {reason}")]
    Parameter { kind: String, name: String, reason: String },
    #[error("{kind}: parameters: {reason}")]
    Parameters { kind: String, reason: String },
    #[error("image of {width}x{height} px is empty")]
    EmptyImage { width: u32, height: u32 },
    #[error("draws made for {}x{} px applied to an image of {}x{} px", drawn.0, drawn.1, image.0, image.1)]
    SizeMismatch { drawn: (u32, u32), image: (u32, u32) },
    #[error("pipeline: {0}")]
    Pipeline(String),
}

pub use crate::seeding::Range;

/// Checks a parameter range of an effect.
///
/// # Errors
/// Non-finite, reversed, or outside `[lo, hi]`.
pub fn check_range(range: &Range, kind: &str, name: &str, lo: f64, hi: f64) -> Result<(), AugmentError> {
    if range.within(lo, hi) {
        Ok(())
    } else {
        Err(AugmentError::Parameter {
            kind: kind.into(),
            name: name.into(),
            reason: format!("{}..{} must lie within {lo}..{hi}, min <= max", range.min, range.max),
        })
    }
}

/// One effect with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Effect {
    Cutout(CutoutParams),
    Rain(RainParams),
    Snow(SnowParams),
    Fog(FogParams),
    Bright(BrightParams),
}

impl Effect {
    /// The effect of a kind with imgaug's default parameters.
    ///
    /// # Errors
    /// [`AugmentError::UnknownKind`] for `none` or an unknown name.
    pub fn default_for(kind: &str) -> Result<Effect, AugmentError> {
        match kind {
            "cutout" => Ok(Effect::Cutout(CutoutParams::default())),
            "rain" => Ok(Effect::Rain(RainParams::default())),
            "snow" => Ok(Effect::Snow(SnowParams::default())),
            "fog" => Ok(Effect::Fog(FogParams::default())),
            "bright" => Ok(Effect::Bright(BrightParams::default())),
            other => Err(AugmentError::UnknownKind(other.to_string())),
        }
    }

    /// The effect of a kind with some parameters overridden by a JSON object, e.g.
    /// `{"density": {"min": 0.05, "max": 0.1}}`; unknown names are refused.
    ///
    /// # Errors
    /// Unknown kind, unknown or malformed parameter, value out of range.
    pub fn with_overrides(kind: &str, overrides: &serde_json::Value) -> Result<Effect, AugmentError> {
        let mut value = serde_json::to_value(Effect::default_for(kind)?)
            .map_err(|e| AugmentError::Parameters { kind: kind.into(), reason: e.to_string() })?;
        let (Some(target), Some(source)) = (value.as_object_mut(), overrides.as_object()) else {
            return Err(AugmentError::Parameters {
                kind: kind.into(),
                reason: "overrides must be a JSON object".into(),
            });
        };
        for (name, v) in source {
            if name == "kind" || !target.contains_key(name) {
                return Err(AugmentError::Parameter {
                    kind: kind.into(),
                    name: name.clone(),
                    reason: "unknown parameter".into(),
                });
            }
            target.insert(name.clone(), v.clone());
        }
        let effect: Effect = serde_json::from_value(value)
            .map_err(|e| AugmentError::Parameters { kind: kind.into(), reason: e.to_string() })?;
        effect.validate()?;
        Ok(effect)
    }

    /// The dataset tag of this effect.
    pub fn tag(&self) -> Augmentation {
        match self {
            Effect::Cutout(_) => Augmentation::Cutout,
            Effect::Rain(_) => Augmentation::Rain,
            Effect::Snow(_) => Augmentation::Snow,
            Effect::Fog(_) => Augmentation::Fog,
            Effect::Bright(_) => Augmentation::Bright,
        }
    }

    /// # Errors
    /// A parameter out of range.
    pub fn validate(&self) -> Result<(), AugmentError> {
        match self {
            Effect::Cutout(p) => p.validate(),
            Effect::Rain(p) => p.validate(),
            Effect::Snow(p) => p.validate(),
            Effect::Fog(p) => p.validate(),
            Effect::Bright(p) => p.validate(),
        }
    }

    /// Applies the effect in place: [`Effect::draw`] for the image's size, then
    /// [`Drawn::apply`].
    ///
    /// # Errors
    /// An empty image.
    pub fn apply(&self, image: &mut RgbImage, rng: &mut impl Rng) -> Result<(), AugmentError> {
        self.draw(image.width(), image.height(), rng)?.apply(image)
    }

    /// Every random draw of the effect for one image of `width` x `height` px, and all that
    /// follows from the draws alone (particle planes, cloud fields, tables): none depends on
    /// the image's pixels, so they can be made before the image exists, on another thread.
    /// The draws take from `rng` exactly what [`Effect::apply`] takes.
    ///
    /// # Errors
    /// An empty image size.
    pub fn draw(&self, width: u32, height: u32, rng: &mut impl Rng) -> Result<Drawn, AugmentError> {
        if width == 0 || height == 0 {
            return Err(AugmentError::EmptyImage { width, height });
        }
        let kind = match self {
            Effect::Cutout(p) => DrawnKind::Cutout(cutout::draw(width, height, p, rng)),
            Effect::Rain(p) => DrawnKind::Particles(particles::draw_rain(width, height, p, rng)),
            Effect::Snow(p) => DrawnKind::Particles(particles::draw_snow(width, height, p, rng)),
            Effect::Fog(p) => DrawnKind::Fog(fog::draw(width, height, p, rng)),
            Effect::Bright(p) => DrawnKind::Bright(brightness::draw(p, rng)),
        };
        Ok(Drawn { width, height, kind })
    }
}

/// An effect's draws for one image (from [`Effect::draw`]): what is left is to blend them
/// over the image, which draws nothing.
#[derive(Debug, Clone)]
pub struct Drawn {
    width: u32,
    height: u32,
    kind: DrawnKind,
}

#[derive(Debug, Clone)]
enum DrawnKind {
    Cutout(cutout::CutoutDraw),
    Particles(particles::ParticleDraw),
    Fog(fog::FogDraw),
    Bright(brightness::BrightDraw),
}

impl Drawn {
    /// Blends the draws over `image` in place.
    ///
    /// # Errors
    /// An image of another size than the draws were made for.
    pub fn apply(&self, image: &mut RgbImage) -> Result<(), AugmentError> {
        if (image.width(), image.height()) != (self.width, self.height) {
            return Err(AugmentError::SizeMismatch {
                drawn: (self.width, self.height),
                image: (image.width(), image.height()),
            });
        }
        match &self.kind {
            DrawnKind::Cutout(d) => d.apply(image),
            DrawnKind::Particles(d) => d.apply(image),
            DrawnKind::Fog(d) => d.apply(image),
            DrawnKind::Bright(d) => d.apply(image),
        }
        Ok(())
    }
}

/// A composition of effects, as a scenario or preset names it in config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Pipeline {
    /// One effect.
    Effect(Effect),
    /// One of the choices, uniformly.
    OneOf(Vec<Pipeline>),
    /// Every step in order.
    Sequence(Vec<Pipeline>),
    /// `then` with probability `p`, else nothing.
    Sometimes { p: f64, then: Box<Pipeline> },
}

impl Pipeline {
    /// # Errors
    /// An empty choice, a probability outside [0, 1], an invalid effect.
    pub fn validate(&self) -> Result<(), AugmentError> {
        match self {
            Pipeline::Effect(e) => e.validate(),
            Pipeline::OneOf(choices) if choices.is_empty() => {
                Err(AugmentError::Pipeline("one_of needs a choice".into()))
            }
            Pipeline::OneOf(items) | Pipeline::Sequence(items) => items.iter().try_for_each(Pipeline::validate),
            Pipeline::Sometimes { p, then } => {
                if !(p.is_finite() && (0.0..=1.0).contains(p)) {
                    return Err(AugmentError::Pipeline(format!("sometimes: p {p} must be in [0, 1]")));
                }
                then.validate()
            }
        }
    }

    /// Applies the pipeline in place; returns the effects applied, in order.
    ///
    /// # Errors
    /// As [`Effect::apply`].
    pub fn apply(&self, image: &mut RgbImage, rng: &mut impl Rng) -> Result<Vec<Augmentation>, AugmentError> {
        let mut applied = Vec::new();
        self.apply_into(image, rng, &mut applied)?;
        Ok(applied)
    }

    fn apply_into(
        &self,
        image: &mut RgbImage,
        rng: &mut impl Rng,
        applied: &mut Vec<Augmentation>,
    ) -> Result<(), AugmentError> {
        match self {
            Pipeline::Effect(e) => {
                e.apply(image, rng)?;
                applied.push(e.tag());
            }
            Pipeline::OneOf(choices) => {
                let i = rng.random_range(0..choices.len().max(1));
                if let Some(choice) = choices.get(i) {
                    choice.apply_into(image, rng, applied)?;
                }
            }
            Pipeline::Sequence(steps) => {
                for step in steps {
                    step.apply_into(image, rng, applied)?;
                }
            }
            Pipeline::Sometimes { p, then } => {
                if rng.random::<f64>() < *p {
                    then.apply_into(image, rng, applied)?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeding::{stream, Purpose};

    fn grey() -> RgbImage {
        RgbImage::from_fn(64, 36, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 90]))
    }

    #[test]
    fn every_kind_changes_the_image_reproducibly() {
        for kind in ["cutout", "rain", "snow", "fog", "bright"] {
            let effect = Effect::default_for(kind).unwrap();
            let (mut a, mut b) = (grey(), grey());
            effect.apply(&mut a, &mut stream(4, Purpose::Augment, 0)).unwrap();
            effect.apply(&mut b, &mut stream(4, Purpose::Augment, 0)).unwrap();
            assert_eq!(a, b, "{kind} is seeded");
            assert_ne!(a, grey(), "{kind} changes pixels");
        }
    }

    #[test]
    fn overrides_are_checked() {
        let e = Effect::with_overrides("rain", &serde_json::json!({"density": {"min": 0.05, "max": 0.1}})).unwrap();
        let Effect::Rain(p) = e else { panic!() };
        assert_eq!(p.density, Range::new(0.05, 0.1));
        assert!(matches!(
            Effect::with_overrides("rain", &serde_json::json!({"dennsity": 1})),
            Err(AugmentError::Parameter { .. })
        ));
        assert!(Effect::with_overrides("fog", &serde_json::json!({"alpha_min": {"min": 0.5, "max": 2.0}})).is_err());
        assert!(Effect::with_overrides("bright", &serde_json::json!({"severity": [0, 9]})).is_err());
        assert!(matches!(Effect::default_for("hail"), Err(AugmentError::UnknownKind(_))));
    }

    #[test]
    fn pipeline_config_round_trips_and_applies() {
        let text = r#"{"sequence": [{"sometimes": {"p": 1.0, "then": {"effect": {"kind": "cutout"}}}},
                       {"one_of": [{"effect": {"kind": "fog"}}, {"effect": {"kind": "bright", "severity": [2, 2]}}]}]}"#;
        let pipeline: Pipeline = serde_json::from_str(text).unwrap();
        pipeline.validate().unwrap();
        let mut image = grey();
        let applied = pipeline.apply(&mut image, &mut stream(1, Purpose::Augment, 0)).unwrap();
        assert_eq!(applied.len(), 2);
        assert_eq!(applied[0], Augmentation::Cutout);
        let bad: Pipeline = serde_json::from_str(r#"{"sometimes": {"p": 2.0, "then": {"one_of": []}}}"#).unwrap();
        assert!(bad.validate().is_err());
    }

    #[test]
    fn draws_made_first_and_applied_later_equal_the_effect_applied_at_once() {
        for kind in ["cutout", "rain", "snow", "fog", "bright"] {
            let effect = Effect::default_for(kind).unwrap();
            let (mut at_once, mut later) = (stream(6, Purpose::Augment, 0), stream(6, Purpose::Augment, 0));
            // Two images in a row from one stream: the second starts where the first's draws left it.
            let drawn: Vec<Drawn> = (0..2).map(|_| effect.draw(64, 36, &mut later).unwrap()).collect();
            for (i, d) in drawn.iter().enumerate() {
                let (mut a, mut b) = (grey(), grey());
                effect.apply(&mut a, &mut at_once).unwrap();
                d.apply(&mut b).unwrap();
                assert_eq!(a, b, "{kind}, image {i}");
            }
            assert_eq!(at_once.random::<u64>(), later.random::<u64>(), "{kind} draws as much either way");
            let mut small = RgbImage::new(32, 36);
            assert!(matches!(drawn[0].apply(&mut small), Err(AugmentError::SizeMismatch { .. })), "{kind}");
        }
    }

    #[test]
    fn empty_images_are_refused() {
        let mut empty = RgbImage::new(0, 0);
        let err =
            Effect::default_for("rain").unwrap().apply(&mut empty, &mut stream(0, Purpose::Augment, 0)).unwrap_err();
        assert!(matches!(err, AugmentError::EmptyImage { .. }));
    }
}
