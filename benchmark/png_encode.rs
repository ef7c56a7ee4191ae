//! PNG encoding of real rendered frames with each filter of the `image` crate's fast deflate:
//! ms per frame on one core and bytes per frame. The floor of the dataset build's cost.
//!
//! cargo run --release --example png_encode -- [MAP] [FRAMES]

#![allow(clippy::print_stdout)]

use std::time::Instant;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use uavnav::camera::{Pose, Renderer};
use uavnav::geo::{OpenOptions, Orthophoto};
use uavnav::route::{plan_routes, Preset};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let map_path = args.get(1).map(String::as_str).unwrap_or("data/maps/DC_rgb.tif");
    let count: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(400);
    let map = Orthophoto::open(map_path.as_ref(), &OpenOptions::default())?;
    let preset = Preset::quick();
    let plans = plan_routes(&preset, &map.georef, 0)?;
    let renderer = Renderer::new(&map);
    let camera = preset.camera;
    let frames: Vec<Vec<u8>> = plans
        .iter()
        .flat_map(|p| p.frames().into_iter().map(move |f| (p.altitude_m, f)))
        .take(count)
        .map(|(altitude_m, f)| {
            let pose = Pose { position: f.position, altitude_m, heading_deg: f.heading_deg };
            renderer.render(&camera, &pose).map(|(img, _)| img.into_raw())
        })
        .collect::<Result<_, _>>()?;
    println!("{} frames of {}x{} from {map_path}", frames.len(), camera.width_px, camera.height_px);
    println!("| compression | filter | ms/frame (1 core) | KB/frame |");
    println!("|---|---|---|---|");
    for (cname, compression) in [
        ("fast", CompressionType::Fast),
        ("level 1", CompressionType::Level(1)),
        ("level 2", CompressionType::Level(2)),
        ("default", CompressionType::Default),
    ] {
        for (fname, filter) in [
            ("none", FilterType::NoFilter),
            ("sub", FilterType::Sub),
            ("up", FilterType::Up),
            ("avg", FilterType::Avg),
            ("paeth", FilterType::Paeth),
            ("adaptive", FilterType::Adaptive),
        ] {
            let mut out = Vec::new();
            let mut bytes = 0usize;
            let t = Instant::now();
            for rgb in &frames {
                out.clear();
                PngEncoder::new_with_quality(&mut out, compression, filter).write_image(
                    rgb,
                    camera.width_px,
                    camera.height_px,
                    image::ExtendedColorType::Rgb8,
                )?;
                bytes += out.len();
            }
            let ms = t.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
            println!("| {cname} | {fname} | {ms:.3} | {:.1} |", bytes as f64 / frames.len() as f64 / 1024.0);
        }
    }
    Ok(())
}
