//! Ingest from a video: an H.264 clip rendered from the map with its DJI SRT track becomes a
//! route whose every frame is the video frame its block names, at the block's position; the
//! track's defects are counted and named; a video FFmpeg cannot read is refused by name.

use std::process::{Command, Output};

use image::RgbImage;
use tempfile::tempdir;
use uavnav::camera::{Camera, Renderer};
use uavnav::dataset::manifest::Manifest;
use uavnav::dataset::{frames_file, tables, Split, ROUTES_FILE};
use uavnav::geo::{MapPoint, OpenOptions, Orthophoto};
use uavnav::ingest::video::write_synthetic_clip;
use uavnav::validate::validate;

use crate::fixture;

fn ingest(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_uavnav")).arg("ingest").args(args).output().unwrap()
}

/// `uavnav ingest --video VIDEO [--log LOG] --every-s 1 --map MAP --out OUT`.
fn ingest_clip(
    video: &std::path::Path,
    log: Option<&std::path::Path>,
    map: &std::path::Path,
    out: &std::path::Path,
) -> Output {
    let mut args: Vec<&std::ffi::OsStr> = vec!["--video".as_ref(), video.as_os_str()];
    if let Some(log) = log {
        args.extend(["--log".as_ref(), log.as_os_str()]);
    }
    args.extend([
        "--every-s".as_ref(),
        "1".as_ref(),
        "--map".as_ref(),
        map.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    ingest(&args)
}

/// Mean absolute difference of two RGB images of one size.
fn difference(a: &RgbImage, b: &RgbImage) -> f64 {
    let sum: u64 = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| u64::from(x.abs_diff(*y))).sum();
    sum as f64 / a.as_raw().len() as f64
}

#[test]
fn a_rendered_clip_ingests_with_every_frame_at_its_true_position() {
    let dir = tempdir().unwrap();
    let map_path = fixture("dc_crop_320.tif");
    let map = Orthophoto::open(&map_path, &OpenOptions::default()).unwrap();
    // 640x360 frames (ingest fits them to 320x180), 30 m/s at 10 fps: 3 m between frames, so
    // a frame off by one lands 3 m from its block.
    let camera = Camera { width_px: 640, height_px: 360, ..Camera::paper() };
    let line = (MapPoint::new(329_400.0, 4_314_400.0), MapPoint::new(329_900.0, 4_314_900.0));
    let clip = write_synthetic_clip(&map, &camera, line, 80.0, 30.0, 10.0, 20.0, dir.path(), "DJI_0001").unwrap();
    assert_eq!(clip.poses.len(), 200);
    // The track's defects of a real one: half a second past the video's end (a longer
    // flight's track), block 58 lost, and block 122 counted as 121 again.
    let longer = write_synthetic_clip(&map, &camera, line, 80.0, 30.0, 10.0, 20.5, dir.path(), "longer").unwrap();
    let srt = std::fs::read_to_string(&longer.track).unwrap();
    let blocks: Vec<String> = srt
        .split("\n\n")
        .filter(|b| !b.trim().is_empty())
        .enumerate()
        .filter(|(i, _)| *i != 57)
        .map(|(i, b)| if i == 121 { b.replace("FrameCnt: 122,", "FrameCnt: 121,") } else { b.to_string() })
        .collect();
    std::fs::write(&clip.track, blocks.join("\n\n") + "\n\n").unwrap();

    // Every frame with a track block taken (198 of 200): a selection longer than ffmpeg's flat sums allow.
    let all = dir.path().join("all");
    let args: Vec<&std::ffi::OsStr> = vec![
        "--video".as_ref(),
        clip.video.as_os_str(),
        "--every-s".as_ref(),
        "0.1".as_ref(),
        "--map".as_ref(),
        map_path.as_os_str(),
        "--out".as_ref(),
        all.as_os_str(),
    ];
    let output = ingest(&args);
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(output.status.success(), "{text}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(text.contains("198 taken"), "{text}");

    let out = dir.path().join("d");
    let output = ingest_clip(&clip.video, None, &map_path, &out);
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(output.status.success(), "{text}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(
        text.contains("video: 200 frames of 640x360 at 10.000 fps; 20 taken, one every 1 s; track blocks: 2 missing, 1 repeated, 5 past the video's end"),
        "{text}"
    );
    assert!(text.contains("FrameCnt 201: the video has frames 1 to 200"), "{text}");
    assert!(text.contains("0 turned to face the track"), "{text}");

    let manifest = Manifest::read(&out).unwrap();
    let video = manifest.ingested[0].video.as_ref().unwrap();
    let counts: Vec<u64> = video.taken.iter().map(|f| f.frame_count).collect();
    assert_eq!(counts, (0..20).map(|k| 1 + 10 * k).collect::<Vec<u64>>());
    assert_eq!(video.video_sha256, uavnav::dataset::manifest::sha256_file(&clip.video).unwrap().0);
    for f in &video.taken {
        assert!((f.video_time_s - (f.frame_count - 1) as f64 / 10.0).abs() < 1e-3, "{f:?}");
    }
    let routes = tables::read_routes(&out.join(ROUTES_FILE)).unwrap();
    assert_eq!(routes[0].source_files[1], format!("{}#frame=1", clip.video.display()));
    assert!(routes[0].source_sha256[1..].iter().all(|s| *s == video.video_sha256));

    // Every frame at its block's position, and its picture the video frame the block names
    // (closer to it than to either neighbour, 3 m away).
    let path = out.join(frames_file(Split::Train));
    let renderer = Renderer::new(&map);
    let mut rgb = vec![0u8; camera.buffer_len()];
    let mut view = |i: usize| {
        renderer.render_into(&camera, &clip.poses[i], &mut rgb).unwrap();
        let full = RgbImage::from_raw(camera.width_px, camera.height_px, rgb.clone()).unwrap();
        image::imageops::resize(&full, 320, 180, image::imageops::FilterType::CatmullRom)
    };
    let mut checked = 0;
    for batch in tables::open_reader(&path, None).unwrap() {
        let batch = batch.unwrap();
        let records = tables::frame_records(&path, &batch).unwrap();
        let images = tables::Columns::new(&path, &batch).image_bytes().unwrap();
        for (i, record) in records.iter().enumerate() {
            let n = video.taken[record.frame_index as usize].frame_count as usize - 1;
            let truth = clip.poses[n].position;
            assert!(record.position.distance_to(truth) < 0.5, "frame {n}: {:?} vs {truth:?}", record.position);
            let picture = image::load_from_memory(images.value(i)).unwrap().to_rgb8();
            let own = difference(&picture, &view(n));
            for other in [n.saturating_sub(1), (n + 1).min(199)].into_iter().filter(|o| *o != n) {
                let theirs = difference(&picture, &view(other));
                assert!(own < theirs, "frame {n}: {own:.2} from its view, {theirs:.2} from frame {other}'s");
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 20);
    let report = validate(&out, &indicatif::ProgressBar::hidden());
    assert!(report.passed, "{}", report.to_text());
}

#[test]
fn a_video_ffmpeg_cannot_read_is_refused_by_name_and_nothing_is_written() {
    let dir = tempdir().unwrap();
    let video = dir.path().join("DJI_0002.MP4");
    std::fs::write(&video, b"not a video at all").unwrap();
    std::fs::write(
        dir.path().join("DJI_0002.SRT"),
        "1\n00:00:00,000 --> 00:00:00,100\nFrameCnt: 1\n2024-01-01 10:00:00.000\n[latitude: 38.965109] [longitude: -76.964499] [rel_alt: 80.0 abs_alt: 100.0]\n\n",
    )
    .unwrap();
    let out = dir.path().join("d");
    let map = fixture("dc_crop_320.tif");
    let output = ingest(&[
        "--video".as_ref(),
        video.as_os_str(),
        "--map".as_ref(),
        map.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("DJI_0002.MP4: ffprobe cannot read it"), "{stderr}");
    assert!(!out.exists());
}

/// An AirData export of a flight holding two recordings, 10 rows a second: a 2 s clip, then the
/// 12 s of `clip` (its frame `n` at `start_s + n / fps`), with rows before, between and after in
/// which the camera does not record.
fn airdata_log(map: &Orthophoto, clip: &uavnav::ingest::video::SyntheticClip, start_s: f64) -> String {
    let (first, last) = (clip.poses[0].position, clip.poses[clip.poses.len() - 1].position);
    let video_s = clip.poses.len() as f64 / 10.0;
    let step = ((last.x_m - first.x_m) / (video_s - 0.1), (last.y_m - first.y_m) / (video_s - 0.1));
    let mut text = String::from(
        "time(millisecond),datetime(utc),latitude,longitude,height_above_takeoff(feet), compass_heading(degrees),gimbal_pitch(degrees),isVideo\n",
    );
    for row in 0..((start_s + video_s + 3.0) * 10.0) as usize {
        let t = row as f64 / 10.0;
        let since = t - start_s;
        let position = MapPoint::new(first.x_m + step.0 * since, first.y_m + step.1 * since);
        let ll = map.georef.to_wgs84(&[position]).unwrap()[0];
        let recording = (1.0..3.0).contains(&t) || (0.0..video_s - 0.05).contains(&since);
        let seconds = 36_000 + t.floor() as u64;
        text.push_str(&format!(
            "{},2024-01-01 {:02}:{:02}:{:02},{:.8},{:.8},{:.2},45.0,{},{}\n",
            row * 100,
            seconds / 3600,
            seconds / 60 % 60,
            seconds % 60,
            ll.lat_deg,
            ll.lon_deg,
            80.0 / 0.3048,
            // The gimbal tilted up to look ahead, 6 s into the clip, for a tenth of a second.
            if (6.0..6.05).contains(&since) { -60.0 } else { -90.0 },
            u8::from(recording)
        ));
    }
    text
}

#[test]
fn a_clip_is_placed_on_a_csv_log_by_the_rows_that_say_the_camera_recorded() {
    let dir = tempdir().unwrap();
    let map_path = fixture("dc_crop_320.tif");
    let map = Orthophoto::open(&map_path, &OpenOptions::default()).unwrap();
    let camera = Camera { width_px: 640, height_px: 360, ..Camera::paper() };
    let line = (MapPoint::new(329_400.0, 4_314_400.0), MapPoint::new(329_900.0, 4_314_900.0));
    let clip = write_synthetic_clip(&map, &camera, line, 80.0, 30.0, 10.0, 12.0, dir.path(), "DJI_0003").unwrap();
    let log = dir.path().join("airdata.csv");
    std::fs::write(&log, airdata_log(&map, &clip, 5.0)).unwrap();
    let out = dir.path().join("d");
    let output = ingest_clip(&clip.video, Some(&log), &map_path, &out);
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(output.status.success(), "{text}\n{}", String::from_utf8_lossy(&output.stderr));
    eprintln!("{text}");
    // 200 rows: 120 recording the clip, 20 an earlier clip, 60 not recording.
    assert!(text.contains("recording: the video (12.0 s) is the log's recording 2 of 2 (12.0 s"), "{text}");
    assert!(text.contains("80 rows outside it dropped"), "{text}");
    assert!(text.contains("11 taken, one every 1 s"), "{text}");
    assert!(text.contains("1 oblique frame(s) dropped"), "{text}");
    let manifest = Manifest::read(&out).unwrap();
    let video = manifest.ingested[0].video.as_ref().unwrap();
    let counts: Vec<u64> = video.taken.iter().map(|f| f.frame_count).collect();
    assert_eq!(counts, (0..12).filter(|k| *k != 6).map(|k| 1 + 10 * k).collect::<Vec<u64>>());
    let path = out.join(frames_file(Split::Train));
    let mut worst = (0.0f64, 0.0f64);
    for batch in tables::open_reader(&path, None).unwrap() {
        for record in tables::frame_records(&path, &batch.unwrap()).unwrap() {
            let n = video.taken[record.frame_index as usize].frame_count as usize - 1;
            worst.0 = worst.0.max(record.position.distance_to(clip.poses[n].position));
            worst.1 = worst.1.max((record.altitude_m - 80.0).abs());
        }
    }
    eprintln!("clip on an AirData log: worst position error {:.3} m, worst height error {:.3} m", worst.0, worst.1);
    assert!(worst.0 < 0.5 && worst.1 < 1.5, "{worst:?}");

    // A log that never says when it records cannot place the clip: refused by name.
    let silent = dir.path().join("silent.csv");
    let without: String = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string() + "\n")
        .collect();
    std::fs::write(&silent, without).unwrap();
    let refused = dir.path().join("refused");
    let output = ingest_clip(&clip.video, Some(&silent), &map_path, &refused);
    let err = String::from_utf8_lossy(&output.stderr).into_owned();
    assert_eq!(output.status.code(), Some(2), "{err}");
    assert!(err.contains("does not say when the camera recorded"), "{err}");
    assert!(!refused.exists());
}
