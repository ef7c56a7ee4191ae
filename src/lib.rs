//! uavnav: dataset tooling and a closed-loop benchmark for vision-based UAV navigation without
//! GNSS, after "Angle Robustness UAV Navigation in GNSS-Denied Scenarios" (AAAI 2024).
//!
//! The modules are layers, each importing only those before it (ARCHITECTURE.md draws them,
//! and a test holds the code to the drawing): [`seeding`] -> [`datadir`] (where the default
//! data is) -> [`geo`] (orthophoto I/O) ->
//! [`camera`] (poses, rendering) -> [`augment`] (image effects and their tag) -> [`route`]
//! (flight plans) -> [`dataset`] (records, classes, splits, Parquet, the builder) -> [`ingest`]
//! (real flights) -> [`validate`] (integrity checks) -> [`metrics`] -> [`nn`] (kernels,
//! checkpoint reading) -> [`models`] (networks) -> [`adapter`] (the one policy trait and its
//! backends) -> [`sim`] (the closed-loop flight) -> [`train`] -> [`report`].

pub mod adapter;
pub mod augment;
pub mod camera;
pub mod datadir;
pub mod dataset;
pub mod geo;
pub mod ingest;
pub mod metrics;
pub mod models;
pub mod nn;
pub mod report;
pub mod route;
pub mod seeding;
pub mod sim;
pub mod train;
pub mod validate;
