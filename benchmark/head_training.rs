//! One training step of the angle-robust navigator's head as `uavnav train` takes it with the
//! backbone frozen (cached features): the forward pass with dropout, the backward pass and the
//! AdamW step, on a batch of windows drawn as an epoch draws them (shuffled windows of five
//! consecutive frames and their route's end frame, over 300 routes of 200 frames). Prints the
//! median of STEPS timed steps after two warm-up steps, one line of `key value` pairs, for
//! benchmark/head_training.sh. Threads: RAYON_NUM_THREADS.
//!
//! cargo run --release --example head_training [-- packed|graph|flight [STEPS [BATCH]]]
//!
//! `packed` is the trainer (models::head); `graph` the same step through candle's autograd, as
//! training ran before it; `flight` times the head's share of one flight step (batch 1) both
//! ways.

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

#[path = "timing.rs"]
mod timing;

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use uavnav::models::angle_robust::{fresh, parameter_count, trainable, Config, Variant};
use uavnav::models::head::{Input, PackedHead, Targets, Workspace};
use uavnav::nn::adamw::{AdamW, FlatAdamW};

// The allocator of the `uavnav` binary, so that the step costs what it costs in `train`.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args.get(1).map_or("packed", String::as_str);
    let steps: usize = args.get(2).map_or(10, |a| a.parse().expect("STEPS: a count"));
    let batch: usize = args.get(3).map_or(128, |a| a.parse().expect("BATCH: a count"));
    let config = Config::paper(Variant::AngleRobust, 100);
    let (model, varmap) = fresh(config.clone(), 0).unwrap();
    let (t, d) = (config.tokens(), config.feature_dim);

    // Windows as an epoch shuffles them: token frame ids, then the distinct frames of a batch.
    let (routes, per_route) = (300usize, 200usize);
    let mut windows: Vec<Vec<usize>> = Vec::new();
    for r in 0..routes {
        for i in 0..per_route {
            let mut w: Vec<usize> =
                (0..config.frames).map(|j| r * per_route + (i + j + 1).saturating_sub(config.frames)).collect();
            w.push(r * per_route + per_route - 1);
            windows.push(w);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    windows.shuffle(&mut rng);
    let chosen = &windows[..batch];
    let mut frames: Vec<usize> = Vec::new();
    let slots: Vec<u32> = chosen
        .iter()
        .flatten()
        .map(|&f| match frames.iter().position(|&g| g == f) {
            Some(s) => s as u32,
            None => {
                frames.push(f);
                (frames.len() - 1) as u32
            }
        })
        .collect();
    // Features like pooled ReLU6 activations: non-negative, a few units wide.
    let features: Vec<f32> = (0..frames.len() * d).map(|_| rng.random_range(0.0f32..3.0)).collect();
    let displacements: Vec<f32> = (0..batch * t * 2).map(|_| rng.random_range(-4.0f32..4.0)).collect();
    let angle: Vec<f32> = (0..batch)
        .flat_map(|_| {
            let a: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            [a.sin(), a.cos()]
        })
        .collect();
    let current: Vec<u32> = (0..batch).map(|_| rng.random_range(0..100)).collect();
    let next: Vec<u32> = (0..batch).map(|_| rng.random_range(0..100)).collect();
    let params = ParamsAdamW { lr: 1e-4, weight_decay: 0.1, ..Default::default() };
    let mut dropout_rng = ChaCha8Rng::seed_from_u64(2);

    let times: Vec<f64> = match mode {
        "packed" => {
            let mut head = PackedHead::from_varmap(&config, &varmap).unwrap();
            let mut optimiser = FlatAdamW::new(head.lengths(), params);
            let (mut ws, mut grads) = (Workspace::default(), vec![0f32; head.values.len()]);
            let input = Input { features: &features, slots: &slots, displacements: &displacements };
            let targets = Targets { angle: &angle, current: &current, next: &next };
            (0..steps + 2)
                .map(|_| {
                    let started = Instant::now();
                    head.forward(&mut ws, &input, Some(&mut dropout_rng));
                    head.backward(&mut ws, &input, &targets, &mut grads);
                    optimiser.step(&mut head.values, &grads);
                    1e3 * started.elapsed().as_secs_f64()
                })
                .collect()
        }
        "graph" => {
            let mut optimiser = AdamW::new(trainable(&varmap).unwrap(), params).unwrap();
            let gathered: Vec<f32> =
                slots.iter().flat_map(|&s| features[s as usize * d..(s as usize + 1) * d].to_vec()).collect();
            let dev = &Device::Cpu;
            let x = Tensor::from_vec(gathered, (batch, t, d), dev).unwrap();
            let m = Tensor::from_vec(displacements.clone(), (batch, t, 2), dev).unwrap();
            let a = Tensor::from_vec(angle.clone(), (batch, 2), dev).unwrap();
            let (c, n) = (
                Tensor::from_vec(current.clone(), batch, dev).unwrap(),
                Tensor::from_vec(next.clone(), batch, dev).unwrap(),
            );
            (0..steps + 2)
                .map(|_| {
                    let started = Instant::now();
                    let out = model.forward(&x, &m, Some(&mut dropout_rng)).unwrap();
                    let (loss, _) = model.loss(&out, &a, &c, &n).unwrap();
                    optimiser.backward_step(&loss).unwrap();
                    1e3 * started.elapsed().as_secs_f64()
                })
                .collect()
        }
        "flight" => {
            // One flight step's head: a window of one frame's history, batch 1, no dropout;
            // candle's graph forward first, then the packed one, in alternation.
            let head = PackedHead::from_varmap(&config, &varmap).unwrap();
            let mut ws = Workspace::default();
            let one: Vec<u32> = (0..t as u32).collect();
            let input = Input { features: &features[..t * d], slots: &one, displacements: &displacements[..t * 2] };
            let dev = &Device::Cpu;
            let x = Tensor::from_vec(features[..t * d].to_vec(), (1, t, d), dev).unwrap();
            let m = Tensor::from_vec(displacements[..t * 2].to_vec(), (1, t, 2), dev).unwrap();
            let (graph_ms, packed_ms) = timing::interleaved_ms(
                steps.max(1),
                || {
                    model.forward(&x, &m, None).unwrap().angle.to_vec2::<f32>().unwrap();
                },
                || head.forward(&mut ws, &input, None),
            );
            println!(
                "flight step head, batch 1, {} threads: candle graph {graph_ms:.2} ms, packed {packed_ms:.2} ms",
                rayon::current_num_threads()
            );
            return;
        }
        other => panic!("mode {other:?}: packed, graph or flight"),
    };
    println!(
        "impl uavnav-{mode} threads {} batch {batch} distinct_frames {} parameters {} step_ms {:.1}",
        rayon::current_num_threads(),
        frames.len(),
        parameter_count(&varmap),
        timing::median(&times[2..])
    );
}
