//! A UAV-VisLoc flight folder, laid out as the published dataset lays one out: `03/03.csv`,
//! `03/drone/03_NNNN.JPG`, `03/satellite03.tif` (a satellite image with no georeference, on a
//! latitude/longitude grid) and, beside the flight folder, the corners table with a space in its
//! name. Ingested with nothing but `--log 03/`, the route comes back at its poses and validates;
//! the same flight with every position moved 30 m north is refused by V011, which names the
//! offset, and `validate --registration` gives it per frame.

use std::path::{Path, PathBuf};

use gdal::raster::Buffer;
use gdal::DriverManager;
use tempfile::tempdir;
use uavnav::camera::{Camera, Pose, Renderer};
use uavnav::dataset::{tables, FrameRecord, ROUTES_FILE};
use uavnav::geo::{GeoError, GivenGeoref, LatLon, OpenOptions, Orthophoto, Window};

use crate::ingest::{ok, route_frames, tagged_jpeg, uavnav, Geotags};
use crate::photos::hfov_4_3;
use crate::{build_tiny, fixture};

/// Metres per degree of latitude (the radius the map frames use).
const METRES_PER_DEGREE: f64 = 6_378_137.0 * std::f64::consts::PI / 180.0;
/// The camera's heading off the direction of travel, degrees counter-clockwise.
const CAMERA_OFFSET_DEG: f64 = 25.0;
/// The frame whose photo was taken with the drone rolled 14 degrees: dropped as oblique.
const ROLLED: usize = 4;
/// The frame whose table row has no Phi1: its Phi2 is the heading.
const NO_PHI1: usize = 6;

/// The fixture map resampled onto a latitude/longitude grid inside it, written as a TIFF with
/// no georeference: the satellite image. Returns its corners (left-top, right-bottom).
fn write_satellite(path: &Path) -> (LatLon, LatLon) {
    let source = Orthophoto::open(&fixture("dc_crop_320.tif"), &OpenOptions::default()).unwrap();
    let (w, h) = (source.width_px(), source.height_px());
    let mut rgb = vec![0u8; w * h * 3];
    source.pixels().read_rgb(Window { col: 0, row: 0, width: w, height: h }, &mut rgb).unwrap();
    let corners: Vec<LatLon> = source
        .georef
        .to_wgs84(
            &[(0.0, 0.0), (w as f64, 0.0), (0.0, h as f64), (w as f64, h as f64)]
                .map(|(c, r)| source.georef.to_map(c, r)),
        )
        .unwrap();
    // The largest north-up box inside the map, a little inset.
    let inset = 1e-4;
    let top = corners[0].lat_deg.min(corners[1].lat_deg) - inset;
    let bottom = corners[2].lat_deg.max(corners[3].lat_deg) + inset;
    let left = corners[0].lon_deg.max(corners[2].lon_deg) + inset;
    let right = corners[1].lon_deg.min(corners[3].lon_deg) - inset;
    let mpp = source.georef.metres_per_pixel();
    let cols = ((right - left) * METRES_PER_DEGREE * ((top + bottom) / 2.0).to_radians().cos() / mpp) as usize;
    let rows = ((top - bottom) * METRES_PER_DEGREE / mpp) as usize;
    let centres: Vec<LatLon> = (0..rows * cols)
        .map(|i| LatLon {
            lat_deg: top - (top - bottom) * ((i / cols) as f64 + 0.5) / rows as f64,
            lon_deg: left + (right - left) * ((i % cols) as f64 + 0.5) / cols as f64,
        })
        .collect();
    let points = source.georef.from_wgs84(&centres).unwrap();
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let ds = driver.create_with_band_type::<u8, _>(path, cols, rows, 3).unwrap();
    for band in 0..3 {
        let data: Vec<u8> = points
            .iter()
            .map(|p| {
                let (c, r) = source.georef.to_pixel(*p);
                let (c, r) = ((c.floor() as usize).min(w - 1), (r.floor() as usize).min(h - 1));
                rgb[(r * w + c) * 3 + band]
            })
            .collect();
        ds.rasterband(band + 1).unwrap().write((0, 0), (cols, rows), &mut Buffer::new((cols, rows), data)).unwrap();
    }
    (LatLon { lat_deg: top, lon_deg: left }, LatLon { lat_deg: bottom, lon_deg: right })
}

fn compass(heading_deg: f64) -> f64 {
    (90.0 - heading_deg).rem_euclid(360.0)
}

/// A UAV-VisLoc root holding flight `03` of `truth`'s frames, its positions moved `north_m`
/// north in its table; returns the flight folder.
fn write_flight(root: &Path, truth: &[(FrameRecord, Vec<u8>)], north_m: f64) -> PathBuf {
    let flight = root.join("03");
    std::fs::create_dir_all(flight.join("drone")).unwrap();
    let map_path = flight.join("satellite03.tif");
    let (left_top, right_bottom) = write_satellite(&map_path);
    std::fs::write(
        root.join("satellite_ coordinates_range.csv"),
        format!(
            "mapname,LT_lat_map,LT_lon_map,RB_lat_map,RB_lon_map,region\n\
             01.tif,30.1,120.0,30.0,120.1,Elsewhere\n\
             03.tif,{:.9},{:.9},{:.9},{:.9},Test\n",
            left_top.lat_deg, left_top.lon_deg, right_bottom.lat_deg, right_bottom.lon_deg
        ),
    )
    .unwrap();
    // Photos rendered from the satellite image itself, georeferenced by those corners.
    let (width, height) = uavnav::geo::raster_size(&map_path).unwrap();
    let given = GivenGeoref::from_corners(left_top, right_bottom, width, height, "test").unwrap();
    let map = Orthophoto::open(&map_path, &OpenOptions { crs_override: None, given: Some(given) }).unwrap();
    let renderer = Renderer::new(&map);
    let lens = Camera { hfov_deg: hfov_4_3(15.0), width_px: 640, height_px: 480 };
    let positions = map.georef.from_wgs84(&truth.iter().map(|(r, _)| r.lat_lon).collect::<Vec<_>>()).unwrap();
    let mut table = String::from("num,filename,date,lat,lon,height,Omega,Kappa,Phi1,Phi2\n");
    for (i, ((record, _), position)) in truth.iter().zip(positions).enumerate() {
        let heading_deg = record.heading_deg + CAMERA_OFFSET_DEG;
        let pose = Pose { position, altitude_m: record.altitude_m, heading_deg };
        let (photo, _) = renderer.render(&lens, &pose).unwrap();
        let name = format!("03_{:04}.JPG", i + 1);
        let tags = Geotags {
            lat: record.lat_lon.lat_deg,
            lon: record.lat_lon.lon_deg,
            gps_altitude_m: record.altitude_m,
            direction_deg: None,
            time: "2022:11:29 10:00:00",
            offset: None,
            focal_35mm_mm: Some(15),
            xmp: None,
        };
        std::fs::write(flight.join("drone").join(&name), tagged_jpeg(&photo, &tags)).unwrap();
        let kappa = if i == ROLLED { 14.0 } else { -0.4 };
        // Phi2 is the less trustworthy yaw: 40 degrees off here, so that reading it would show.
        let (phi1, phi2) = (compass(heading_deg), compass(heading_deg + 40.0));
        let phi1 = if i == NO_PHI1 { String::new() } else { format!("{phi1:.3}") };
        let phi2 = if i == NO_PHI1 { compass(heading_deg) } else { phi2 };
        let seconds = 3 * i;
        table.push_str(&format!(
            "{},{name},2022-11-29 10:{:02}:{:02},{:.9},{:.9},{:.2},0.3,{kappa},{phi1},{phi2:.3}\n",
            i + 1,
            seconds / 60,
            seconds % 60,
            record.lat_lon.lat_deg + north_m / METRES_PER_DEGREE,
            record.lat_lon.lon_deg,
            record.altitude_m
        ));
    }
    std::fs::write(flight.join("03.csv"), table).unwrap();
    flight
}

fn ingest(flight: &Path, out: &Path) -> (String, Vec<(FrameRecord, Vec<u8>)>) {
    let text = ok(uavnav()
        .args(["ingest", "--log"])
        .arg(flight)
        .arg("--out")
        .arg(out)
        .args(["--classes", "4"])
        .output()
        .unwrap());
    let route = tables::read_routes(&out.join(ROUTES_FILE)).unwrap()[0].route_id;
    (text, route_frames(out, route))
}

/// Metres between two WGS84 positions a few hundred metres apart.
fn apart_m(a: LatLon, b: LatLon) -> f64 {
    let north = (a.lat_deg - b.lat_deg) * METRES_PER_DEGREE;
    let east = (a.lon_deg - b.lon_deg) * METRES_PER_DEGREE * a.lat_deg.to_radians().cos();
    north.hypot(east)
}

#[test]
fn a_visloc_flight_folder_ingests_on_its_own_map_and_a_30_m_shift_is_reported() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let truth = route_frames(&dataset, 1);
    assert!(truth.len() > 10);
    let root = dir.path().join("UAV-VisLoc");
    let flight = write_flight(&root, &truth, 0.0);
    // The satellite image carries no georeference of its own.
    let own = Orthophoto::open(&flight.join("satellite03.tif"), &OpenOptions::default()).unwrap_err();
    assert!(matches!(own, GeoError::NoCrs { .. } | GeoError::NoGeotransform { .. }), "{own}");

    let out = dir.path().join("flight");
    let (text, ingested) = ingest(&flight, &out);
    assert!(text.contains("(visloc, matched by name)"), "{text}");
    assert!(text.contains("map: satellite03.tif carries no georeference: read as EPSG:4326 by its corners"), "{text}");
    assert!(text.contains("heights: UAV-VisLoc `height` read as metres above the ground"), "{text}");
    assert!(text.contains("1 oblique frame(s) dropped"), "{text}");
    assert!(text.contains(&format!("{} frames", truth.len() - 1)), "{text}");
    let kept: Vec<&FrameRecord> = truth.iter().enumerate().filter(|(i, _)| *i != ROLLED).map(|(_, (r, _))| r).collect();
    assert_eq!(kept.len(), ingested.len());
    let (mut worst_m, mut worst_h) = (0.0f64, 0.0f64);
    for (a, (b, _)) in kept.iter().zip(&ingested) {
        worst_m = worst_m.max(apart_m(a.lat_lon, b.lat_lon));
        worst_h = worst_h.max((a.altitude_m - b.altitude_m).abs());
    }
    eprintln!("UAV-VisLoc: worst position error {worst_m:.3} m, worst height error {worst_h:.3} m");
    assert!(worst_m < 0.5 && worst_h < 1.5, "{worst_m} m, {worst_h} m");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["source_map"]["given_georef"]["crs"], "EPSG:4326");
    assert_eq!(manifest["ingested"][0]["format"], "visloc");

    let registrations = dir.path().join("registrations.csv");
    let run = uavnav().arg("validate").arg(&out).arg("--registration").arg(&registrations).output().unwrap();
    let report = String::from_utf8_lossy(&run.stdout).into_owned();
    assert_eq!(run.status.code(), Some(0), "{report}");
    assert!(report.contains("1 flight route(s) registered against the map"), "{report}");
    let offsets = read_offsets(&registrations);
    assert!(offsets.len() > 5, "{offsets:?}");
    let median_north = median(offsets.iter().map(|o| o.1).collect());
    assert!(median_north.abs() < 3.0, "{offsets:?}");

    // Every position 30 m north of where its photo was taken.
    let shifted_root = dir.path().join("shifted");
    let shifted = write_flight(&shifted_root, &truth, 30.0);
    let moved = dir.path().join("moved");
    ingest(&shifted, &moved);
    let run = uavnav().arg("validate").arg(&moved).arg("--registration").arg(&registrations).output().unwrap();
    let report = String::from_utf8_lossy(&run.stdout).into_owned();
    eprintln!(
        "{}",
        report.lines().filter(|l| l.contains("V011") || l.contains("flight route")).collect::<Vec<_>>().join("\n")
    );
    assert_eq!(run.status.code(), Some(1), "{report}");
    assert!(report.contains("of their recorded positions") && report.contains(" m S (bearing 180 deg)"), "{report}");
    let offsets = read_offsets(&registrations);
    let (east, north) = (median(offsets.iter().map(|o| o.0).collect()), median(offsets.iter().map(|o| o.1).collect()));
    eprintln!("shifted 30 m north: median registration {east:.1} m east, {north:.1} m north");
    assert!((north + 30.0).abs() < 3.0 && east.abs() < 3.0, "{offsets:?}");

    // Without the corners table the satellite image cannot be placed: refused, naming it.
    std::fs::remove_file(shifted_root.join("satellite_ coordinates_range.csv")).unwrap();
    let run = uavnav()
        .args(["ingest", "--log"])
        .arg(&shifted)
        .arg("--out")
        .arg(dir.path().join("no-corners"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr).into_owned();
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("satellite_ coordinates_range.csv"), "{err}");
    assert!(!dir.path().join("no-corners").exists());
}

/// `(east_m, north_m)` of each registered frame of a `validate --registration` file (the
/// route's own row, without a frame, left out).
fn read_offsets(path: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("route_id,frame_index,frame_id,east_m,north_m,offset_m,score"));
    lines
        .filter_map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            if cells[1].is_empty() {
                return None;
            }
            Some((cells[3].parse().ok()?, cells[4].parse().ok()?))
        })
        .collect()
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}
