//! Scenarios: the flight protocol (step, thresholds, step limit, jitter, trial sets and their
//! disturbances) read from TOML. The built-in ones are the files of `benchmark/scenarios/`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::SimError;
use crate::adapter::Track;
use crate::augment::Effect;

/// A flight protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Seed of every draw of every flight (start jitter, wind, altitude, image effects).
    pub seed: u64,
    /// Distance flown per step, metres (the paper's D).
    pub step_m: f64,
    /// A flight has arrived once it is this close to the end point, metres.
    pub arrival_m: f64,
    /// A flight that has not arrived after this many steps fails.
    pub max_steps: u32,
    /// The true start is the route's start moved by a uniform draw of at most this much per
    /// axis, metres.
    pub start_jitter_m: f64,
    /// Frames a policy sees per step, the current one included (the paper's K).
    pub history_frames: usize,
    /// Spacing of the candidate images of matching policies, metres (PAPER.md: 50 m).
    pub candidate_spacing_m: f64,
    /// What policies observe (`paper` or `full`; `full` when not given). A policy that needs
    /// more than the track gives is refused before any flight.
    #[serde(default = "full_track")]
    pub track: Track,
    /// Times every flight is flown (`bench --repeats`): the same start, wind and effects each
    /// time, with a different seed for the policy, to measure a non-deterministic policy's
    /// spread. One when not given.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub repeats: u32,
    pub sets: Vec<TrialSet>,
}

fn full_track() -> Track {
    Track::Full
}

fn one() -> u32 {
    1
}

fn is_one(n: &u32) -> bool {
    *n == 1
}

/// A set of flights that share a disturbance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialSet {
    pub name: String,
    pub flights: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wind: Option<Wind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub altitude: Option<AltitudeJitter>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageDisturbance>,
}

impl TrialSet {
    /// Whether the set disturbs nothing (the paper's "w/o" column).
    pub fn is_ideal(&self) -> bool {
        self.wind.is_none() && self.altitude.is_none() && self.image.is_none()
    }
}

/// Wind added to every step's move.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Wind {
    /// Uniform in `[-max, max]` on each axis, drawn anew every step.
    Random { max_m_per_step: f64 },
    /// Uniform in `[0, max]` on each axis every step, with each axis' sign drawn once per
    /// flight: a steady push in one direction.
    OneWay { max_m_per_step: f64 },
}

impl Wind {
    /// This step's push (east, north) in metres; `signs` are the flight's one-way signs.
    pub fn step(&self, signs: [f64; 2], rng: &mut impl rand::Rng) -> (f64, f64) {
        match *self {
            Wind::Random { max_m_per_step: w } => (rng.random_range(-w..=w), rng.random_range(-w..=w)),
            Wind::OneWay { max_m_per_step: w } => {
                (signs[0] * rng.random_range(0.0..=w), signs[1] * rng.random_range(0.0..=w))
            }
        }
    }
}

/// Altitude drawn per frame as nominal x (1 + u), u uniform in `[-max_fraction, max_fraction]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AltitudeJitter {
    pub max_fraction: f64,
}

/// An image effect on every frame of a flight: one effect per flight, drawn uniformly from
/// `effects` (imgaug's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageDisturbance {
    pub effects: Vec<String>,
}

impl ImageDisturbance {
    /// The effects, built.
    ///
    /// # Errors
    /// An unknown effect name.
    pub fn build(&self, set: &str) -> Result<Vec<Effect>, SimError> {
        self.effects
            .iter()
            .map(|kind| {
                Effect::default_for(kind)
                    .map_err(|e| SimError::Scenario { name: set.to_string(), reason: format!("image effect: {e}") })
            })
            .collect()
    }
}

const BUILT_IN: [(&str, &str); 5] = [
    ("paper", include_str!("../../benchmark/scenarios/paper.toml")),
    ("default", include_str!("../../benchmark/scenarios/default.toml")),
    ("quick", include_str!("../../benchmark/scenarios/quick.toml")),
    ("hard", include_str!("../../benchmark/scenarios/hard.toml")),
    ("temporal", include_str!("../../benchmark/scenarios/temporal.toml")),
];

impl Scenario {
    /// Names of the built-in scenarios.
    pub fn built_in_names() -> Vec<&'static str> {
        BUILT_IN.iter().map(|(name, _)| *name).collect()
    }

    /// A built-in scenario by name, or a TOML file by path.
    ///
    /// # Errors
    /// Unknown name, unreadable file, malformed or invalid scenario.
    pub fn load(name_or_path: &str) -> Result<Scenario, SimError> {
        if let Some((name, text)) = BUILT_IN.iter().find(|(name, _)| *name == name_or_path) {
            return Scenario::parse(text, name);
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            return Err(SimError::Scenario {
                name: name_or_path.to_string(),
                reason: format!("neither a built-in scenario ({}) nor a file", Scenario::built_in_names().join(", ")),
            });
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::Scenario { name: name_or_path.to_string(), reason: e.to_string() })?;
        Scenario::parse(&text, name_or_path)
    }

    /// Parses and checks a scenario; `origin` names it in errors.
    ///
    /// # Errors
    /// Malformed TOML, unknown fields, values out of range.
    pub fn parse(text: &str, origin: &str) -> Result<Scenario, SimError> {
        let scenario: Scenario =
            toml::from_str(text).map_err(|e| SimError::Scenario { name: origin.to_string(), reason: e.to_string() })?;
        scenario.validate().map_err(|reason| SimError::Scenario { name: origin.to_string(), reason })?;
        Ok(scenario)
    }

    fn validate(&self) -> Result<(), String> {
        let positive = |value: f64, what: &str| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(format!("{what} must be a positive number, got {value}"))
            }
        };
        positive(self.step_m, "step_m")?;
        positive(self.arrival_m, "arrival_m")?;
        positive(self.candidate_spacing_m, "candidate_spacing_m")?;
        if !(self.start_jitter_m.is_finite() && self.start_jitter_m >= 0.0) {
            return Err(format!("start_jitter_m must be >= 0, got {}", self.start_jitter_m));
        }
        if self.max_steps == 0 {
            return Err("max_steps must be at least 1".into());
        }
        if self.history_frames == 0 {
            return Err("history_frames must be at least 1".into());
        }
        if self.repeats == 0 {
            return Err("repeats must be at least 1".into());
        }
        if self.sets.is_empty() {
            return Err("no trial sets".into());
        }
        let mut names = std::collections::BTreeSet::new();
        for set in &self.sets {
            if !names.insert(set.name.as_str()) {
                return Err(format!("trial set {:?} appears twice", set.name));
            }
            if set.flights == 0 {
                return Err(format!("trial set {:?} has no flights", set.name));
            }
            match set.wind {
                Some(Wind::Random { max_m_per_step } | Wind::OneWay { max_m_per_step })
                    if !(max_m_per_step.is_finite() && max_m_per_step >= 0.0) =>
                {
                    return Err(format!("trial set {:?}: wind must be >= 0 m per step", set.name));
                }
                _ => {}
            }
            if let Some(AltitudeJitter { max_fraction }) = set.altitude {
                if !(0.0..1.0).contains(&max_fraction) {
                    return Err(format!("trial set {:?}: altitude max_fraction must lie in [0, 1)", set.name));
                }
            }
            if let Some(image) = &set.image {
                if image.effects.is_empty() {
                    return Err(format!("trial set {:?}: image effects list is empty", set.name));
                }
                image.build(&set.name).map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }

    /// Flights over all sets.
    pub fn total_flights(&self) -> usize {
        self.sets.iter().map(|s| s.flights).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_scenarios_parse_with_the_papers_trial_counts() {
        let paper = Scenario::load("paper").unwrap();
        assert_eq!(paper.total_flights(), 260);
        assert_eq!(paper.sets.iter().filter(|s| s.is_ideal()).map(|s| s.flights).sum::<usize>(), 100);
        assert_eq!((paper.step_m, paper.arrival_m, paper.max_steps, paper.start_jitter_m), (30.0, 25.0, 250, 25.0));
        let default = Scenario::load("default").unwrap();
        assert_eq!(default.total_flights(), 280);
        let combined = default.sets.iter().find(|s| s.name == "combined").unwrap();
        assert!(combined.wind.is_some() && combined.image.is_some());
        assert!(Scenario::load("quick").unwrap().total_flights() < 40);
        // Every set of `hard` drifts: without drift, dead reckoning arrives by construction.
        let hard = Scenario::load("hard").unwrap();
        assert_eq!(hard.total_flights(), 160);
        assert!(hard.sets.iter().all(|s| matches!(s.wind, Some(Wind::OneWay { .. }))));
        let temporal = Scenario::load("temporal").unwrap();
        assert_eq!(temporal.total_flights(), 80);
        assert_eq!(temporal.sets.iter().filter(|s| s.is_ideal()).map(|s| s.flights).sum::<usize>(), 40);
    }

    #[test]
    fn bad_scenarios_are_refused_with_the_reason() {
        let base = "name = \"x\"\nseed = 0\nstep_m = 30.0\narrival_m = 25.0\nmax_steps = 250\n\
                    start_jitter_m = 25.0\nhistory_frames = 5\ncandidate_spacing_m = 50.0\n";
        let err = Scenario::parse(
            &format!("{base}[[sets]]\nname = \"a\"\nflights = 1\nimage = {{ effects = [\"hail\"] }}\n"),
            "t",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("hail"), "{err}");
        let err = Scenario::parse(&format!("{base}[[sets]]\nname = \"a\"\nflights = 1\ngust = 3\n"), "t")
            .unwrap_err()
            .to_string();
        assert!(err.contains("gust"), "{err}");
        let one_set = "[[sets]]\nname = \"a\"\nflights = 1\n";
        let err = Scenario::parse(&format!("{}{one_set}", base.replace("30.0", "-1.0")), "t").unwrap_err().to_string();
        assert!(err.contains("step_m"), "{err}");
        let err = Scenario::load("nonexistent-scenario").unwrap_err().to_string();
        assert!(err.contains("built-in"), "{err}");
    }
}
