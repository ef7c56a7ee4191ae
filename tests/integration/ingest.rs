//! Ingesting flights: a rendered route written out as geotagged JPEGs with a CSV log and a DJI
//! SRT track comes back through each format with its positions and class labels; parsers
//! survive arbitrary bytes; bad inputs are reported and leave nothing behind.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use image::ImageEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tempfile::tempdir;
use uavnav::dataset::{tables, FrameRecord, RouteRecord, Source, ROUTES_FILE};

use crate::{build_tiny, fixture, hashes};

pub(crate) fn uavnav() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uavnav"))
}

pub(crate) fn ok(output: Output) -> String {
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(output.status.success(), "{text}\n{}", String::from_utf8_lossy(&output.stderr));
    text
}

/// One IFD (little-endian TIFF) at `offset`: entries `(tag, type, count, value bytes)` sorted by
/// tag; values over four bytes go to a data area right after the IFD.
fn ifd(entries: &[(u16, u16, u32, Vec<u8>)], offset: u32) -> Vec<u8> {
    let data_start = offset + 2 + 12 * entries.len() as u32 + 4;
    let (mut head, mut data) = (Vec::new(), Vec::new());
    head.extend((entries.len() as u16).to_le_bytes());
    for (tag, kind, count, value) in entries {
        head.extend(tag.to_le_bytes());
        head.extend(kind.to_le_bytes());
        head.extend(count.to_le_bytes());
        if value.len() <= 4 {
            let mut inline = value.clone();
            inline.resize(4, 0);
            head.extend(inline);
        } else {
            head.extend((data_start + data.len() as u32).to_le_bytes());
            data.extend(value);
            if data.len() % 2 == 1 {
                data.push(0);
            }
        }
    }
    head.extend(0u32.to_le_bytes());
    head.extend(data);
    head
}

fn rationals(values: &[(u32, u32)]) -> Vec<u8> {
    values.iter().flat_map(|(n, d)| n.to_le_bytes().into_iter().chain(d.to_le_bytes())).collect()
}

fn dms(degrees: f64) -> Vec<u8> {
    let a = degrees.abs();
    let d = a.floor();
    let m = ((a - d) * 60.0).floor();
    let s = ((a - d) * 60.0 - m) * 60.0;
    rationals(&[(d as u32, 1), (m as u32, 1), ((s * 1e6).round() as u32, 1_000_000)])
}

fn ascii(text: &str) -> (u32, Vec<u8>) {
    let mut bytes = text.as_bytes().to_vec();
    bytes.push(0);
    (bytes.len() as u32, bytes)
}

/// What a test photo's EXIF and XMP say.
pub(crate) struct Geotags<'a> {
    pub(crate) lat: f64,
    pub(crate) lon: f64,
    /// EXIF `GPSAltitude`: above sea level.
    pub(crate) gps_altitude_m: f64,
    /// EXIF `GPSImgDirection`, degrees clockwise from north.
    pub(crate) direction_deg: Option<f64>,
    pub(crate) time: &'a str,
    /// EXIF `OffsetTimeOriginal` (`+02:00`): the zone of `time`.
    pub(crate) offset: Option<&'a str>,
    pub(crate) focal_35mm_mm: Option<u16>,
    /// An XMP packet, written as its own APP1 segment after the EXIF one.
    pub(crate) xmp: Option<String>,
}

/// The ground's height above sea level the tests' logs and photos write their sea-level
/// altitudes over.
const GROUND_M: f64 = 35.0;

/// A JPEG of `image` with the EXIF GPS position, sea-level altitude, optional camera direction
/// and 35 mm-equivalent focal length, capture time, and optional XMP packet of `tags`.
pub(crate) fn tagged_jpeg(image: &image::RgbImage, tags: &Geotags) -> Vec<u8> {
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
        .write_image(image.as_raw(), image.width(), image.height(), image::ExtendedColorType::Rgb8)
        .unwrap();
    let (lat, lon) = (tags.lat, tags.lon);
    let (n, dt) = ascii(tags.time);
    let (_, sub) = ascii("00");
    let mut exif_entries = vec![(0x9003, 2, n, dt)];
    if let Some(offset) = tags.offset {
        let (n, zone) = ascii(offset);
        exif_entries.push((0x9011, 2, n, zone));
    }
    exif_entries.push((0x9291, 2, 3, sub));
    if let Some(f) = tags.focal_35mm_mm {
        exif_entries.push((0xA405, 3, 1, f.to_le_bytes().to_vec()));
    }
    let (_, lat_ref) = ascii(if lat < 0.0 { "S" } else { "N" });
    let (_, lon_ref) = ascii(if lon < 0.0 { "W" } else { "E" });
    let (_, true_north) = ascii("T");
    let mut gps_entries = vec![
        (0x0000, 1, 4, vec![2, 3, 0, 0]),
        (0x0001, 2, 2, lat_ref),
        (0x0002, 5, 3, dms(lat)),
        (0x0003, 2, 2, lon_ref),
        (0x0004, 5, 3, dms(lon)),
        (0x0005, 1, 1, vec![0]),
        (0x0006, 5, 1, rationals(&[((tags.gps_altitude_m * 1000.0).round() as u32, 1000)])),
    ];
    if let Some(direction) = tags.direction_deg {
        gps_entries.push((0x0010, 2, 2, true_north));
        gps_entries.push((0x0011, 5, 1, rationals(&[((direction * 1000.0).round() as u32, 1000)])));
    }
    let exif_offset = 8 + 2 + 2 * 12 + 4;
    let exif_ifd = ifd(&exif_entries, exif_offset);
    let gps_offset = exif_offset + exif_ifd.len() as u32;
    let gps_ifd = ifd(&gps_entries, gps_offset);
    let ifd0 = ifd(
        &[(0x8769, 4, 1, exif_offset.to_le_bytes().to_vec()), (0x8825, 4, 1, gps_offset.to_le_bytes().to_vec())],
        8,
    );
    let mut tiff = b"II\x2a\x00\x08\x00\x00\x00".to_vec();
    tiff.extend(ifd0);
    tiff.extend(exif_ifd);
    tiff.extend(gps_ifd);
    let mut app1 = b"\xff\xe1".to_vec();
    app1.extend(((2 + 6 + tiff.len()) as u16).to_be_bytes());
    app1.extend(b"Exif\0\0");
    app1.extend(tiff);
    if let Some(packet) = &tags.xmp {
        let name = b"http://ns.adobe.com/xap/1.0/\0";
        app1.extend(b"\xff\xe1");
        app1.extend(((2 + name.len() + packet.len()) as u16).to_be_bytes());
        app1.extend(name);
        app1.extend(packet.as_bytes());
    }
    let mut out = jpeg[..2].to_vec();
    out.extend(app1);
    out.extend(&jpeg[2..]);
    out
}

/// A JPEG of `rgb` with EXIF GPS position, altitude above sea level, camera direction and
/// capture time.
fn geotagged_jpeg(image: &image::RgbImage, lat: f64, lon: f64, altitude: f64, yaw: f64, time: &str) -> Vec<u8> {
    let tags = Geotags {
        lat,
        lon,
        gps_altitude_m: altitude,
        direction_deg: Some(yaw),
        time,
        offset: None,
        focal_35mm_mm: None,
        xmp: None,
    };
    tagged_jpeg(image, &tags)
}

/// The worst position and height errors of `ingested` against the frames they were taken at,
/// pair by pair, metres.
pub(crate) fn worst_errors<'a>(
    truth: impl Iterator<Item = &'a FrameRecord>,
    ingested: &[(FrameRecord, Vec<u8>)],
) -> (f64, f64) {
    truth.zip(ingested).fold((0.0f64, 0.0f64), |(m, h), (a, (b, _))| {
        (m.max(a.position.distance_to(b.position)), h.max((a.altitude_m - b.altitude_m).abs()))
    })
}

/// Frames of one route of a dataset, in order, with their PNG bytes.
pub(crate) fn route_frames(dataset: &Path, route_id: i32) -> Vec<(FrameRecord, Vec<u8>)> {
    let mut out = Vec::new();
    for path in uavnav::dataset::frame_parts(dataset).unwrap() {
        for batch in tables::open_reader(&path, None).unwrap() {
            let batch = batch.unwrap();
            let records = tables::frame_records(&path, &batch).unwrap();
            let images = tables::Columns::new(&path, &batch).image_bytes().unwrap();
            for (i, r) in records.into_iter().enumerate() {
                if r.route_id == route_id {
                    out.push((r, images.value(i).to_vec()));
                }
            }
        }
    }
    out.sort_by_key(|(r, _)| r.frame_index);
    out
}

fn clock(i: usize) -> (String, String) {
    let seconds = 36_000 + 3 * i;
    let hms = format!("{:02}:{:02}:{:02}", seconds / 3600, seconds / 60 % 60, seconds % 60);
    (format!("2024:01:01 {hms}"), format!("2024-01-01T{hms}Z"))
}

/// Writes the route's frames as geotagged JPEGs (altitudes above sea level, [`GROUND_M`] over the
/// ground) plus a CSV log and an SRT track.
fn write_flight(dir: &Path, frames: &[(FrameRecord, Vec<u8>)]) -> (PathBuf, PathBuf, PathBuf) {
    let jpegs = dir.join("jpegs");
    std::fs::create_dir_all(&jpegs).unwrap();
    let mut csv = String::from("time,lat,lon,altitude,yaw,file\n");
    let mut srt = String::new();
    for (i, (record, png)) in frames.iter().enumerate() {
        let image = image::load_from_memory(png).unwrap().to_rgb8();
        let (exif_time, iso_time) = clock(i);
        let yaw = (90.0 - record.heading_deg).rem_euclid(360.0);
        let (lat, lon) = (record.lat_lon.lat_deg, record.lat_lon.lon_deg);
        let name = format!("frame_{:05}.jpg", i + 1);
        let sea_level = record.altitude_m + GROUND_M;
        std::fs::write(jpegs.join(&name), geotagged_jpeg(&image, lat, lon, sea_level, yaw, &exif_time)).unwrap();
        csv.push_str(&format!("{iso_time},{lat:.9},{lon:.9},{:.3},{yaw:.3},{name}\n", record.altitude_m));
        srt.push_str(&format!(
            "{n}\n00:00:{s:02},000 --> 00:00:{s:02},033\n<font size=\"28\">FrameCnt: {n}, DiffTime: 3000ms\n{date}.000\n\
             [iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [latitude: {lat:.6}] [longitude: {lon:.6}] \
             [rel_alt: {alt:.3} abs_alt: {abs:.3}] </font>\n\n",
            n = i + 1,
            s = (3 * i) % 60,
            date = iso_time.replace('T', " ").trim_end_matches('Z'),
            alt = record.altitude_m,
            abs = record.altitude_m + GROUND_M,
        ));
    }
    let (csv_path, srt_path) = (dir.join("flight.csv"), dir.join("DJI_0001.SRT"));
    std::fs::write(&csv_path, csv).unwrap();
    std::fs::write(&srt_path, srt).unwrap();
    (jpegs, csv_path, srt_path)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

/// `uavnav ingest ARGS --map MAP --out TARGET --append`, TARGET a copy of `dataset`: the ingest's
/// summary, the flight's route and that route's frames.
fn append_to_copy(
    dataset: &Path,
    target: &Path,
    args: &[&std::ffi::OsStr],
    map: &Path,
) -> (String, RouteRecord, Vec<(FrameRecord, Vec<u8>)>) {
    copy_dir(dataset, target);
    let text = ok(uavnav()
        .arg("ingest")
        .args(args)
        .arg("--map")
        .arg(map)
        .arg("--out")
        .arg(target)
        .arg("--append")
        .output()
        .unwrap());
    let routes = tables::read_routes(&target.join(ROUTES_FILE)).unwrap();
    let flight = routes.into_iter().find(|r| r.source == Source::Flight).unwrap();
    let frames = route_frames(target, flight.route_id);
    (text, flight, frames)
}

#[test]
fn a_rendered_route_round_trips_through_exif_csv_and_srt() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let original = route_frames(&dataset, 1);
    assert!(original.len() > 10);
    let (jpegs, csv, srt) = write_flight(dir.path(), &original);
    let map = fixture("dc_crop_320.tif");

    let runs: Vec<(&str, Vec<&std::ffi::OsStr>)> = vec![
        ("exif", vec!["--log".as_ref(), jpegs.as_os_str(), "--ground-elevation-m".as_ref(), "35".as_ref()]),
        ("csv-name", vec!["--log".as_ref(), csv.as_os_str(), "--frames".as_ref(), jpegs.as_os_str()]),
        (
            "csv-time",
            vec![
                "--log".as_ref(),
                csv.as_os_str(),
                "--frames".as_ref(),
                jpegs.as_os_str(),
                "--match".as_ref(),
                "time".as_ref(),
                "--utc-offset-h".as_ref(),
                "0".as_ref(),
            ],
        ),
        ("srt", vec!["--log".as_ref(), srt.as_os_str(), "--frames".as_ref(), jpegs.as_os_str()]),
    ];
    for (name, args) in runs {
        let target = dir.path().join(format!("mixed-{name}"));
        let (text, flight, ingested) = append_to_copy(&dataset, &target, &args, &map);
        assert!(text.contains(&format!("{} frames", original.len())), "{name}: {text}");
        assert!(text.contains("0 without a record"), "{name}: {text}");

        assert_eq!(flight.mode, "flight");
        assert_eq!(flight.source_files.len(), flight.source_sha256.len());
        assert!(flight.source_sha256.iter().all(|h| h.len() == 64));
        let rendered = route_frames(&target, 1);
        assert_eq!(ingested.len(), rendered.len(), "{name}");
        let worst = rendered
            .iter()
            .zip(&ingested)
            .map(|((a, _), (b, _))| a.position.distance_to(b.position))
            .fold(0.0, f64::max);
        eprintln!("{name}: {} frames, worst position error {worst:.4} m", ingested.len());
        for ((a, _), (b, png)) in rendered.iter().zip(&ingested) {
            let error = a.position.distance_to(b.position);
            assert!(error < 0.5, "{name}: frame {} is {error:.3} m off", a.frame_index);
            assert_eq!((a.class_id, a.next_class_id), (b.class_id, b.next_class_id), "{name}: frame {}", a.frame_index);
            assert_eq!(b.source, Source::Flight);
            let image = image::load_from_memory(png).unwrap();
            assert_eq!((image.width(), image.height()), (320, 180));
        }
        let run = uavnav().arg("validate").arg(&target).output().unwrap();
        assert_eq!(run.status.code(), Some(0), "{name}: {}", String::from_utf8_lossy(&run.stdout));
    }

    // A dataset of the flight alone, with classes of its own.
    let alone = dir.path().join("alone");
    let text = ok(uavnav()
        .args(["ingest", "--log"])
        .arg(&csv)
        .arg("--frames")
        .arg(&jpegs)
        .arg("--map")
        .arg(&map)
        .arg("--out")
        .arg(&alone)
        .args(["--classes", "4", "--split", "test"])
        .output()
        .unwrap());
    assert!(text.contains("dataset: 1 routes"), "{text}");
    let run = uavnav().arg("validate").arg(&alone).output().unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", String::from_utf8_lossy(&run.stdout));
}

/// The route's track as each DJI firmware family writes its SRT (name, text, what the ingest's
/// summary must say of the latitude/longitude order). Values to six decimals, heights to 0.1 m.
fn firmware_tracks(frames: &[(FrameRecord, Vec<u8>)]) -> Vec<(&'static str, String, Option<&'static str>)> {
    let mut older = String::new();
    let (mut phantom, mut metres, mut lat_first) = (String::new(), String::new(), String::new());
    let home = &frames[0].0.lat_lon;
    for (i, (record, _)) in frames.iter().enumerate() {
        let (lat, lon, h) = (record.lat_lon.lat_deg, record.lat_lon.lon_deg, record.altitude_m);
        let n = i + 1;
        let cue = format!("{n}\n00:00:{s:02},000 --> 00:00:{s:02},033\n", s = (3 * i) % 60);
        let seconds = 36_000 + 3 * i;
        let (hh, mm, ss) = (seconds / 3600, seconds / 60 % 60, seconds % 60);
        // `SrtCnt : N`, spaced colons, `longtitude`, milliseconds then microseconds; the height
        // above sea level in `[altitude: ...]`.
        older.push_str(&format!(
            "{cue}<font size=\"36\">SrtCnt : {n}, DiffTime : 3000ms\n2024-01-01 {hh:02}:{mm:02}:{ss:02},000,{micro:03}\n\
             [iso : 110] [shutter : 1/200.0] [fnum : 280] [ev : 0] [ct : 5064] [color_md : default] [focal_len : 240] \
             [latitude: {lat:.6}] [longtitude: {lon:.6}] [altitude: {sea:.6}] </font>\n\n",
            micro = i % 1000,
            sea = h + GROUND_M,
        ));
        let home_line = |a: f64, b: f64| format!("HOME({a:.6},{b:.6}) 2024.01.01 {hh:02}:{mm:02}:{ss:02}\n");
        phantom.push_str(&format!(
            "{cue}{}GPS({lon:.6},{lat:.6},19) BAROMETER:{h:.1}\nISO:100 Shutter:60 EV: Fnum:F2.2\n\n",
            home_line(home.lon_deg, home.lat_deg)
        ));
        metres.push_str(&format!(
            "{cue}{}GPS({lat:.6},{lon:.6},0.0M) BAROMETER:{h:.1}M\n\n",
            home_line(home.lat_deg, home.lon_deg)
        ));
        // A Phantom-style track written latitude first without the `M`: only the map can tell.
        lat_first.push_str(&format!(
            "{cue}{}GPS({lat:.6},{lon:.6},19) BAROMETER:{h:.1}\n\n",
            home_line(home.lat_deg, home.lon_deg)
        ));
    }
    vec![
        ("older", older, None),
        ("phantom", phantom, Some("read as the form writes them")),
        ("metres", metres, Some("read as the form writes them")),
        ("lat-first", lat_first, Some("read exchanged")),
    ]
}

#[test]
fn srt_tracks_of_every_firmware_family_give_the_route_back() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let original = route_frames(&dataset, 1);
    let (jpegs, _, _) = write_flight(dir.path(), &original);
    let map = fixture("dc_crop_320.tif");
    for (name, track, order) in firmware_tracks(&original) {
        let srt = dir.path().join(format!("{name}.SRT"));
        std::fs::write(&srt, track).unwrap();
        let target = dir.path().join(format!("with-{name}"));
        let mut args = vec!["--log".as_ref(), srt.as_os_str(), "--frames".as_ref(), jpegs.as_os_str()];
        if name == "older" {
            // Its heights are above sea level: refused without the ground's elevation, which is
            // named.
            let err = refused_ingest(&srt, &jpegs, &dir.path().join("older-refused"), &[]);
            assert!(err.contains("SRT [altitude: ...]") && err.contains("--ground-elevation-m"), "{err}");
            args.extend([std::ffi::OsStr::new("--ground-elevation-m"), std::ffi::OsStr::new("35")]);
        }
        let (text, _, ingested) = append_to_copy(&dataset, &target, &args, &map);
        assert!(text.contains(&format!("{} frames", original.len())), "{name}: {text}");
        assert!(text.contains("0 unparseable entries"), "{name}: {text}");
        match order {
            Some(said) => assert!(text.contains("order: ") && text.contains(said), "{name}: {text}"),
            None => assert!(!text.contains("order: "), "{name}: {text}"),
        }
        assert_eq!(ingested.len(), original.len(), "{name}");
        let (worst_m, worst_h) = worst_errors(original.iter().map(|(r, _)| r), &ingested);
        eprintln!("{name}: worst position error {worst_m:.3} m, worst height error {worst_h:.3} m");
        assert!(worst_m < 0.5, "{name}: a frame {worst_m:.3} m off");
        assert!(worst_h < 1.5, "{name}: a height {worst_h:.3} m off");
        let run = uavnav().arg("validate").arg(&target).output().unwrap();
        assert_eq!(run.status.code(), Some(0), "{name}: {}", String::from_utf8_lossy(&run.stdout));
    }
}

#[test]
fn bad_lines_stray_frames_and_unreadable_images_are_reported_and_the_rest_kept() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let original = route_frames(&dataset, 1);
    let (jpegs, csv, _) = write_flight(dir.path(), &original);
    let map = fixture("dc_crop_320.tif");
    let mut text = std::fs::read_to_string(&csv).unwrap();
    text.push_str("2024-01-01T11:00:00Z,not-a-latitude,-77.0,80,0,x.jpg\n");
    text.push_str("2024-01-01T11:00:03Z,NaN,-77.0,80,0,y.jpg\n");
    std::fs::write(&csv, text).unwrap();
    std::fs::write(jpegs.join("stray_99999.jpg"), b"not an image").unwrap();
    std::fs::write(jpegs.join("frame_00002.jpg"), b"truncated").unwrap();
    let out = dir.path().join("flight");
    let report = ok(uavnav()
        .args(["ingest", "--log"])
        .arg(&csv)
        .arg("--frames")
        .arg(&jpegs)
        .arg("--map")
        .arg(&map)
        .arg("--out")
        .arg(&out)
        .args(["--classes", "4"])
        .output()
        .unwrap());
    let line = original.len() + 2;
    assert!(report.contains(&format!("flight.csv:{line}: latitude \"not-a-latitude\" is not a number")), "{report}");
    assert!(report.contains("1 unparseable entries") && report.contains("1 invalid"), "{report}");
    assert!(
        report.contains("1 without a record") && report.contains("stray_99999.jpg: no log record names it"),
        "{report}"
    );
    assert!(report.contains("1 unreadable") && report.contains("frame_00002.jpg"), "{report}");
    assert!(report.contains(&format!("{} frames", original.len() - 1)), "{report}");
}

#[test]
fn a_log_off_the_map_is_refused_and_an_append_target_is_left_untouched() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let original = route_frames(&dataset, 1);
    let (jpegs, csv, _) = write_flight(dir.path(), &original);
    let shifted: String = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, line)| {
            if i == 0 {
                return format!("{line}\n");
            }
            let mut cells: Vec<String> = line.split(',').map(str::to_string).collect();
            cells[1] = format!("{:.9}", cells[1].parse::<f64>().unwrap() + 1.0);
            format!("{}\n", cells.join(","))
        })
        .collect();
    std::fs::write(&csv, shifted).unwrap();
    let before = hashes(&dataset);
    let run = uavnav()
        .args(["ingest", "--log"])
        .arg(&csv)
        .arg("--frames")
        .arg(&jpegs)
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(&dataset)
        .arg("--append")
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("flight.csv") && err.contains("no usable record falls on the map"), "{err}");
    assert_eq!(before, hashes(&dataset));
    let leftovers: Vec<_> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(leftovers.iter().all(|n| !n.contains(".partial-")), "{leftovers:?}");

    let run = uavnav()
        .args(["ingest", "--log", "/nonexistent/log.csv", "--frames"])
        .arg(&jpegs)
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("/nonexistent/log.csv"));
    assert!(!dir.path().join("x").exists());
}

/// Runs an ingest onto the tiny map that must be refused: exit 2 and nothing at `out`.
/// Returns the error text.
pub(crate) fn refused_ingest(log: &Path, frames: &Path, out: &Path, extra: &[&str]) -> String {
    let run = uavnav()
        .args(["ingest", "--log"])
        .arg(log)
        .arg("--frames")
        .arg(frames)
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(!out.exists(), "{} was written", out.display());
    String::from_utf8_lossy(&run.stderr).into_owned()
}

#[test]
fn matching_by_time_against_a_shifted_clock_names_the_offset_and_the_flags() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let (jpegs, csv, _) = write_flight(dir.path(), &route_frames(&dataset, 1));
    let out = dir.path().join("x");
    let err =
        refused_ingest(&csv, &jpegs, &out, &["--match", "time", "--time-offset-s", "1000", "--utc-offset-h", "0"]);
    assert!(err.contains("0 usable frame(s)"), "{err}");
    assert!(err.contains("nearest log record is 1000.000 s away"), "{err}");
    assert!(err.contains("--time-column") && err.contains("--time-offset-s 1000 s"), "{err}");
}

/// Ingests a flight into a dataset of its own at `out` (4 classes) on the test map; its report.
fn ingested_alone(log: &Path, frames: Option<&Path>, out: &Path, extra: &[&str]) -> String {
    let mut command = uavnav();
    command.args(["ingest", "--log"]).arg(log);
    match frames {
        Some(frames) => command.arg("--frames").arg(frames),
        // A geotagged folder: its altitudes are above sea level.
        None => command.args(["--ground-elevation-m", "35"]),
    };
    ok(command
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(out)
        .args(["--classes", "4"])
        .args(extra)
        .output()
        .unwrap())
}

/// The flight's CSV log as some autopilots write it: seconds from take-off first, then UTC
/// date-times, and no frame-file column (so frames are matched by EXIF time).
fn two_clock_log(dir: &Path, frames: &[(FrameRecord, Vec<u8>)]) -> PathBuf {
    let mut csv = String::from("time_s,datetime_utc,lat,lon,altitude,yaw\n");
    for (i, (record, _)) in frames.iter().enumerate() {
        let (_, iso_time) = clock(i);
        let yaw = (90.0 - record.heading_deg).rem_euclid(360.0);
        let (lat, lon) = (record.lat_lon.lat_deg, record.lat_lon.lon_deg);
        csv.push_str(&format!(
            "{:.1},{iso_time},{lat:.9},{lon:.9},{:.3},{yaw:.3}\n",
            3.0 * i as f64,
            record.altitude_m
        ));
    }
    let path = dir.join("two-clocks.csv");
    std::fs::write(&path, csv).unwrap();
    path
}

#[test]
fn a_log_with_two_clocks_is_matched_by_its_date_times() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let frames = route_frames(&dataset, 1);
    let (jpegs, _, _) = write_flight(dir.path(), &frames);
    let log = two_clock_log(dir.path(), &frames);
    let out = dir.path().join("flight");
    // Its date-times are UTC, the frames' EXIF times local without an offset: the camera kept UTC.
    let text = ingested_alone(&log, Some(&jpegs), &out, &["--utc-offset-h", "0"]);
    assert!(text.contains(&format!("{} frames", frames.len())), "{text}");
    let flight = tables::read_routes(&out.join(ROUTES_FILE)).unwrap()[0].route_id;
    let ingested = route_frames(&out, flight);
    assert_eq!(ingested.len(), frames.len());
    for ((a, _), (b, _)) in frames.iter().zip(&ingested) {
        assert!(a.position.distance_to(b.position) < 0.5, "frame {} is off", a.frame_index);
    }

    // Told to use the take-off clock, it cannot match, and says which column, by how much, and
    // which flags fix it.
    let err = refused_ingest(&log, &jpegs, &dir.path().join("x"), &["--time-column", "time_s"]);
    assert!(err.contains("(column \"time_s\")"), "{err}");
    // The first frame's EXIF time (2024-01-01T10:00:00Z) against the log's last time stamp.
    let gap = 1_704_103_200.0 - 3.0 * (frames.len() - 1) as f64;
    assert!(err.contains(&format!("the closest frame is {gap:.3} s from a log time")), "{err}");
    assert!(err.contains(&format!("--time-offset-s {gap:.3} would align it")), "{err}");
    assert!(err.contains("--time-column") && err.contains("--time-offset-s"), "{err}");
}

#[test]
fn exif_with_overlapping_ifd_offsets_is_read_leniently() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let frames = route_frames(&dataset, 1);
    let (jpegs, _, _) = write_flight(dir.path(), &frames);
    // Point IFD0's next-IFD offset at the Exif IFD it already links to: a strict reader stops
    // at "already visited IFD"; the GPS and time tags are intact.
    let mut names: Vec<PathBuf> = std::fs::read_dir(&jpegs).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    // SOI (2) + APP1 marker and length (4) + "Exif\0\0" (6) + header (8) + count (2) + 2 entries.
    let next_ifd_at = 2 + 4 + 6 + 8 + 2 + 2 * 12;
    let exif_ifd_offset = 8u32 + 2 + 2 * 12 + 4;
    for path in &names {
        let mut bytes = std::fs::read(path).unwrap();
        assert_eq!(bytes[next_ifd_at..next_ifd_at + 4], [0, 0, 0, 0]);
        bytes[next_ifd_at..next_ifd_at + 4].copy_from_slice(&exif_ifd_offset.to_le_bytes());
        std::fs::write(path, bytes).unwrap();
    }
    let strict = ::exif::Reader::new()
        .read_from_container(&mut std::io::BufReader::new(std::fs::File::open(&names[0]).unwrap()));
    assert!(strict.is_err(), "the edit should break a strict reader");
    let out = dir.path().join("flight");
    let text = ingested_alone(&jpegs, None, &out, &[]);
    assert!(text.contains(&format!("{} frames", frames.len())), "{text}");
}

#[test]
fn a_folder_whose_exif_cannot_be_read_is_refused_with_the_first_reasons() {
    let dir = tempdir().unwrap();
    let jpegs = dir.path().join("jpegs");
    std::fs::create_dir(&jpegs).unwrap();
    let image = image::RgbImage::from_fn(64, 36, |x, y| image::Rgb([x as u8, y as u8, 90]));
    for i in 0..5 {
        // Plain JPEGs: no EXIF, so no position.
        image.save(jpegs.join(format!("frame_{i:03}.jpg"))).unwrap();
    }
    let err = refused_ingest(&jpegs, &jpegs, &dir.path().join("d"), &[]);
    assert!(err.contains("5 entries unreadable"), "{err}");
    assert!(err.contains("frame_000.jpg") && err.contains("and 2 more"), "{err}");
}

/// Random bytes and random edits of valid inputs.
fn mutations(seed: u64, valid: &[u8], count: usize) -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|i| {
            if i % 4 == 0 {
                let n = rng.random_range(0..512);
                return (0..n).map(|_| rng.random()).collect();
            }
            let mut bytes = valid.to_vec();
            for _ in 0..rng.random_range(1..8) {
                if bytes.is_empty() {
                    break;
                }
                let at = rng.random_range(0..bytes.len());
                match rng.random_range(0..4) {
                    0 => bytes[at] = rng.random(),
                    1 => bytes.truncate(at),
                    2 => bytes.insert(at, *b",:[]-\n. 0e\"".get(rng.random_range(0..12)).unwrap_or(&b'9')),
                    _ => {
                        bytes.remove(at);
                    }
                }
            }
            bytes
        })
        .collect()
}

#[test]
fn parsers_never_panic_on_arbitrary_bytes() {
    use uavnav::ingest::log::{csv, exif, srt};
    let csv_text =
        b"time,lat,lon,altitude,yaw,file\n2024-01-01T10:00:00Z,38.9,-77.0,80,90,a.jpg\n1.5,38.9,-77.0,80,,b.jpg\n";
    for bytes in mutations(1, csv_text, 3000) {
        let text = String::from_utf8_lossy(&bytes);
        let _ = csv::parse(&text, "fuzz.csv", &csv::CsvOptions::default());
    }
    let srt_text = b"1\n00:00:00,000 --> 00:00:00,033\nFrameCnt: 1, DiffTime: 33ms\n2023-05-01 12:00:00.123\n[latitude: 38.8977] [longitude: -77.0365] [rel_alt: 80.0 abs_alt: 120.5]\n\n2\n00:00:01,000 --> 00:00:01,033\nGPS(-77.0,38.9,80)\n";
    for bytes in mutations(2, srt_text, 3000) {
        let _ = srt::parse(&String::from_utf8_lossy(&bytes), "fuzz.srt");
    }
    let image = image::RgbImage::from_pixel(16, 16, image::Rgb([90, 120, 60]));
    let jpeg = geotagged_jpeg(&image, 38.9, -77.03, 80.0, 45.0, "2024:01:01 10:00:00");
    assert!(exif::record_from_bytes(&jpeg, 0, "x.jpg").is_ok());
    for bytes in mutations(3, &jpeg[..jpeg.len().min(400)], 3000) {
        let _ = exif::record_from_bytes(&bytes, 0, "fuzz.jpg");
    }
}

/// The route's track as the log tools export it, ten rows a second with two rows without a fix
/// first, interpolated between the frames (which fall on rows): an AirData UAV CSV and a DJI
/// flight record converted to CSV, each in its own header, heights in feet.
fn tool_logs(frames: &[(FrameRecord, Vec<u8>)]) -> Vec<(&'static str, String)> {
    let mut airdata = String::from(
        "time(millisecond),datetime(utc),latitude,longitude,height_above_takeoff(feet),altitude_above_seaLevel(feet),\
         height_sonar(feet),speed(mph),distance(feet),satellites,gpslevel,voltage(v),max_altitude(feet), \
         compass_heading(degrees),pitch(degrees),roll(degrees),isPhoto,isVideo,gimbal_heading(degrees),\
         gimbal_pitch(degrees)\n",
    );
    let mut record = String::from(
        "sep=,\nCUSTOM.date [local],CUSTOM.updateTime [local],OSD.flyTime [s],OSD.latitude,OSD.longitude,\
         OSD.height [ft],OSD.altitude [ft],OSD.yaw,GIMBAL.yaw,GIMBAL.pitch,CAMERA.isPhoto,CAMERA.isVideo\n",
    );
    // The log starts 0.5 s before the first frame (10:00:00), whose clock is the frames' EXIF one.
    let start_ms: i64 = 36_000_000 - 500;
    let feet = |m: f64| m / 0.3048;
    let mut row = |ms: i64, lat: f64, lon: f64, height: f64, yaw: f64| {
        let total = start_ms + ms;
        let (seconds, hundredths) = (total / 1000, (total % 1000) / 10);
        let (h, m, s) = (seconds / 3600, seconds / 60 % 60, seconds % 60);
        airdata.push_str(&format!(
            "{ms},2024-01-01 {h:02}:{m:02}:{s:02},{lat:.8},{lon:.8},{:.1},{:.1},0,20.1,0,14,5,15.2,400, {yaw:.1},0,0,0,0,\
             {yaw:.1},-90.0\n",
            feet(height),
            feet(height + 35.0)
        ));
        let (h12, meridiem) = (if h % 12 == 0 { 12 } else { h % 12 }, if h < 12 { "AM" } else { "PM" });
        let dji_yaw = if yaw > 180.0 { yaw - 360.0 } else { yaw };
        record.push_str(&format!(
            "1/1/2024,{h12}:{m:02}:{s:02}.{hundredths:02} {meridiem},{:.1},{lat:.8},{lon:.8},{:.1},{:.1},{dji_yaw:.1},\
             {dji_yaw:.1},-90.0,,\n",
            ms as f64 / 1000.0,
            feet(height),
            feet(height + 35.0)
        ));
    };
    row(0, 0.0, 0.0, 0.0, 0.0);
    row(100, 0.0, 0.0, 0.0, 0.0);
    for pair in frames.windows(2) {
        let (a, b) = (&pair[0].0, &pair[1].0);
        let yaw = (90.0 - a.heading_deg).rem_euclid(360.0);
        let first_ms = 500 + 3000 * i64::from(a.frame_index);
        for k in 0..30 {
            let f = f64::from(k) / 30.0;
            let lerp = |x: f64, y: f64| x + (y - x) * f;
            row(
                first_ms + 100 * i64::from(k),
                lerp(a.lat_lon.lat_deg, b.lat_lon.lat_deg),
                lerp(a.lat_lon.lon_deg, b.lat_lon.lon_deg),
                lerp(a.altitude_m, b.altitude_m),
                yaw,
            );
        }
    }
    let last = &frames[frames.len() - 1].0;
    let yaw = (90.0 - last.heading_deg).rem_euclid(360.0);
    row(500 + 3000 * i64::from(last.frame_index), last.lat_lon.lat_deg, last.lat_lon.lon_deg, last.altitude_m, yaw);
    vec![("airdata", airdata), ("dji-record", record)]
}

#[test]
fn airdata_and_dji_flight_record_csvs_give_the_route_back() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let original = route_frames(&dataset, 1);
    assert_eq!(original[0].0.frame_index, 0);
    let (jpegs, _, _) = write_flight(dir.path(), &original);
    for (name, text) in tool_logs(&original) {
        let log = dir.path().join(format!("{name}.csv"));
        std::fs::write(&log, &text).unwrap();
        let out = dir.path().join(name);
        // AirData's clock is UTC, the frames' EXIF times local without an offset: refused until
        // the zone is given. The DJI record's clock is local, as the frames' are.
        let extra: &[&str] = if name == "airdata" {
            let err = refused_ingest(&log, &jpegs, &dir.path().join(format!("{name}-zoneless")), &[]);
            assert!(
                err.contains("the two disagree by the camera's time zone") && err.contains("--utc-offset-h"),
                "{err}"
            );
            &["--utc-offset-h", "0"]
        } else {
            &[]
        };
        let summary = ingested_alone(&log, Some(&jpegs), &out, extra);
        assert!(summary.contains("matched by time"), "{name}: {summary}");
        assert!(summary.contains("(2 without a fix)"), "{name}: {summary}");
        assert!(summary.contains(&format!("{} frames", original.len())), "{name}: {summary}");
        let route = tables::read_routes(&out.join(ROUTES_FILE)).unwrap()[0].route_id;
        let ingested = route_frames(&out, route);
        assert_eq!(ingested.len(), original.len(), "{name}");
        let (worst_m, worst_h) = worst_errors(original.iter().map(|(r, _)| r), &ingested);
        eprintln!("{name}: worst position error {worst_m:.3} m, worst height error {worst_h:.3} m");
        assert!(worst_m < 0.5 && worst_h < 1.5, "{name}: {worst_m} m, {worst_h} m");
        let run = uavnav().arg("validate").arg(&out).output().unwrap();
        assert_eq!(run.status.code(), Some(0), "{name}: {}", String::from_utf8_lossy(&run.stdout));

        // The DJI record's local clock against frames whose EXIF says they were taken at 10:00
        // local, two hours ahead of UTC: put back on the local clock, they match.
        if name == "dji-record" {
            let zoned = dir.path().join("zoned");
            std::fs::create_dir_all(&zoned).unwrap();
            for (i, (frame, png)) in original.iter().enumerate() {
                let image = image::load_from_memory(png).unwrap().to_rgb8();
                let (time, _) = clock(i);
                let tags = Geotags {
                    lat: frame.lat_lon.lat_deg,
                    lon: frame.lat_lon.lon_deg,
                    gps_altitude_m: frame.altitude_m + GROUND_M,
                    direction_deg: None,
                    time: &time,
                    offset: Some("+02:00"),
                    focal_35mm_mm: None,
                    xmp: None,
                };
                std::fs::write(zoned.join(format!("frame_{:05}.jpg", i + 1)), tagged_jpeg(&image, &tags)).unwrap();
            }
            let text = ingested_alone(&log, Some(&zoned), &dir.path().join("zoned-flight"), &[]);
            assert!(text.contains(&format!("{} frames", original.len())), "{text}");
        }

        // A unit it does not read is refused by name, and nothing is written.
        let strange = dir.path().join(format!("{name}-furlongs.csv"));
        std::fs::write(&strange, text.replace("(feet)", "(furlongs)").replace("[ft]", "[furlongs]")).unwrap();
        let err = refused_ingest(&strange, &jpegs, &dir.path().join(format!("{name}-refused")), &[]);
        assert!(err.contains("unit \"furlongs\" is not a length"), "{name}: {err}");
    }
}
