//! Writes a DJI-style clip rendered from a map (H.264 MP4 and its SRT track, one block per
//! frame) for `benchmark/video_ingest.sh`: a straight flight at 400 m and 15 m/s over the
//! default map, facing its way (or along the line from X0 Y0 to X1 Y1, map metres, for
//! `benchmark/offline.sh`'s flight along a test route).
//!
//! cargo run --release --example video_clip -- OUT_DIR [SECONDS] [WIDTH] [HEIGHT] [FPS] [MAP] [X0 Y0 X1 Y1]

#![allow(clippy::print_stdout)]

use std::time::Instant;

use uavnav::camera::Camera;
use uavnav::geo::{MapPoint, OpenOptions, Orthophoto};
use uavnav::ingest::video::write_synthetic_clip;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).ok_or("usage: video_clip OUT_DIR [SECONDS] [WIDTH] [HEIGHT] [FPS] [MAP] [X0 Y0 X1 Y1]")?;
    let number = |i: usize, default: f64| args.get(i).map_or(Ok(default), |s| s.parse::<f64>());
    let (seconds, width, height, fps) = (number(2, 60.0)?, number(3, 1920.0)?, number(4, 1080.0)?, number(5, 30.0)?);
    let map_path = args.get(6).map_or("data/maps/DC_rgb.tif", String::as_str);
    let map = Orthophoto::open(map_path.as_ref(), &OpenOptions::default())?;
    let camera = Camera { width_px: width as u32, height_px: height as u32, ..Camera::paper() };
    std::fs::create_dir_all(out)?;
    let started = Instant::now();
    let line = match args.get(7..11) {
        Some(xy) => {
            let v: Vec<f64> = xy.iter().map(|s| s.parse::<f64>()).collect::<Result<_, _>>()?;
            (MapPoint::new(v[0], v[1]), MapPoint::new(v[2], v[3]))
        }
        None => (MapPoint::new(328_000.0, 4_313_500.0), MapPoint::new(330_000.0, 4_316_000.0)),
    };
    let clip = write_synthetic_clip(&map, &camera, line, 400.0, 15.0, fps, seconds, out.as_ref(), "DJI_0001")?;
    println!(
        "video_clip: {} frames of {}x{} at {fps} fps into {} and {} in {:.1} s",
        clip.poses.len(),
        camera.width_px,
        camera.height_px,
        clip.video.display(),
        clip.track.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
