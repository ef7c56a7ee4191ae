//! The parts of a navigator's flight step beside ONNX Runtime's MobileNetV2 at the same frame
//! size, for benchmark/flight_speed.sh. In alternated rounds:
//! - ONNX Runtime on the matcher fixture (MobileNetV2, 320x180, batch 1) on 2 threads: the
//!   reference of the flight-speed target;
//! - uavnav's frozen MobileNetV2 on a 320x180 frame, on 2 threads and on 1 (a flight runs on one
//!   thread; bench flies one flight per thread);
//! - the navigator's head for one step on 1 thread: the flying head (a new frame's projection
//!   plus the window's forward pass) and, for comparison, candle's graph forward as flights ran
//!   it before.
//!
//! cargo run --release --example flight_speed -- MODEL_DIR [FIXTURES_DIR]

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

#[path = "timing.rs"]
mod timing;

#[path = "onnx_models.rs"]
mod onnx_models;

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use onnx_models::{bare_runner, open, test_image};
use timing::{median, median_ms};
use uavnav::adapter::onnx::engine::{locate_ort_library, OrtFactory, ORT_VERSION};
use uavnav::models::backbone::{BackboneKind, Frozen};
use uavnav::models::saved;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const ROUNDS: usize = 7;
const PAUSE: std::time::Duration = std::time::Duration::from_millis(200);

fn main() {
    let mut args = std::env::args().skip(1);
    let model_dir = PathBuf::from(args.next().expect("MODEL_DIR: a navigator trained by uavnav train"));
    let fixtures = PathBuf::from(args.next().unwrap_or_else(|| "../shared/fixtures/onnx".into()));
    let loaded = saved::load(&model_dir).unwrap();
    let weights = PathBuf::from(loaded.config.options.backbone_weights.clone().expect("frozen backbone weights"));
    let backbone = Frozen::open(BackboneKind::MobilenetV2, &weights).unwrap();
    let frame = test_image(320, 180);
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();

    // A window as a flight holds it after a few steps.
    let k = loaded.config.config.frames;
    let features: Vec<Vec<f32>> =
        (0..k + 1).map(|i| backbone.features(&test_image(320 - i as u32, 180)).unwrap()).collect();
    let mut window = saved::StepWindow::default();
    for (i, f) in features[..k].iter().enumerate() {
        window.push(loaded.flying.frame_parts(f), (30.0 * i as f64, 5.0 * i as f64), k);
    }
    let end = loaded.flying.frame_parts(&features[k]);
    let (parts, moves) = window.tokens(&loaded.flying, &end).unwrap();
    let width = features[0].len();
    let tokens: Vec<f32> = features.iter().flatten().copied().collect();
    let x = Tensor::from_vec(tokens, (1, k + 1, width), &Device::Cpu).unwrap();
    let d = Tensor::from_vec(moves.clone(), (1, k + 1, 2), &Device::Cpu).unwrap();

    let library = locate_ort_library(None);
    let (contract, bytes) = open(&fixtures.join("matcher_mnv2_imagenet.onnx"));
    let engines = library.exists().then(|| OrtFactory::new(&contract, bytes, &library, 2).unwrap());
    let mut ort_run = engines.as_ref().map(|e| bare_runner(&contract, e));
    let (mut ort, mut ours2, mut ours1, mut flying, mut graph) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..ROUNDS {
        if let Some(run) = ort_run.as_mut() {
            ort.push(median_ms(30, run));
            std::thread::sleep(PAUSE);
        }
        ours2.push(two.install(|| median_ms(30, || drop(backbone.features(&frame).unwrap()))));
        std::thread::sleep(PAUSE);
        ours1.push(one.install(|| median_ms(20, || drop(backbone.features(&frame).unwrap()))));
        flying.push(one.install(|| {
            median_ms(30, || {
                let _ = loaded.flying.frame_parts(&features[0]);
                let _ = loaded.flying.angles(&parts, &moves);
            })
        }));
        graph.push(one.install(|| median_ms(30, || drop(loaded.model.forward(&x, &d, None).unwrap()))));
    }
    println!("| part of a step | threads | ms |");
    println!("|---|---|---|");
    if !ort.is_empty() {
        println!(
            "| ONNX Runtime {ORT_VERSION}, MobileNetV2 320x180, batch 1 (the reference) | 2 | {:.2} |",
            median(&ort)
        );
    }
    println!("| uavnav MobileNetV2 320x180, batch 1 | 2 | {:.2} |", median(&ours2));
    println!("| uavnav MobileNetV2 320x180, batch 1 | 1 | {:.2} |", median(&ours1));
    println!("| navigator head, flying (new frame's projection and the window's pass) | 1 | {:.2} |", median(&flying));
    println!("| navigator head, candle graph forward (before) | 1 | {:.2} |", median(&graph));
    println!();
    if !ort.is_empty() {
        println!("ort_ms {:.3}", median(&ort));
    }
    println!("rounds: ort {:?}, uavnav 2 threads {:?}", rounded(&ort), rounded(&ours2));
}

fn rounded(values: &[f64]) -> Vec<f64> {
    values.iter().map(|v| (v * 100.0).round() / 100.0).collect()
}
