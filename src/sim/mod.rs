//! The closed-loop flight simulator (the paper's SFTI, with its defects mended): scenarios,
//! the world a flight happens in (map, camera, test routes, candidate sets), one flight step
//! by step, the parallel, sharded runner, and the journal a killed run resumes from.
//!
//! A flight is a test-split route of a dataset. The UAV starts at the route's start moved by
//! the start jitter; at each step it renders the view at its true pose (the step's altitude,
//! the camera facing the commanded heading), applies the set's image effect, asks the policy,
//! and moves one step the commanded way plus the wind. It ends on arrival within the arrival
//! radius, at the step limit, when the view centre leaves the map, or when the policy fails.

pub mod check;
pub mod env;
pub mod flight;
pub mod journal;
pub mod offline;
pub mod runner;
pub mod scenario;
pub mod workers;
pub mod world;

use std::path::PathBuf;

pub use flight::{fly, Flight, FlightRecord, StepTiming};
pub use runner::{plan_flights, run_flights, set_candidate_storage, timing_per_set, FlightSpec, OnFlight, Shard};
pub use scenario::{Scenario, TrialSet, Wind};
pub use world::World;

/// Errors of setting up or running a benchmark.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("scenario {name}: {reason}")]
    Scenario { name: String, reason: String },
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Geo(#[from] crate::geo::GeoError),
    #[error("{dataset}: {reason}")]
    Routes { dataset: PathBuf, reason: String },
    #[error("{path}: not the dataset's map: sha256 {found}, the manifest records {expected}")]
    MapMismatch { path: PathBuf, found: String, expected: String },
    #[error("{path}: cannot fly over it (--flight-map): {reason}")]
    FlightMap { path: PathBuf, reason: String },
    #[error("{path}: not as the dataset's manifest records it: {reason}")]
    Tampered { path: PathBuf, reason: String },
    #[error(
        "{path}: the dataset's map is missing, and no file with its sha256 is in a data folder's maps/ \
         ($UAVNAV_DATA, ./data, the repository's data/); pass --map with its path"
    )]
    MapMissing { path: PathBuf },
    #[error("route {route_id}: cannot render {what}: {source}")]
    Render { route_id: i32, what: String, source: crate::camera::RenderError },
    #[error("shard {0}: expected I/N with 0 <= I < N")]
    Shard(String),
    #[error("cannot start the policy: {0}")]
    Policy(crate::adapter::PolicyError),
    #[error("cannot start a flight worker: {0}")]
    Worker(String),
    #[error("route {route_id}: cannot render its gallery: {reason}")]
    Gallery { route_id: i32, reason: String },
    #[error("route {route_id}: candidate storage: {reason}")]
    CandidateStorage { route_id: i32, reason: String },
    #[error("{model} needs the {} track (the start, end and route), and scenario's track is {}; fly it with --track full", needs.name(), track.name())]
    Track { model: String, needs: crate::adapter::Track, track: crate::adapter::Track },
    #[error("the run stopped: {0}")]
    Journal(#[from] journal::JournalError),
}
