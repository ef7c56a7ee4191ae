//! The `retrieval` model's search, in one run: the row-by-row scan (`most_similar`) against
//! the eight-lane one (`SearchRows`) over a gallery the size of `default`'s train split, on
//! one thread (each benchmark worker searches on its own). Both must give the same answer
//! to every query; the run stops if they do not.
//!
//! cargo run --release --example search_speed [-- ROWS [WIDTH]]
//! ROWS is 61646 (the frames of `default`'s train split) and WIDTH 1280 (MobileNetV2's
//! features) by default. The rows are seeded random unit vectors, the queries noisy copies of
//! some of them: the cost of a scan does not depend on the values.

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

#[path = "timing.rs"]
mod timing;

use rand::{Rng, SeedableRng};
use timing::interleaved_ms;
use uavnav::adapter::matching::{most_similar, normalised, SearchRows};

const QUERIES: usize = 16;
const ROUNDS: usize = 5;

fn main() {
    let mut args = std::env::args().skip(1);
    let rows: usize = args.next().map_or(61_646, |a| a.parse().expect("ROWS: a count"));
    let width: usize = args.next().map_or(1280, |a| a.parse().expect("WIDTH: a count"));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let raw: Vec<f32> = (0..rows * width).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let gallery: Vec<f32> = raw.chunks_exact(width).flat_map(|row| normalised(row.to_vec())).collect();
    let queries: Vec<Vec<f32>> = (0..QUERIES)
        .map(|_| {
            let row = rng.random_range(0..rows);
            normalised(gallery[row * width..][..width].iter().map(|v| v + rng.random_range(-0.02f32..0.02)).collect())
        })
        .collect();
    let search = SearchRows::new(&raw, width).unwrap();
    for (i, query) in queries.iter().enumerate() {
        assert_eq!(search.most_similar(query), most_similar(query, &gallery), "query {i}: the answers differ");
    }
    let (row_by_row, lanes) = interleaved_ms(
        ROUNDS,
        || {
            for query in &queries {
                std::hint::black_box(most_similar(query, &gallery));
            }
        },
        || {
            for query in &queries {
                std::hint::black_box(search.most_similar(query));
            }
        },
    );
    let (row_by_row, lanes) = (row_by_row / QUERIES as f64, lanes / QUERIES as f64);
    let megabytes = (rows * width * 4) as f64 / 1e6;
    println!("gallery: {rows} rows of {width} f32 ({megabytes:.0} MB), {QUERIES} queries, same answers: yes");
    println!("row by row (most_similar): {row_by_row:7.2} ms per search ({:.1} GB/s)", megabytes / row_by_row);
    println!(
        "eight lanes (SearchRows):  {lanes:7.2} ms per search ({:.1} GB/s); {:.2}x faster",
        megabytes / lanes,
        row_by_row / lanes
    );
}
