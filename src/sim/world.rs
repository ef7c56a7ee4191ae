//! The world flights happen in: the dataset's map and camera, its test-split routes (or, for
//! scoring on a participants' release or for model selection, its train-split ones) with their
//! end-point frames, and the candidate sets of matching policies (rendered once per route and
//! shared by all its flights). With a flight map (`bench --flight-map`), the flown views and
//! candidate sets come from another orthophoto of the same ground, in the same CRS (imagery of
//! another year), while the end frames stay on the dataset's map.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::SimError;
use crate::adapter::{candidate_offsets, Candidate, CandidateSet};
use crate::augment::Augmentation;
use crate::camera::{Camera, Pose, Renderer};
use crate::dataset::manifest::{sha256_file, FileEntry, Manifest};
use crate::dataset::{tables, Split, MANIFEST_FILE, ROUTES_FILE};
use crate::geo::{MapPoint, OpenOptions, Orthophoto};
use crate::route::Polyline;

/// A candidate set rendered on first use (or why it could not be).
type LazySet = OnceLock<Result<Arc<CandidateSet>, String>>;

/// A route as flights use it.
pub struct FlightRoute {
    pub route_id: i32,
    pub plan: Arc<Polyline>,
    pub start: MapPoint,
    pub end: MapPoint,
    pub altitude_m: f64,
    pub end_frame: Arc<RgbImage>,
    /// The route's candidate sets, each rendered when a flight first reaches it.
    candidates: OnceLock<Vec<LazySet>>,
    /// What all of the route's sets weigh encoded, bytes.
    candidate_bytes: OnceLock<Result<u64, String>>,
    /// The route's gallery for the offline track, rendered on first use.
    gallery: LazySet,
}

/// Where the results came from, for reports and for merging shards.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetRef {
    pub path: String,
    pub manifest_sha256: String,
    pub map_path: String,
    pub map_sha256: String,
    /// The dataset files checked against the manifest's sha256 before flying (none with
    /// `bench --no-verify`); the map is always checked.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub verified: Vec<String>,
    /// The orthophoto flown over instead of the dataset's map (`--flight-map`), with its sha256.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flight_map_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flight_map_sha256: Option<String>,
    /// The split whose routes were flown: the test split unless `bench --routes train` (results
    /// written before this field existed are all of the test split).
    #[serde(default = "Split::test", skip_serializing_if = "Split::is_test")]
    pub routes: Split,
}

/// Checks a dataset file against the sha256 and size its manifest records.
///
/// # Errors
/// A file the manifest does not list, that cannot be read, or that differs.
pub fn verify_file(dataset: &Path, manifest: &Manifest, name: &str) -> Result<(), SimError> {
    verify_entry(dataset, &manifest.files, name)
}

fn verify_entry(dataset: &Path, files: &BTreeMap<String, FileEntry>, name: &str) -> Result<(), SimError> {
    let path = dataset.join(name);
    let Some(expected) = files.get(name) else {
        return Err(SimError::Tampered { path, reason: "the manifest does not list it".into() });
    };
    let (found, bytes) = sha256_file(&path)?;
    if found != expected.sha256 || bytes != expected.bytes {
        return Err(SimError::Tampered {
            path,
            reason: format!(
                "sha256 {found} ({bytes} bytes), the manifest records {} ({} bytes): it changed after the build; \
                 rebuild the dataset, or pass --no-verify to fly it as it is",
                expected.sha256, expected.bytes
            ),
        });
    }
    Ok(())
}

/// Map, camera and routes of a benchmark run. Shared by all worker threads.
pub struct World {
    pub map: Orthophoto,
    pub renderer: Renderer,
    pub camera: Camera,
    pub crs: String,
    pub routes: Vec<FlightRoute>,
    pub dataset: DatasetRef,
    /// The manifest's record of each dataset file, for checking more of them later
    /// ([`World::verify_files`]) without reading the manifest again.
    manifest_files: BTreeMap<String, FileEntry>,
    /// The map the views are flown over when it is not `map`.
    flight: Option<(Orthophoto, Renderer)>,
}

fn render(renderer: &Renderer, camera: &Camera, pose: Pose, route_id: i32, what: &str) -> Result<RgbImage, SimError> {
    renderer.render(camera, &pose).map(|(image, _)| image).map_err(|source| SimError::Render {
        route_id,
        what: what.to_string(),
        source,
    })
}

impl World {
    /// Opens a dataset's map (or `map_override`) and its test-split base routes.
    ///
    /// # Errors
    /// Unreadable manifest or routes table, a missing or different map, no test routes, a
    /// route whose plan is degenerate or off the map.
    pub fn open(dataset: &Path, map_override: Option<&Path>, crs_override: Option<String>) -> Result<World, SimError> {
        World::open_split(dataset, map_override, crs_override, Split::Test, true)
    }

    /// As [`World::open`], over the base routes of `split` (training flies the train split),
    /// checking the routes table against the manifest when `verify`.
    ///
    /// # Errors
    /// As [`World::open`], and a routes table that differs from the manifest's record.
    pub fn open_split(
        dataset: &Path,
        map_override: Option<&Path>,
        crs_override: Option<String>,
        split: Split,
        verify: bool,
    ) -> Result<World, SimError> {
        let manifest = Manifest::read(dataset)?;
        if verify {
            verify_file(dataset, &manifest, ROUTES_FILE)?;
        }
        let (manifest_sha256, _) = sha256_file(&dataset.join(MANIFEST_FILE))?;
        let map_path = match map_override {
            Some(path) if !path.exists() => return Err(SimError::MapMissing { path: path.to_path_buf() }),
            Some(path) => path.to_path_buf(),
            None => manifest
                .source_map
                .locate()
                .ok_or_else(|| SimError::MapMissing { path: PathBuf::from(&manifest.source_map.path) })?,
        };
        let (map_sha256, _) = sha256_file(&map_path)?;
        if map_sha256 != manifest.source_map.sha256 {
            return Err(SimError::MapMismatch {
                path: map_path,
                found: map_sha256,
                expected: manifest.source_map.sha256.clone(),
            });
        }
        let map = Orthophoto::open(&map_path, &manifest.source_map.open_options(crs_override))?;
        let renderer = Renderer::new(&map);
        let camera = manifest.preset.camera;
        let crs = map.georef.crs_code.clone().unwrap_or_else(|| map.georef.crs_wkt.clone());

        let mut records = tables::read_routes(&dataset.join(ROUTES_FILE))?;
        records.retain(|r| r.split == split && r.augmentation == Augmentation::None);
        records.sort_by_key(|r| r.route_id);
        if records.is_empty() {
            let release = if manifest.release_of.is_some() && split == Split::Test {
                " (it is a participants' release, made by `uavnav release`, which holds the train split only; \
                 fly its train routes with `--routes train`, or the full dataset it was made from)"
            } else {
                ""
            };
            return Err(SimError::Routes {
                dataset: dataset.to_path_buf(),
                reason: format!("no {}-split routes{release}", split.as_str()),
            });
        }
        let mut routes = Vec::with_capacity(records.len());
        for record in records {
            let bad = |reason: String| SimError::Routes {
                dataset: dataset.to_path_buf(),
                reason: format!("route {}: {reason}", record.route_id),
            };
            if record.plan.len() < 2 || record.plan.iter().any(|p| !p.is_finite()) {
                return Err(bad("plan has fewer than two finite points".into()));
            }
            if !(record.altitude_m.is_finite() && record.altitude_m > 0.0) {
                return Err(bad(format!("altitude {} m", record.altitude_m)));
            }
            let plan = Polyline::new(record.plan.clone());
            let (start, end) = (plan.vertices()[0], plan.vertices()[plan.vertices().len() - 1]);
            if !map.georef.contains(start) || !map.georef.contains(end) {
                return Err(bad("start or end is off the map".into()));
            }
            let (_, last_heading) = plan.at(plan.length_m());
            let end_frame = render(
                &renderer,
                &camera,
                Pose { position: end, altitude_m: record.altitude_m, heading_deg: last_heading },
                record.route_id,
                "the end-point frame",
            )?;
            routes.push(FlightRoute {
                route_id: record.route_id,
                plan: Arc::new(plan),
                start,
                end,
                altitude_m: record.altitude_m,
                end_frame: Arc::new(end_frame),
                candidates: OnceLock::new(),
                candidate_bytes: OnceLock::new(),
                gallery: OnceLock::new(),
            });
        }
        let dataset_ref = DatasetRef {
            path: dataset.display().to_string(),
            manifest_sha256,
            map_path: map_path.display().to_string(),
            map_sha256: manifest.source_map.sha256,
            verified: if verify { vec![ROUTES_FILE.to_string()] } else { Vec::new() },
            flight_map_path: None,
            flight_map_sha256: None,
            routes: split,
        };
        Ok(World {
            map,
            renderer,
            camera,
            crs,
            routes,
            dataset: dataset_ref,
            manifest_files: manifest.files,
            flight: None,
        })
    }

    /// The map the views are flown over: the flight map, or the dataset's.
    pub fn view_map(&self) -> &Orthophoto {
        self.flight.as_ref().map_or(&self.map, |(map, _)| map)
    }

    /// The renderer of [`World::view_map`].
    pub fn view_renderer(&self) -> &Renderer {
        self.flight.as_ref().map_or(&self.renderer, |(_, renderer)| renderer)
    }

    /// Flies the views (and candidate sets) over `path` instead of the dataset's map; the end
    /// frames stay the dataset map's, as anything trained on the dataset does.
    ///
    /// # Errors
    /// An unreadable raster, a CRS other than the dataset map's, or a test route (its plan, or
    /// the ground its camera sees at the route's altitude) not covered.
    pub fn with_flight_map(mut self, path: &Path) -> Result<World, SimError> {
        let refuse = |reason: String| SimError::FlightMap { path: path.to_path_buf(), reason };
        if !path.exists() {
            return Err(refuse("file not found".into()));
        }
        let flight = Orthophoto::open(path, &OpenOptions::default())?;
        let (ours, theirs) = (&self.map.georef, &flight.georef);
        let same_crs = match (&ours.crs_code, &theirs.crs_code) {
            (Some(a), Some(b)) => a == b,
            _ => ours.crs_wkt == theirs.crs_wkt,
        };
        if !same_crs {
            let name = |g: &crate::geo::Georef| g.crs_code.clone().unwrap_or_else(|| g.crs_name.clone());
            return Err(refuse(format!(
                "its CRS is {}, the dataset's map's is {}: a flight map must be of the same ground in the same CRS",
                name(theirs),
                name(ours)
            )));
        }
        for route in &self.routes {
            let (w, h) = self.camera.footprint_m(route.altitude_m);
            let reach = (w * w + h * h).sqrt() / 2.0;
            let uncovered = route.plan.vertices().iter().find(|p| {
                [(-reach, -reach), (-reach, reach), (reach, -reach), (reach, reach)]
                    .iter()
                    .any(|(dx, dy)| !theirs.contains(MapPoint::new(p.x_m + dx, p.y_m + dy)))
            });
            if let Some(p) = uncovered {
                let b = theirs.bounds();
                return Err(refuse(format!(
                    "it does not cover test route {}: the view around ({:.0}, {:.0}) reaches {reach:.0} m beyond it, \
                     and the map spans x {:.0} to {:.0}, y {:.0} to {:.0}",
                    route.route_id, p.x_m, p.y_m, b.min_x_m, b.max_x_m, b.min_y_m, b.max_y_m
                )));
            }
        }
        let (sha256, _) = sha256_file(path)?;
        self.dataset.flight_map_path = Some(path.display().to_string());
        self.dataset.flight_map_sha256 = Some(sha256);
        let renderer = Renderer::new(&flight);
        self.flight = Some((flight, renderer));
        Ok(self)
    }

    /// Checks more files of the world's dataset (those a policy reads: the classes, the
    /// frames) against its manifest, and records them as verified.
    ///
    /// # Errors
    /// As [`verify_file`].
    pub fn verify_files(&mut self, dataset: &Path, names: &[&str]) -> Result<(), SimError> {
        for name in names {
            verify_entry(dataset, &self.manifest_files, name)?;
            self.dataset.verified.push((*name).to_string());
        }
        Ok(())
    }

    /// The candidate set of a route at step `index` (the ideal point at `index x step_m`; the
    /// last set past the route's end), rendered on first use and shared by every flight.
    ///
    /// # Errors
    /// A candidate that cannot be rendered (its centre off the map is filled, not an error).
    pub fn candidates(
        &self,
        route: &FlightRoute,
        index: u32,
        count: usize,
        spacing_m: f64,
        step_m: f64,
    ) -> Result<Arc<CandidateSet>, String> {
        let sets = route.candidates.get_or_init(|| (0..sets_needed(route, step_m)).map(|_| OnceLock::new()).collect());
        let index = (index as usize).min(sets.len().saturating_sub(1));
        sets[index]
            .get_or_init(|| self.render_candidate_set(route, index as u32, count, spacing_m, step_m).map(Arc::new))
            .clone()
    }

    /// What a matching policy needs stored for a route: every candidate set of it, encoded as
    /// the dataset stores frames. Computed once per route, apart from the flights' steps.
    ///
    /// # Errors
    /// As [`World::candidates`].
    pub fn candidate_storage_bytes(
        &self,
        route: &FlightRoute,
        count: usize,
        spacing_m: f64,
        step_m: f64,
    ) -> Result<u64, String> {
        route
            .candidate_bytes
            .get_or_init(|| {
                let mut total = 0;
                for index in 0..sets_needed(route, step_m) {
                    let set = self.candidates(route, index, count, spacing_m, step_m)?;
                    for candidate in &set.candidates {
                        total += encoded_png_bytes(&candidate.image, &self.camera)?;
                    }
                }
                Ok(total)
            })
            .clone()
    }

    /// The route's gallery for the offline track: one candidate set (index 0) of a view at
    /// every `step_m` of the plan from start to end (the ideal route points a closed-loop
    /// flight's candidate sets are centred on) and at the end, each facing the plan's heading at
    /// the route's altitude. Rendered on first use and shared by the route's augmented copies.
    ///
    /// # Errors
    /// A view that cannot be rendered.
    pub fn route_gallery(&self, route: &FlightRoute, step_m: f64) -> Result<Arc<CandidateSet>, String> {
        route
            .gallery
            .get_or_init(|| {
                let length = route.plan.length_m();
                let count = (length / step_m).floor() as u32;
                let mut along: Vec<f64> = (0..=count).map(|i| f64::from(i) * step_m).collect();
                if length - along.last().copied().unwrap_or(0.0) > 1e-6 {
                    along.push(length);
                }
                let candidates = along
                    .par_iter()
                    .map(|&s| {
                        let (position, heading_deg) = route.plan.at(s);
                        let pose = Pose { position, altitude_m: route.altitude_m, heading_deg };
                        let (image, _) = self.view_renderer().render(&self.camera, &pose).map_err(|e| e.to_string())?;
                        Ok(Candidate { image: Arc::new(image), position, heading_deg })
                    })
                    .collect::<Result<Vec<_>, String>>()?;
                Ok(Arc::new(CandidateSet { route_id: route.route_id, index: 0, candidates }))
            })
            .clone()
    }

    fn render_candidate_set(
        &self,
        route: &FlightRoute,
        index: u32,
        count: usize,
        spacing_m: f64,
        step_m: f64,
    ) -> Result<CandidateSet, String> {
        let (centre, heading_deg) = route.plan.at(f64::from(index) * step_m);
        let mut candidates = Vec::with_capacity(count);
        for (dx, dy) in candidate_offsets(count, spacing_m) {
            let position = MapPoint::new(centre.x_m + dx, centre.y_m + dy);
            // A candidate beyond the map edge is a grey view at a known position.
            let image = if self.view_map().georef.contains(position) {
                let pose = Pose { position, altitude_m: route.altitude_m, heading_deg };
                self.view_renderer().render(&self.camera, &pose).map(|(image, _)| image).map_err(|e| e.to_string())?
            } else {
                RgbImage::from_pixel(self.camera.width_px, self.camera.height_px, image::Rgb([128, 128, 128]))
            };
            candidates.push(Candidate { image: Arc::new(image), position, heading_deg });
        }
        Ok(CandidateSet { route_id: route.route_id, index, candidates })
    }
}

/// Candidate sets of a route: one per step along it, and one at its end.
fn sets_needed(route: &FlightRoute, step_m: f64) -> u32 {
    (route.plan.length_m() / step_m).ceil() as u32 + 1
}

/// Size of an image as the dataset stores frames (its PNG encoder and settings).
fn encoded_png_bytes(image: &RgbImage, camera: &Camera) -> Result<u64, String> {
    let mut bytes = Vec::new();
    crate::dataset::build::encode_png(image.as_raw(), camera, &mut bytes).map_err(|e| format!("PNG encoding: {e}"))?;
    Ok(bytes.len() as u64)
}
