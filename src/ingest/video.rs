//! Frames straight from a drone's video: a DJI MP4 and its `.SRT` track, one subtitle block per
//! video frame. The blocks are thinned to one every `--every-s` seconds of flight, each taken
//! block names its video frame by `FrameCnt`, and only those frames are decoded, fitted to the
//! dataset's frame size as they arrive (so memory holds small frames, not a video's worth of
//! full-size ones), and handed on as a folder's frames would be.
//!
//! FFmpeg is used through its command-line tools (`ffprobe`, `ffmpeg`, Debian's `ffmpeg`
//! package) as subprocesses rather than through a library binding: the build needs no libav*
//! headers or bindgen and is tied to no one FFmpeg ABI, and a decoder that fails on a damaged
//! file fails in its own process, with its message, not inside the ingest.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use image::RgbImage;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::Deserialize;

use super::frames::fit;
use super::log::{FrameKey, LineProblem, LogRecord};
use crate::camera::Camera;
pub use crate::dataset::provenance::{TakenFrame, VideoReport};
use crate::geo::MapPoint;

/// What `ffprobe` says of a video's first video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    /// Presentation time of every frame, in frame order, seconds.
    pub frame_times_s: Vec<f64>,
    /// Median frame interval's rate, frames per second.
    pub fps: f64,
    /// Frame intervals differ from the median by more than a quarter of it.
    pub variable_rate: bool,
}

/// How far `ffprobe`'s output may grow (its packet list: about 40 bytes a frame).
const PROBE_LIMIT: u64 = 256 << 20;
/// How much of a tool's stderr an error quotes.
const STDERR_TAIL: usize = 2000;

fn tail(text: &[u8]) -> String {
    let text = String::from_utf8_lossy(text);
    let text = text.trim();
    let start = text.len().saturating_sub(STDERR_TAIL);
    let start = (start..text.len()).find(|i| text.is_char_boundary(*i)).unwrap_or(text.len());
    text[start..].to_string()
}

fn spawn_error(tool: &str, e: std::io::Error) -> String {
    if e.kind() == std::io::ErrorKind::NotFound {
        format!("`{tool}` not found: install FFmpeg (Debian: apt-get install ffmpeg; scripts/setup.sh does)")
    } else {
        format!("cannot run `{tool}`: {e}")
    }
}

/// Intervals -> (median rate, variable?).
fn rate_of(times: &[f64]) -> (f64, bool) {
    let mut gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).filter(|g| *g > 0.0).collect();
    if gaps.is_empty() {
        return (0.0, false);
    }
    gaps.sort_by(f64::total_cmp);
    let median = gaps[gaps.len() / 2];
    let variable = gaps.iter().any(|g| (g - median).abs() > 0.25 * median);
    (1.0 / median, variable)
}

/// Probes a video: frame size and every frame's presentation time (from its packets, which
/// `ffprobe` reads without decoding).
///
/// # Errors
/// `ffprobe` missing or failing, no video stream, unreadable output.
pub fn probe(path: &Path) -> Result<VideoInfo, String> {
    #[derive(Deserialize)]
    struct Stream {
        width: Option<u32>,
        height: Option<u32>,
    }
    #[derive(Deserialize)]
    struct Packet {
        pts_time: Option<String>,
    }
    #[derive(Deserialize)]
    struct Probe {
        #[serde(default)]
        streams: Vec<Stream>,
        #[serde(default)]
        packets: Vec<Packet>,
    }
    let mut child = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height"])
        .args(["-show_entries", "packet=pts_time", "-of", "json"])
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| spawn_error("ffprobe", e))?;
    let mut stdout = Vec::new();
    if let Some(out) = child.stdout.take() {
        out.take(PROBE_LIMIT).read_to_end(&mut stdout).map_err(|e| format!("reading ffprobe's output: {e}"))?;
    }
    let mut stderr = Vec::new();
    if let Some(err) = child.stderr.take() {
        let _ = err.take(1 << 20).read_to_end(&mut stderr);
    }
    let status = child.wait().map_err(|e| format!("ffprobe: {e}"))?;
    if !status.success() {
        return Err(format!("ffprobe cannot read it ({status}): {}", tail(&stderr)));
    }
    let probe: Probe = serde_json::from_slice(&stdout).map_err(|e| format!("ffprobe's output: {e}"))?;
    let stream = probe.streams.first().ok_or("no video stream")?;
    let (width, height) = match (stream.width, stream.height) {
        (Some(w), Some(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err("the video stream has no frame size".into()),
    };
    let mut frame_times_s: Vec<f64> = probe
        .packets
        .iter()
        .filter_map(|p| p.pts_time.as_deref()?.parse().ok())
        .filter(|t: &f64| t.is_finite())
        .collect();
    if frame_times_s.is_empty() {
        return Err("the video stream has no frames with time stamps".into());
    }
    // Packets come in decoding order; frames are numbered in presentation order.
    frame_times_s.sort_by(f64::total_cmp);
    let (fps, variable_rate) = rate_of(&frame_times_s);
    Ok(VideoInfo { width, height, frame_times_s, fps, variable_rate })
}

/// Picks the blocks to take: by `FrameCnt`, within the video, one every `every_s` seconds of
/// track time (the first block at or after each multiple, less half a frame). Returns the
/// indices into `records` with their frames, and the report (without the video's identity).
/// Every block left out for a defect is counted and the first few are named in `problems`.
pub fn select(
    records: &[(LogRecord, MapPoint)],
    info: &VideoInfo,
    every_s: f64,
    track_file: &str,
    problems: &mut Vec<LineProblem>,
) -> (Vec<(usize, TakenFrame)>, VideoReport) {
    let video_frames = info.frame_times_s.len() as u64;
    let mut by_frame: BTreeMap<u64, usize> = BTreeMap::new();
    let (mut extra, mut beyond) = (0u64, 0u64);
    let note = |line: usize, reason: String, problems: &mut Vec<LineProblem>| {
        problems.push(LineProblem { file: track_file.to_string(), line, reason });
    };
    for (i, (record, _)) in records.iter().enumerate() {
        let Some(FrameKey::Number(n)) = record.frame else {
            note(record.line, "the block has no FrameCnt and no index: no video frame".into(), problems);
            continue;
        };
        if n == 0 || n > video_frames {
            beyond += 1;
            if beyond == 1 {
                note(
                    record.line,
                    format!("FrameCnt {n}: the video has frames 1 to {video_frames} (a video shorter than its track?)"),
                    problems,
                );
            }
            continue;
        }
        if by_frame.contains_key(&n) {
            extra += 1;
            if extra == 1 {
                note(record.line, format!("FrameCnt {n} named again; the first block is kept"), problems);
            }
            continue;
        }
        by_frame.insert(n, i);
    }
    let missing = match (by_frame.keys().next(), by_frame.keys().next_back()) {
        (Some(first), Some(last)) => last - first + 1 - by_frame.len() as u64,
        _ => 0,
    };
    if missing > 0 {
        note(
            0,
            format!("{missing} frame number(s) between the first and last block have no usable block; those frames are not taken"),
            problems,
        );
    }
    let half_frame = if info.fps > 0.0 { 0.5 / info.fps } else { 0.0 };
    let mut taken: Vec<(usize, TakenFrame)> = Vec::new();
    let mut next_s = f64::NEG_INFINITY;
    for (&n, &i) in &by_frame {
        let Some(t) = records[i].0.time_s else { continue };
        if t + half_frame < next_s {
            continue;
        }
        let start = taken.first().map_or(t, |(_, f)| f.track_time_s);
        let k = ((t - start + half_frame) / every_s).floor() + 1.0;
        next_s = start + k * every_s;
        let video_time_s = info.frame_times_s[(n - 1) as usize];
        taken.push((i, TakenFrame { frame_count: n, video_time_s, track_time_s: t }));
    }
    let largest_drift_s = match taken.first() {
        Some((_, first)) => taken
            .iter()
            .map(|(_, f)| ((f.track_time_s - first.track_time_s) - (f.video_time_s - first.video_time_s)).abs())
            .fold(0.0, f64::max),
        None => 0.0,
    };
    if info.variable_rate {
        note(
            0,
            format!(
                "variable frame rate (median {:.3} fps): frames are taken by FrameCnt; the track's and the video's \
                 times differ by up to {largest_drift_s:.3} s",
                info.fps
            ),
            problems,
        );
    }
    let report = VideoReport {
        video: String::new(),
        video_sha256: String::new(),
        width: info.width,
        height: info.height,
        video_frames,
        fps: info.fps,
        variable_rate: info.variable_rate,
        every_s,
        blocks_missing: missing,
        blocks_extra: extra,
        blocks_beyond_video: beyond,
        largest_drift_s,
        taken: taken.iter().map(|(_, f)| *f).collect(),
    };
    (taken, report)
}

/// A scratch file, removed when dropped.
struct Script(PathBuf);

impl Drop for Script {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Decodes the video frames `frames` (0-based, ascending) and fits each to `camera` (through a
/// lens `lens_hfov_deg` wide) as it arrives. `ffmpeg` selects them, so the others are decoded but never converted or piped.
///
/// # Errors
/// `ffmpeg` missing or failing, or fewer frames than asked for.
pub fn decode(
    path: &Path,
    info: &VideoInfo,
    frames: &[u64],
    camera: &Camera,
    lens_hfov_deg: f64,
    progress: &ProgressBar,
) -> Result<Vec<RgbImage>, String> {
    if frames.is_empty() {
        return Ok(Vec::new());
    }
    // The selection goes in a filter script: a long list of frames would not fit an argument.
    let terms: Vec<String> = frames.iter().map(|n| format!("eq(n,{n})")).collect();
    let script = Script(std::env::temp_dir().join(format!(
        "uavnav-select-{}-{}.txt",
        std::process::id(),
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos())
    )));
    std::fs::write(&script.0, format!("select='{}'", any_of(&terms)))
        .map_err(|e| format!("{}: {e}", script.0.display()))?;
    let mut child = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-noautorotate", "-i"])
        .arg(path)
        .arg("-filter_script:v")
        .arg(&script.0)
        .args(["-vsync", "0", "-an", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| spawn_error("ffmpeg", e))?;
    // Its stderr is drained on a thread so a chatty decoder never blocks on a full pipe.
    let stderr = child.stderr.take().map(|mut err| {
        std::thread::spawn(move || {
            let mut text = Vec::new();
            let _ = (&mut err).take(1 << 20).read_to_end(&mut text);
            let _ = std::io::copy(&mut err, &mut std::io::sink());
            text
        })
    });
    let frame_bytes = info.width as usize * info.height as usize * 3;
    let chunk = 2 * rayon::current_num_threads().max(1);
    let mut out: Vec<RgbImage> = Vec::with_capacity(frames.len());
    let mut read_error = None;
    if let Some(mut stdout) = child.stdout.take() {
        while out.len() < frames.len() {
            let want = chunk.min(frames.len() - out.len());
            let mut raw: Vec<Vec<u8>> = Vec::with_capacity(want);
            for _ in 0..want {
                let mut buffer = vec![0u8; frame_bytes];
                match stdout.read_exact(&mut buffer) {
                    Ok(()) => raw.push(buffer),
                    Err(e) => {
                        read_error = Some(e);
                        break;
                    }
                }
            }
            // The caller checked that the video's frames hold the footprint.
            let fitted: Vec<RgbImage> = raw
                .into_par_iter()
                .filter_map(|buffer| RgbImage::from_raw(info.width, info.height, buffer))
                .filter_map(|image| fit(&image, camera, lens_hfov_deg, 0.0).ok())
                .collect();
            progress.inc(fitted.len() as u64);
            out.extend(fitted);
            if read_error.is_some() {
                break;
            }
        }
    }
    let status = child.wait().map_err(|e| format!("ffmpeg: {e}"))?;
    let stderr = stderr.and_then(|t| t.join().ok()).unwrap_or_default();
    if !status.success() {
        return Err(format!("ffmpeg failed decoding it ({status}): {}", tail(&stderr)));
    }
    if out.len() < frames.len() {
        return Err(format!(
            "ffmpeg gave {} of the {} frames selected (the video's frames {} on do not decode){}",
            out.len(),
            frames.len(),
            frames[out.len()] + 1,
            if stderr.is_empty() { String::new() } else { format!(": {}", tail(&stderr)) }
        ));
    }
    Ok(out)
}

/// The sum of `terms` as a balanced tree of bracketed halves. ffmpeg's expression parser nests
/// a level per term of a flat sum and refuses more than about a hundred ("Cannot allocate
/// memory" as the filter starts), so a flight of a few minutes at one frame a second failed;
/// halves nest `log2(n)` deep.
fn any_of(terms: &[String]) -> String {
    match terms {
        [] => "0".into(),
        [one] => one.clone(),
        _ => {
            let (left, right) = terms.split_at(terms.len() / 2);
            format!("({})+({})", any_of(left), any_of(right))
        }
    }
}

/// The track beside a video: `NAME.SRT` or `NAME.srt`.
pub fn track_beside(video: &Path) -> Option<PathBuf> {
    ["SRT", "srt"].iter().map(|ext| video.with_extension(ext)).find(|p| p.is_file())
}

/// A DJI-style clip rendered from a map: the video and its SRT track, for tests and benchmarks.
pub struct SyntheticClip {
    pub video: PathBuf,
    pub track: PathBuf,
    /// The camera pose of every video frame, in order (frame `n` is `FrameCnt` `n + 1`).
    pub poses: Vec<crate::camera::Pose>,
}

/// Renders a flight from `start` towards `end` at `speed_mps` and `altitude_m`, facing its way,
/// `fps` frames a second for `seconds`, and writes it as `dir/NAME.MP4` (H.264 by `ffmpeg`,
/// streamed: no frame is kept) with `dir/NAME.SRT`, one DJI block per frame (`FrameCnt`, time,
/// latitude and longitude to 6 decimals as DJI writes them, `rel_alt`, `gb_yaw`).
///
/// # Errors
/// A pose off the map, `ffmpeg` missing or failing, I/O.
#[allow(clippy::too_many_arguments)]
pub fn write_synthetic_clip(
    map: &crate::geo::Orthophoto,
    camera: &Camera,
    (start, end): (MapPoint, MapPoint),
    altitude_m: f64,
    speed_mps: f64,
    fps: f64,
    seconds: f64,
    dir: &Path,
    name: &str,
) -> Result<SyntheticClip, String> {
    use std::io::Write;
    let heading_deg = start.bearing_to_deg(end);
    let (dx, dy) = (heading_deg.to_radians().cos(), heading_deg.to_radians().sin());
    let count = (seconds * fps).round() as usize;
    let poses: Vec<crate::camera::Pose> = (0..count)
        .map(|i| {
            let d = speed_mps * i as f64 / fps;
            crate::camera::Pose {
                position: MapPoint::new(start.x_m + d * dx, start.y_m + d * dy),
                altitude_m,
                heading_deg,
            }
        })
        .collect();
    let lat_lons =
        map.georef.to_wgs84(&poses.iter().map(|p| p.position).collect::<Vec<_>>()).map_err(|e| e.to_string())?;
    let video = dir.join(format!("{name}.MP4"));
    let track = dir.join(format!("{name}.SRT"));
    let mut child = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s"])
        .arg(format!("{}x{}", camera.width_px, camera.height_px))
        .arg("-r")
        .arg(format!("{fps}"))
        .args(["-i", "pipe:0", "-c:v", "libx264", "-preset", "veryfast", "-crf", "18", "-pix_fmt", "yuv420p"])
        .arg(&video)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| spawn_error("ffmpeg", e))?;
    let renderer = crate::camera::Renderer::new(map);
    let mut stdin = child.stdin.take().ok_or("ffmpeg's stdin")?;
    let mut write_result = Ok(());
    for chunk in poses.chunks(4 * rayon::current_num_threads().max(1)) {
        let frames: Result<Vec<Vec<u8>>, String> = chunk
            .par_iter()
            .map(|pose| {
                let mut rgb = vec![0u8; camera.buffer_len()];
                renderer.render_into(camera, pose, &mut rgb).map_err(|e| e.to_string())?;
                Ok(rgb)
            })
            .collect();
        match frames {
            Ok(frames) => {
                if let Err(e) = frames.iter().try_for_each(|f| stdin.write_all(f)) {
                    write_result = Err(format!("writing to ffmpeg: {e}"));
                    break;
                }
            }
            Err(e) => {
                write_result = Err(e);
                break;
            }
        }
    }
    drop(stdin);
    let output = child.wait_with_output().map_err(|e| format!("ffmpeg: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "ffmpeg could not encode {} ({}): {}",
            video.display(),
            output.status,
            tail(&output.stderr)
        ));
    }
    write_result?;
    let mut srt = String::new();
    let cue = |t: f64| {
        let ms = (t * 1000.0).round() as u64;
        format!("{:02}:{:02}:{:02},{:03}", ms / 3_600_000, ms / 60_000 % 60, ms / 1000 % 60, ms % 1000)
    };
    for (i, (pose, ll)) in poses.iter().zip(&lat_lons).enumerate() {
        let (t0, t1) = (i as f64 / fps, (i + 1) as f64 / fps);
        // 2024-01-01 10:00:00 plus the frame's time.
        let ms = (t0 * 1000.0).round() as u64 + 36_000_000;
        let clock = format!("{:02}:{:02}:{:02}.{:03}", ms / 3_600_000, ms / 60_000 % 60, ms / 1000 % 60, ms % 1000);
        srt += &format!(
            "{n}\n{} --> {}\n<font size=\"28\">FrameCnt: {n}, DiffTime: {diff}ms\n2024-01-01 {clock}\n\
             [iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [latitude: {lat:.6}] [longitude: {lon:.6}] \
             [rel_alt: {alt:.3} abs_alt: {abs:.3}] [gb_yaw: {yaw:.1}] </font>\n\n",
            cue(t0),
            cue(t1),
            n = i + 1,
            diff = (1000.0 / fps).round(),
            lat = ll.lat_deg,
            lon = ll.lon_deg,
            alt = pose.altitude_m,
            abs = pose.altitude_m + 35.0,
            yaw = (90.0 - pose.heading_deg).rem_euclid(360.0),
        );
    }
    std::fs::write(&track, srt).map_err(|e| format!("{}: {e}", track.display()))?;
    Ok(SyntheticClip { video, track, poses })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(line: usize, n: u64, t: f64) -> (LogRecord, MapPoint) {
        let record = LogRecord {
            altitude_m: Some(80.0),
            frame: Some(FrameKey::Number(n)),
            ..LogRecord::at(line, Some(t), 0.0, 0.0)
        };
        (record, MapPoint::new(0.0, 0.0))
    }

    fn info(frames: usize, fps: f64) -> VideoInfo {
        VideoInfo {
            width: 64,
            height: 36,
            frame_times_s: (0..frames).map(|i| i as f64 / fps).collect(),
            fps,
            variable_rate: false,
        }
    }

    #[test]
    fn one_block_every_interval_by_frame_count() {
        // 30 fps for 10 s, a block per frame: every 2 s takes frames 1, 61, 121, ...
        let records: Vec<_> = (1..=300).map(|n| block(n as usize, n, 100.0 + (n - 1) as f64 / 30.0)).collect();
        let mut problems = Vec::new();
        let (taken, report) = select(&records, &info(300, 30.0), 2.0, "t.srt", &mut problems);
        let counts: Vec<u64> = taken.iter().map(|(_, f)| f.frame_count).collect();
        assert_eq!(counts, [1, 61, 121, 181, 241]);
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!((report.blocks_missing, report.blocks_extra, report.blocks_beyond_video), (0, 0, 0));
        assert!(report.largest_drift_s < 1e-9);
    }

    #[test]
    fn missing_extra_and_beyond_blocks_are_counted_and_named() {
        let mut records: Vec<_> =
            (1..=120).filter(|n| n % 10 != 5).map(|n| block(n as usize, n, n as f64 / 10.0)).collect();
        records.push(block(500, 20, 2.0)); // FrameCnt 20 again
        let mut problems = Vec::new();
        // The video stops at frame 100: blocks 101-120 have no frame.
        let (taken, report) = select(&records, &info(100, 10.0), 1.0, "t.srt", &mut problems);
        assert_eq!(report.blocks_missing, 10); // 5, 15, ..., 95 within 1..100
        assert_eq!(report.blocks_extra, 1);
        assert_eq!(report.blocks_beyond_video, 18); // 101..120 but 105 and 115
        assert!(taken.iter().all(|(_, f)| f.frame_count <= 100));
        let text: Vec<String> = problems.iter().map(ToString::to_string).collect();
        assert!(text.iter().any(|p| p.contains("FrameCnt 101: the video has frames 1 to 100")), "{text:?}");
        assert!(text.iter().any(|p| p.contains("FrameCnt 20 named again")), "{text:?}");
        assert!(text.iter().any(|p| p.contains("10 frame number(s)")), "{text:?}");
    }

    #[test]
    fn a_variable_rate_is_seen_and_its_drift_reported() {
        // Frames 0.1 s apart, then 0.2 s apart: the track's clock says 0.1 s throughout.
        let times: Vec<f64> =
            (0..100).map(|i| if i < 50 { i as f64 * 0.1 } else { 4.9 + (i - 49) as f64 * 0.2 }).collect();
        let (fps, variable) = rate_of(&times);
        assert!(variable);
        let info = VideoInfo { frame_times_s: times, fps, variable_rate: variable, ..info(100, 10.0) };
        let records: Vec<_> = (1..=100).map(|n| block(n as usize, n, (n - 1) as f64 * 0.1)).collect();
        let mut problems = Vec::new();
        let (_, report) = select(&records, &info, 1.0, "t.srt", &mut problems);
        assert!(report.largest_drift_s > 4.0, "{}", report.largest_drift_s);
        assert!(problems.iter().any(|p| p.reason.starts_with("variable frame rate")), "{problems:?}");
        assert!(!rate_of(&(0..100).map(|i| i as f64 / 30.0).collect::<Vec<_>>()).1);
    }

    #[test]
    fn a_long_selection_nests_logarithmically() {
        let terms: Vec<String> = (0..1000).map(|n| format!("eq(n,{n})")).collect();
        let expression = any_of(&terms);
        let mut depth = 0usize;
        let mut deepest = 0usize;
        for c in expression.chars() {
            match c {
                '(' => depth += 1,
                ')' => depth -= 1,
                _ => {}
            }
            deepest = deepest.max(depth);
        }
        // eq(...) adds one level to the log2(1000) = 10 of the halves.
        assert!(deepest <= 12, "{deepest}");
        assert_eq!(expression.matches("eq(n,").count(), 1000);
        assert_eq!(any_of(&terms[..1]), "eq(n,0)");
        assert_eq!(any_of(&terms[..2]), "(eq(n,0))+(eq(n,1))");
    }
}
