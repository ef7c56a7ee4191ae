//! The `uavnav` command line: clap arguments turned into built option structs in one place,
//! progress bars, and the summaries printed at the end. The only module that uses anyhow.

// The command line is where results are printed; the library never prints.
#![allow(clippy::print_stdout)]

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use uavnav::dataset::{build_dataset, build_shard, merge_shards, resplit_dataset, BuildOptions, SplitRule};
use uavnav::route::Preset;
use uavnav::validate::{validate_with, ValidateOptions};

mod bench;
mod check;
mod ingest;
mod serve;
mod submit;
mod train;

/// The default orthophoto, as `scripts/setup.sh` fetches it.
/// The default map: `maps/DC_rgb.tif` in the data folder (`uavnav::datadir`).
pub fn default_map() -> PathBuf {
    uavnav::datadir::locate(uavnav::datadir::DEFAULT_MAP)
}

#[derive(Parser)]
#[command(name = "uavnav", version, about = "Dataset tooling and closed-loop benchmark for GNSS-free UAV navigation")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Memory for orthophoto pixels, MiB: a map that fits is held in memory, a larger one
    /// (a mosaic, a VRT) is read window by window through a tile cache of this size [default:
    /// a quarter of the memory the process may use]
    #[arg(long, global = true, value_name = "MB", value_parser = clap::value_parser!(u64).range(1..))]
    map_cache_mb: Option<u64>,
}

#[derive(Subcommand)]
enum Command {
    /// Build a route dataset (Parquet) from an orthophoto (or one shard of it: --shard I/N)
    Build(BuildArgs),
    /// Make the dataset of a sharded build's parts, byte for byte the one-machine build
    BuildMerge(BuildMergeArgs),
    /// Rewrite the train/test split of an existing dataset without re-rendering
    Split(SplitArgs),
    /// Check a dataset's integrity; exits 1 if any check fails
    Validate(ValidateArgs),
    /// Write the participants' copy of a dataset: the train split and the classes only
    Release(ReleaseArgs),
    /// Apply an imgaug-equivalent effect to an image, or to a folder of images over a seed range
    Augment(AugmentArgs),
    /// Ingest a real flight (log plus frames) into a new or existing dataset
    Ingest(ingest::IngestArgs),
    /// Train the angle-robust navigator (or an ablation) on a dataset, backbone frozen or trained
    Train(train::TrainArgs),
    /// Fly trained navigators over the train routes as a training's rollouts, and report how
    /// their flights ended (DAgger's choice of iteration; the flights are shared with training)
    Rollouts(train::RolloutsArgs),
    /// Fly a model through a scenario's closed-loop flights over a dataset's test routes
    Bench(bench::BenchArgs),
    /// Merge shards and put several models' benchmark results side by side
    Report(bench::ReportArgs),
    /// Check a submission (onnx:FILE or process:COMMAND) before sending it: exit 0 ready, 1 not
    Check(check::CheckArgs),
    /// Host a challenge: a submission queue, evaluation workers and leaderboards over HTTP
    Serve(serve::ServeArgs),
    /// Send an ONNX model to a challenge server (`uavnav serve`)
    Submit(submit::SubmitArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum RuleName {
    /// Base route index % 5 == 0 is test (the paper's rule)
    Paper,
    /// A seeded random share of base routes is test
    Random,
    /// Base routes furthest along a seeded direction are test
    Spatial,
}

#[derive(Args)]
struct SplitChoice {
    /// Split rule
    #[arg(long = "split", value_enum, default_value = "paper")]
    rule: RuleName,
    /// Share of base routes in the test split (random and spatial rules)
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
    /// Seed of the random and spatial rules
    #[arg(long, default_value_t = 0)]
    split_seed: u64,
}

impl SplitChoice {
    fn rule(&self) -> SplitRule {
        match self.rule {
            RuleName::Paper => SplitRule::Paper,
            RuleName::Random => SplitRule::Random { test_fraction: self.test_fraction, seed: self.split_seed },
            RuleName::Spatial => SplitRule::Spatial { test_fraction: self.test_fraction, seed: self.split_seed },
        }
    }
}

#[derive(Args)]
struct BuildArgs {
    /// Orthophoto: any raster GDAL reads (bands 1-3 are RGB) [default: maps/DC_rgb.tif in the
    /// data folder: $UAVNAV_DATA, ./data, or the repository's data/]
    #[arg(long)]
    map: Option<PathBuf>,
    /// Built-in preset: paper, default, generalize, quick or nd (the ND map of ../shared/maps/nd)
    #[arg(long, default_value = "quick", conflicts_with = "preset_file")]
    preset: String,
    /// A preset from a JSON file (the fields of the manifest's `preset`)
    #[arg(long)]
    preset_file: Option<PathBuf>,
    /// Override the preset's number of base routes
    #[arg(long)]
    routes: Option<usize>,
    /// Override the preset's augmented copies per base route (0: base routes only)
    #[arg(long)]
    augmented_copies: Option<u32>,
    /// Output dataset directory
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random draw of the build
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    split: SplitChoice,
    /// Replace the output directory if it exists
    #[arg(long)]
    overwrite: bool,
    /// CRS for rasters that carry none (e.g. a PNG with a world file): EPSG:32618, WKT, ...
    #[arg(long)]
    crs: Option<String>,
    /// Worker threads (default: all cores)
    #[arg(long)]
    threads: Option<usize>,
    /// Licence of the map, for the dataset card (a hub licence id such as cc-by-4.0, or a
    /// name such as public-domain; default: known for the default map, else unknown)
    #[arg(long, value_name = "ID")]
    map_licence: Option<String>,
    /// Render only shard I of N (every N-th row group of frames) into a part at --out, for a
    /// build spread over machines; `uavnav build-merge` makes the dataset of the N parts
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
}

#[derive(Args)]
#[command(after_help = "The merged dataset is byte for byte the one `uavnav build` writes on one machine with the \
same options: the routes and classes are planned again from the map the parts name (checked by its sha256), and \
every part's frames are checked against that plan.")]
struct BuildMergeArgs {
    /// The parts of a sharded build (`uavnav build --shard I/N`), one per shard, in any order
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// Output dataset directory
    #[arg(long)]
    out: PathBuf,
    /// Replace the output directory if it exists
    #[arg(long)]
    overwrite: bool,
}

#[derive(Args)]
struct SplitArgs {
    /// Dataset directory
    dataset: PathBuf,
    #[command(flatten)]
    split: SplitChoice,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Text,
    Json,
}

#[derive(Args)]
#[command(after_help = "The host keeps DATASET and flies its test routes; PUBLIC holds no test frame and no \
test route, and its manifest records release_of (the full dataset's manifest sha256 and what was withheld).")]
struct ReleaseArgs {
    /// The full dataset
    dataset: PathBuf,
    /// Where to write the release
    #[arg(long)]
    out: PathBuf,
    /// Replace the output directory if it exists
    #[arg(long)]
    overwrite: bool,
}

#[derive(Args)]
struct ValidateArgs {
    /// Dataset directory
    dataset: PathBuf,
    /// Compare only N frames' pictures with the map at their poses (V011), a seeded sample
    /// (default: every frame)
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    sample: Option<u64>,
    /// Seed of that sample
    #[arg(long, default_value_t = 0)]
    sample_seed: u64,
    /// The dataset's map, if it is no longer where the manifest says (V011 renders it)
    #[arg(long)]
    map: Option<PathBuf>,
    /// Write every flight frame's registration against the map (V011: where its picture
    /// matches the map best, metres east and north of its recorded position) to this CSV
    #[arg(long, value_name = "FILE")]
    registration: Option<PathBuf>,
    /// Report format
    #[arg(long, value_enum, default_value = "text")]
    format: Format,
    /// Worker threads (default: all cores)
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
#[command(after_help = "Single image: uavnav augment --kind rain --seed 3 IN.png OUT.png\n\
Batch:        uavnav augment --kind all --seeds 0..30 --inputs DIR --out OUT\n\
              writes OUT/<kind>/<input-stem>__<seed>.png")]
struct AugmentArgs {
    /// cutout, rain, snow, fog or bright; in batch mode also a comma list or `all`
    #[arg(long)]
    kind: String,
    /// Seed of the single-image form
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Parameter overrides as a JSON object, e.g. '{"density": {"min": 0.05, "max": 0.1}}'
    #[arg(long)]
    params: Option<String>,
    /// Batch: seed range START..END (END excluded)
    #[arg(long, requires = "inputs")]
    seeds: Option<String>,
    /// Batch: folder of input PNG/JPEG images
    #[arg(long, requires = "seeds")]
    inputs: Option<PathBuf>,
    /// Batch: output folder
    #[arg(long, requires = "seeds")]
    out: Option<PathBuf>,
    /// Single image: input and output paths
    #[arg(num_args = 0..=2)]
    files: Vec<PathBuf>,
}

/// A wait given on the command line as `value` units of `unit_s` seconds, refused unless
/// positive and within what a `Duration` holds (`Duration::from_secs_f64` would panic).
pub(crate) fn wait(flag: &str, value: f64, unit_s: f64) -> Result<Duration> {
    match Duration::try_from_secs_f64(value * unit_s) {
        Ok(wait) if value > 0.0 => Ok(wait),
        _ => anyhow::bail!("{flag} must be a positive number that a duration can hold, not {value}"),
    }
}

pub(crate) fn bar(length: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(length);
    let style = ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn run_build(args: BuildArgs) -> Result<ExitCode> {
    let mut preset = match &args.preset_file {
        Some(path) => Preset::from_file(path)?,
        None => Preset::named(&args.preset)?,
    };
    if let Some(routes) = args.routes {
        preset.base_routes = routes;
    }
    if let Some(copies) = args.augmented_copies {
        preset.augmented_copies = copies;
    }
    let options = BuildOptions {
        map: args.map.clone().unwrap_or_else(default_map),
        out: args.out.clone(),
        preset,
        seed: args.seed,
        split: args.split.rule(),
        overwrite: args.overwrite,
        crs_override: args.crs.clone(),
        threads: args.threads,
        map_licence: args.map_licence.clone(),
    };
    let progress = bar(0, "render");
    let shard = args.shard.as_deref().map(str::parse::<uavnav::sim::runner::Shard>).transpose()?;
    let summary = match shard {
        Some(shard) => build_shard(&options, shard.index, shard.count, &progress),
        None => build_dataset(&options, &progress),
    }
    .with_context(|| format!("building {}", args.out.display()))?;
    progress.finish_and_clear();
    let s = &summary;
    if let Some(shard) = shard {
        println!(
            "rendered shard {shard} of the build into {}: {} of its frames ({} train, {} test), {:.1} MB; \
             merge the {} parts with `uavnav build-merge`",
            args.out.display(),
            s.frames,
            s.train_frames,
            s.test_frames,
            s.bytes as f64 / 1e6,
            shard.count
        );
    } else {
        println!("built {}: {}", args.out.display(), dataset_counts(s));
    }
    println!(
        "  {:.0} frames/s on {} threads; wall {:.2} s (prepare {:.2} s, frames {:.2} s)",
        s.frames_per_s(),
        s.threads,
        s.wall_s,
        s.prepare_s,
        s.frames_wall_s
    );
    println!(
        "  per frame: render {:.3} ms, encode {:.3} ms (CPU, summed over threads), write {:.3} ms (writer thread)",
        1e3 * s.render_cpu_s / s.frames.max(1) as f64,
        1e3 * s.encode_cpu_s / s.frames.max(1) as f64,
        1e3 * s.write_s / s.frames.max(1) as f64
    );
    if let Some(mb) = peak_memory_mb() {
        println!("  peak memory {mb:.0} MB");
    }
    println!("  map: {}", map_holding(s.map_in_memory));
    println!("  preview: {}", args.out.join(uavnav::dataset::PREVIEW_FILE).display());
    Ok(ExitCode::SUCCESS)
}

fn run_build_merge(args: BuildMergeArgs) -> Result<ExitCode> {
    let progress = bar(0, "merge");
    let s = merge_shards(&args.parts, &args.out, args.overwrite, &progress)
        .with_context(|| format!("merging {} parts into {}", args.parts.len(), args.out.display()))?;
    progress.finish_and_clear();
    println!(
        "merged {} parts into {}: {} in {:.2} s",
        args.parts.len(),
        args.out.display(),
        dataset_counts(&s),
        s.wall_s
    );
    Ok(ExitCode::SUCCESS)
}

/// A built dataset's counts and size, as `build` and `build-merge` print them.
fn dataset_counts(s: &uavnav::dataset::BuildSummary) -> String {
    format!(
        "{} routes, {} frames ({} train, {} test), {} classes, {:.1} MB",
        s.routes,
        s.frames,
        s.train_frames,
        s.test_frames,
        s.classes,
        s.bytes as f64 / 1e6
    )
}

/// How a map was held, for the summaries.
pub fn map_holding(in_memory: bool) -> String {
    if in_memory {
        "held in memory".to_string()
    } else {
        format!("read by windows, tile cache up to {} MiB (--map-cache-mb)", uavnav::geo::map_memory_bytes() >> 20)
    }
}

fn run_split(args: SplitArgs) -> Result<ExitCode> {
    let rule = args.split.rule();
    let summary =
        resplit_dataset(&args.dataset, &rule).with_context(|| format!("re-splitting {}", args.dataset.display()))?;
    println!(
        "split {} by {}: {} routes, {} moved; {} train frames, {} test frames",
        args.dataset.display(),
        serde_json::to_string(&rule)?,
        summary.routes,
        summary.moved_routes,
        summary.train_frames,
        summary.test_frames
    );
    Ok(ExitCode::SUCCESS)
}

fn run_release(args: ReleaseArgs) -> Result<ExitCode> {
    let progress = bar(0, "release");
    let summary = uavnav::dataset::release_dataset(&args.dataset, &args.out, args.overwrite, &progress)
        .with_context(|| format!("releasing {}", args.dataset.display()))?;
    progress.finish_and_clear();
    println!(
        "released {} as {}: {} train routes, {} frames, {:.1} MB; withheld {} test routes and {} frames",
        args.dataset.display(),
        args.out.display(),
        summary.routes,
        summary.frames,
        summary.bytes as f64 / 1e6,
        summary.withheld_routes,
        summary.withheld_frames
    );
    Ok(ExitCode::SUCCESS)
}

fn run_validate(args: ValidateArgs) -> Result<ExitCode> {
    if !args.dataset.is_dir() {
        anyhow::bail!("{}: not a dataset directory", args.dataset.display());
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads.unwrap_or(0)).build()?;
    let progress = bar(0, "decode");
    let options = ValidateOptions {
        sample: args.sample.map(|n| n as usize),
        sample_seed: args.sample_seed,
        map: args.map.clone(),
        registration: args.registration.clone(),
    };
    let report = pool.install(|| validate_with(Path::new(&args.dataset), &options, &progress));
    progress.finish_and_clear();
    match args.format {
        Format::Text => print!("{}", report.to_text()),
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
    }
    Ok(if report.passed { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

fn effect_for(kind: &str, params: &Option<String>) -> Result<uavnav::augment::Effect> {
    Ok(match params {
        Some(text) => {
            let overrides: serde_json::Value =
                serde_json::from_str(text).with_context(|| format!("--params {text}"))?;
            uavnav::augment::Effect::with_overrides(kind, &overrides)?
        }
        None => uavnav::augment::Effect::default_for(kind)?,
    })
}

fn run_augment(args: AugmentArgs) -> Result<ExitCode> {
    use uavnav::augment::io::{augment_batch, augment_file, parse_seed_range};
    match (&args.seeds, &args.inputs) {
        (Some(seeds), Some(inputs)) => {
            let kinds: Vec<String> = if args.kind == "all" {
                uavnav::augment::Augmentation::EFFECTS.iter().map(|a| a.as_str().to_string()).collect()
            } else {
                args.kind.split(',').map(|k| k.trim().to_string()).collect()
            };
            let effects = kinds.iter().map(|k| effect_for(k, &args.params)).collect::<Result<Vec<_>>>()?;
            let seeds = parse_seed_range(seeds)?;
            let out = args.out.clone().context("--out is required with --seeds")?;
            let progress = bar(0, "augment");
            let summary = augment_batch(&effects, inputs, &seeds, &out, &progress)?;
            progress.finish_and_clear();
            println!(
                "augmented {} inputs x {} seeds x {} kinds = {} images into {} ({:.3} ms per image per thread)",
                summary.inputs,
                seeds.end - seeds.start,
                effects.len(),
                summary.images,
                out.display(),
                summary.cpu_ms_per_image
            );
        }
        _ => {
            let [input, output] = args.files.as_slice() else {
                anyhow::bail!("give IN.png OUT.png, or --seeds, --inputs and --out for a batch");
            };
            let effect = effect_for(&args.kind, &args.params)?;
            augment_file(&effect, input, output, args.seed)?;
            println!("{} -> {} ({} seed {})", input.display(), output.display(), args.kind, args.seed);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Parses the command line and runs it. Exit codes: 0 success, 1 validation failed, 2 error.
pub fn run() -> ExitCode {
    let cli = Cli::parse();
    if let Some(mb) = cli.map_cache_mb {
        uavnav::geo::set_map_memory_mb(mb);
    }
    let result = match cli.command {
        Command::Build(args) => run_build(args),
        Command::BuildMerge(args) => run_build_merge(args),
        Command::Split(args) => run_split(args),
        Command::Validate(args) => run_validate(args),
        Command::Release(args) => run_release(args),
        Command::Augment(args) => run_augment(args),
        Command::Ingest(args) => ingest::run_ingest(args),
        Command::Train(args) => train::run_train(args),
        Command::Rollouts(args) => train::run_rollouts(args),
        Command::Bench(args) => bench::run_bench(args),
        Command::Report(args) => bench::run_report(args),
        Command::Check(args) => check::run_check(args),
        Command::Serve(args) => serve::run_serve(args),
        Command::Submit(args) => submit::run_submit(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
