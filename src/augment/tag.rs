//! The augmentation tag: which image effect a route's frames carry. It is written in the
//! datasets' tables and read by the route presets, the builder and the simulator, so it lives
//! with the effects it names.

use serde::{Deserialize, Serialize};

/// The image effect applied to a route's frames; `None` for base routes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Augmentation {
    None,
    Cutout,
    Rain,
    Snow,
    Fog,
    Bright,
}

impl Augmentation {
    pub const ALL: [Augmentation; 6] = [
        Augmentation::None,
        Augmentation::Cutout,
        Augmentation::Rain,
        Augmentation::Snow,
        Augmentation::Fog,
        Augmentation::Bright,
    ];

    /// The image effects, that is every tag but `none`.
    pub const EFFECTS: [Augmentation; 5] =
        [Augmentation::Cutout, Augmentation::Rain, Augmentation::Snow, Augmentation::Fog, Augmentation::Bright];

    pub fn as_str(&self) -> &'static str {
        match self {
            Augmentation::None => "none",
            Augmentation::Cutout => "cutout",
            Augmentation::Rain => "rain",
            Augmentation::Snow => "snow",
            Augmentation::Fog => "fog",
            Augmentation::Bright => "bright",
        }
    }

    pub fn parse(text: &str) -> Option<Augmentation> {
        Augmentation::ALL.into_iter().find(|a| a.as_str() == text)
    }
}
