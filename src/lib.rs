//! uavnav: dataset tooling and a closed-loop benchmark for vision-based UAV navigation without
//! GNSS, after "Angle Robustness UAV Navigation in GNSS-Denied Scenarios" (AAAI 2024).
//!
//! The modules follow the pipeline: [`geo`] (orthophoto I/O) -> [`camera`] (poses, rendering)
//! -> [`route`] (flight plans) -> [`dataset`] (records, classes, splits, Parquet) ->
//! [`validate`] (integrity checks) -> [`sim`] (the closed-loop flight) -> [`adapter`] (the
//! one policy trait and its backends) -> [`metrics`] -> [`report`].

pub mod adapter;
pub mod augment;
pub mod camera;
pub mod dataset;
pub mod geo;
pub mod metrics;
pub mod models;
pub mod report;
pub mod route;
pub mod seeding;
pub mod sim;
pub mod validate;
