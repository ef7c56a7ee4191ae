//! A DJI mapping flight's folder of photos, written the way a DJI drone writes them: 4:3
//! frames through a lens wider than the dataset camera's, the camera yawed off the track, EXIF
//! `GPSAltitude` above sea level and no `GPSImgDirection`, the height above take-off, the gimbal's
//! yaw and pitch in the XMP packet. Ingested, the route comes back at its poses and `validate`
//! passes; with the lens ignored, or heights read from sea level, it does not.

use std::path::{Path, PathBuf};

use tempfile::tempdir;
use uavnav::camera::{Camera, Pose, Renderer};
use uavnav::dataset::{tables, FrameRecord, ROUTES_FILE};
use uavnav::geo::{OpenOptions, Orthophoto};

use crate::ingest::{ok, refused_ingest, route_frames, tagged_jpeg, uavnav, Geotags};
use crate::{build_tiny, fixture};

/// The photos' lens, as its EXIF states it: 15 mm equivalent, 98.2 deg across a 4:3 frame.
const FOCAL_35MM: u16 = 15;
/// How far the camera's heading is turned from the direction of travel, degrees
/// counter-clockwise: the ingest must turn every frame back.
const CAMERA_OFFSET_DEG: f64 = 30.0;
/// The ground's height above sea level under the flight.
const GROUND_M: f64 = 120.0;
/// Frames the gimbal tilted away from straight down.
const OBLIQUE: [usize; 2] = [3, 7];

/// The horizontal field of view of a 4:3 frame through a lens stated as `f35` mm equivalent
/// (against the full-frame diagonal, as makers state it).
pub(crate) fn hfov_4_3(f35: f64) -> f64 {
    let half_diagonal = (43.266_615 / (2.0 * f35)).atan();
    2.0 * (half_diagonal.tan() * 0.8).atan().to_degrees()
}

/// The XMP packet a DJI drone writes (its attributes, signs and spellings).
fn dji_packet(record: &FrameRecord, yaw_deg: f64, pitch_deg: f64, relative: bool) -> String {
    let relative =
        if relative { format!("drone-dji:RelativeAltitude=\"+{:.2}\"\n   ", record.altitude_m) } else { String::new() };
    format!(
        r#"<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?>
<x:xmpmeta xmlns:x="adobe:ns:meta/">
 <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
  <rdf:Description rdf:about="DJI Meta Data"
    xmlns:tiff="http://ns.adobe.com/tiff/1.0/"
    xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"
   tiff:Make="DJI"
   tiff:Model="FC330"
   drone-dji:AbsoluteAltitude="+{abs:.2}"
   {relative}drone-dji:GpsLatitude="{lat:.8}"
   drone-dji:GpsLongtitude="{lon:.8}"
   drone-dji:GimbalRollDegree="+0.00"
   drone-dji:GimbalYawDegree="{yaw:+.2}"
   drone-dji:GimbalPitchDegree="{pitch:+.2}"
   drone-dji:FlightYawDegree="{flight:+.2}"
   drone-dji:FlightPitchDegree="+2.10">
  </rdf:Description>
 </rdf:RDF>
</x:xmpmeta>
<?xpacket end="w"?>"#,
        abs = record.altitude_m + GROUND_M,
        lat = record.lat_lon.lat_deg,
        lon = record.lat_lon.lon_deg,
        yaw = yaw_deg,
        pitch = pitch_deg,
        flight = wrap(90.0 - record.heading_deg),
    )
}

fn wrap(degrees: f64) -> f64 {
    let a = degrees.rem_euclid(360.0);
    if a > 180.0 {
        a - 360.0
    } else {
        a
    }
}

/// Photos of `frames` into `dir/name`: each rendered from the map through the photos' lens at
/// its pose, the camera turned [`CAMERA_OFFSET_DEG`] off the track, tagged as DJI tags it.
fn write_photos(dir: &Path, name: &str, frames: &[(FrameRecord, Vec<u8>)], relative: bool, focal: u16) -> PathBuf {
    let folder = dir.join(name);
    std::fs::create_dir_all(&folder).unwrap();
    let map = Orthophoto::open(&fixture("dc_crop_320.tif"), &OpenOptions::default()).unwrap();
    let renderer = Renderer::new(&map);
    let lens = Camera { hfov_deg: hfov_4_3(f64::from(focal)), width_px: 640, height_px: 480 };
    for (i, (record, _)) in frames.iter().enumerate() {
        let heading_deg = record.heading_deg + CAMERA_OFFSET_DEG;
        let pose = Pose { position: record.position, altitude_m: record.altitude_m, heading_deg };
        let (photo, _) = renderer.render(&lens, &pose).unwrap();
        let pitch = if OBLIQUE.contains(&i) { -45.0 } else { -89.9 };
        let seconds = 36_000 + 3 * i;
        let time = format!("2024:01:01 {:02}:{:02}:{:02}", seconds / 3600, seconds / 60 % 60, seconds % 60);
        let tags = Geotags {
            lat: record.lat_lon.lat_deg,
            lon: record.lat_lon.lon_deg,
            gps_altitude_m: record.altitude_m + GROUND_M,
            direction_deg: None,
            time: &time,
            offset: None,
            focal_35mm_mm: Some(focal),
            xmp: Some(dji_packet(record, wrap(90.0 - heading_deg), pitch, relative)),
        };
        std::fs::write(folder.join(format!("DJI_{:04}.JPG", i + 1)), tagged_jpeg(&photo, &tags)).unwrap();
    }
    folder
}

/// `uavnav ingest --log FOLDER` into a new dataset: the summary, and the route's frames.
fn ingest(folder: &Path, out: &Path, extra: &[&str]) -> (String, Vec<(FrameRecord, Vec<u8>)>) {
    let text = ok(uavnav()
        .args(["ingest", "--log"])
        .arg(folder)
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(out)
        .args(["--classes", "4"])
        .args(extra)
        .output()
        .unwrap());
    let route = tables::read_routes(&out.join(ROUTES_FILE)).unwrap()[0].route_id;
    (text, route_frames(out, route))
}

/// The worst position and height errors of `ingested` against the frames they were taken at
/// (all but the oblique ones, in order).
fn worst_errors(truth: &[(FrameRecord, Vec<u8>)], ingested: &[(FrameRecord, Vec<u8>)]) -> (f64, f64) {
    let kept: Vec<&FrameRecord> =
        truth.iter().enumerate().filter(|(i, _)| !OBLIQUE.contains(i)).map(|(_, (r, _))| r).collect();
    assert_eq!(kept.len(), ingested.len());
    crate::ingest::worst_errors(kept.into_iter(), ingested)
}

/// `uavnav validate DATASET`: its exit code and report (V011's lines are also printed).
fn validate(dataset: &Path) -> (Option<i32>, String) {
    let run = uavnav().arg("validate").arg(dataset).output().unwrap();
    let report = String::from_utf8_lossy(&run.stdout).into_owned();
    let v011: Vec<&str> = report.lines().skip_while(|l| !l.contains("V011")).take(3).collect();
    eprintln!("{}: {}", dataset.display(), v011.join(" | "));
    (run.status.code(), report)
}

#[test]
fn a_dji_photo_folder_comes_back_at_its_poses_and_the_lens_ignored_fails_v011() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let truth = route_frames(&dataset, 1);
    assert!(truth.len() > 10);
    let photos = write_photos(dir.path(), "dji", &truth, true, FOCAL_35MM);

    let out = dir.path().join("flight");
    let (text, ingested) = ingest(&photos, &out, &[]);
    let expected_lens = format!("lens: {:.1} deg wide (EXIF FocalLengthIn35mmFilm)", hfov_4_3(f64::from(FOCAL_35MM)));
    assert!(text.contains(&expected_lens), "{text}");
    assert!(text.contains("2 oblique frame(s) dropped, 0 not holding"), "{text}");
    assert!(text.contains("DJI_0004.JPG: oblique: the gimbal's pitch is -45.0 deg"), "{text}");
    assert!(text.contains(&format!("{} frames", truth.len() - 2)), "{text}");
    let (worst_m, worst_h) = worst_errors(&truth, &ingested);
    eprintln!("DJI photos: worst position error {worst_m:.3} m, worst height error {worst_h:.3} m");
    assert!(worst_m < 0.5 && worst_h < 1.5, "{worst_m} m, {worst_h} m");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["ingested"][0]["lens"]["source"], "exif35mm");
    let (code, report) = validate(&out);
    assert_eq!(code, Some(0), "{report}");
    assert!(report.contains("ok   V011"), "{report}");

    // The lens taken to be the dataset camera's: every frame shows 1.38 times the ground.
    let ignored = dir.path().join("lens-ignored");
    let (text, _) = ingest(&photos, &ignored, &["--hfov-deg", "79.88"]);
    assert!(text.contains("(--hfov-deg)"), "{text}");
    let (code, report) = validate(&ignored);
    assert_eq!(code, Some(1), "{report}");
    assert!(report.contains("FAIL V011") && report.contains("recorded height"), "{report}");

    // Flags out of their range are refused by name.
    for (flag, value) in [("--hfov-deg", "200"), ("--utc-offset-h", "30"), ("--ground-elevation-m", "NaN")] {
        let err = refused_ingest(&photos, &photos, &dir.path().join("bad-flag"), &[flag, value]);
        assert!(err.contains(&format!("{flag} {value}")), "{err}");
    }

    // A lens narrower than the dataset camera's cannot give its footprint: refused with the figures.
    let err = refused_ingest(&photos, &photos, &dir.path().join("narrow"), &["--hfov-deg", "60"]);
    assert!(err.contains("not holding the footprint") && err.contains("less than the"), "{err}");
}

#[test]
fn photos_with_only_sea_level_heights_are_refused_until_the_ground_is_given() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let truth = route_frames(&dataset, 1);
    let photos = write_photos(dir.path(), "no-relative", &truth, false, FOCAL_35MM);

    let err = refused_ingest(&photos, &photos, &dir.path().join("refused"), &[]);
    assert!(err.contains("EXIF GPSAltitude") && err.contains("--ground-elevation-m"), "{err}");

    let out = dir.path().join("flight");
    let (text, ingested) = ingest(&photos, &out, &["--ground-elevation-m", &GROUND_M.to_string()]);
    assert!(text.contains("heights above sea level (EXIF GPSAltitude) less --ground-elevation-m 120"), "{text}");
    let (worst_m, worst_h) = worst_errors(&truth, &ingested);
    assert!(worst_m < 0.5 && worst_h < 1.5, "{worst_m} m, {worst_h} m");
    let (code, report) = validate(&out);
    assert_eq!(code, Some(0), "{report}");

    // The sea-level altitude taken as the height (ground 0): V011 sees the scale is wrong.
    let high = dir.path().join("sea-level");
    ingest(&photos, &high, &["--ground-elevation-m", "0"]);
    let (code, report) = validate(&high);
    assert_eq!(code, Some(1), "{report}");
    assert!(report.contains("FAIL V011"), "{report}");
}

#[test]
fn photos_narrower_than_the_paper_camera_make_a_dataset_of_their_own_camera() {
    // A 24 mm-equivalent 4:3 camera (the usual DJI one) sees 71.6 deg: less than the paper
    // camera's 79.9, so its photos cannot give that footprint; a dataset of a 70 deg camera can.
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let truth = route_frames(&dataset, 1);
    let photos = write_photos(dir.path(), "mavic", &truth, true, 24);
    let err = refused_ingest(&photos, &photos, &dir.path().join("paper"), &[]);
    assert!(err.contains("0 usable frame(s)") && err.contains("its lens is too narrow"), "{err}");
    let out = dir.path().join("own-camera");
    let (text, ingested) = ingest(&photos, &out, &["--camera-hfov-deg", "70"]);
    assert!(text.contains("0 not holding the dataset camera's footprint"), "{text}");
    let (worst_m, worst_h) = worst_errors(&truth, &ingested);
    assert!(worst_m < 0.5 && worst_h < 1.5, "{worst_m} m, {worst_h} m");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["preset"]["camera"]["hfov_deg"], 70.0);
    let (code, report) = validate(&out);
    assert_eq!(code, Some(0), "{report}");
    // Appending to a dataset keeps its camera: the flag is refused there.
    let run = uavnav()
        .args(["ingest", "--log"])
        .arg(&photos)
        .args(["--out"])
        .arg(&dataset)
        .args(["--append", "--camera-hfov-deg", "70"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
}
