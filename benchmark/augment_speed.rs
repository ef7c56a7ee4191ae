//! Milliseconds per 320x180 frame of each effect on one core (run it under `taskset -c 0`),
//! over the augmentation fixture inputs and many seeds. `benchmark/augment_speed.sh` runs it
//! beside imgaug 0.4.0 and prints the ratios.
//!
//! cargo run --release --example augment_speed -- [INPUT_DIR] [SEEDS] [KIND]

#![allow(clippy::print_stdout)]

use std::time::Instant;

// As in the uavnav binary: effects allocate frame-sized planes, which glibc maps and unmaps.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use uavnav::augment::io::{read_rgb, seeded};
use uavnav::augment::Effect;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.get(1).map(String::as_str).unwrap_or("../shared/fixtures/augment/inputs");
    let seeds: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(50);
    let only: Option<&str> = args.get(3).map(String::as_str);
    let mut inputs = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "png") {
            inputs.push(read_rgb(&path)?);
        }
    }
    println!("uavnav ms/frame (1 core, {} inputs x {seeds} seeds)", inputs.len());
    for kind in ["rain", "snow", "fog", "bright", "cutout"] {
        if only.is_some_and(|o| o != kind) {
            continue;
        }
        let effect = Effect::default_for(kind)?;
        let mut total = 0.0;
        let mut n = 0;
        for seed in 0..seeds {
            for input in &inputs {
                let mut image = input.clone();
                let t = Instant::now();
                effect.apply(&mut image, &mut seeded(seed))?;
                total += t.elapsed().as_secs_f64();
                n += 1;
            }
        }
        println!("{kind} {:.4}", 1e3 * total / n as f64);
    }
    Ok(())
}
