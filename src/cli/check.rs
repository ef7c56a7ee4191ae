//! `uavnav check SUBMISSION`: whether a submission will be scored, and if not why, in seconds
//! and before a host runs it. A model file is held to the contract, loaded by each runtime,
//! flown through a short probe flight twice per runtime (finite, deterministic, within the step
//! budget) and, for matching models, its candidate storage counted; a program is started in
//! the sandbox, briefed, asked a few steps, and its answers parsed. Every finding is listed;
//! exit 0 ready, 1 not ready, 2 bad input.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};
use serde::Serialize;

use uavnav::adapter::onnx::contract::{self, ContractError, Output};
use uavnav::adapter::onnx::engine::{locate_ort_library, RuntimeKind, TRACT_BUILT};
use uavnav::adapter::onnx::{OnnxFactory, OnnxOptions};
use uavnav::adapter::process::{ProcessConfig, ProcessFactory};
use uavnav::adapter::sandbox::{find_program, program_installation, submission_folders, Limits, Sandbox};
use uavnav::adapter::{check_candidate_count, Answer, Track};
use uavnav::camera::{Camera, Renderer};
use uavnav::dataset::tables::read_classes;
use uavnav::dataset::CLASSES_FILE;
use uavnav::geo::{MapPoint, OpenOptions, Orthophoto};
use uavnav::route::Polyline;
use uavnav::sim::check::{Probe, ProbeRun};
use uavnav::sim::World;

#[derive(Clone, Copy, ValueEnum)]
pub enum Format {
    Text,
    Json,
}

#[derive(Args)]
#[command(after_help = "Exit codes: 0 ready to submit, 1 not ready (every finding is listed), 2 bad input.\n\
Example:\n  uavnav check onnx:model.onnx --dataset out/quick\n  uavnav check 'process:python3 my_policy.py' --format json")]
pub struct CheckArgs {
    /// The submission: onnx:FILE (or a path ending .onnx), or process:COMMAND
    submission: String,
    /// A dataset to check against: its classes, its first test route's views and its
    /// candidate storage [default: views of the default map, and 100 classes]
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Candidate images per step for a matching model (1 + 4k) [default: 9]
    #[arg(long)]
    candidates: Option<usize>,
    /// The host's budget per answer, seconds (bench's --step-timeout)
    #[arg(long, default_value_t = 10.0)]
    step_timeout: f64,
    /// The host's budget for a program's start and first reset, seconds (bench's --start-timeout)
    #[arg(long, default_value_t = 60.0)]
    start_timeout: f64,
    /// Steps of the probe flight
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..=200))]
    steps: u64,
    /// What the probe shows the policy: full (start, end and route too) or paper
    #[arg(long, default_value = "full")]
    track: String,
    /// The ONNX Runtime library (default: data/onnxruntime/, as setup fetches it)
    #[arg(long)]
    ort_library: Option<PathBuf>,
    /// Run a process: policy unconfined instead of in the sandbox
    #[arg(long)]
    no_sandbox: bool,
    /// CPU seconds each process of a sandboxed policy may use in a flight (bench's --policy-cpu)
    #[arg(long, default_value_t = 600)]
    policy_cpu: u64,
    /// text, or json for a participant's CI
    #[arg(long, value_enum, default_value = "text")]
    format: Format,
}

/// One thing the check found.
#[derive(Serialize)]
struct Finding {
    /// ok, warn (scored, but worth knowing) or fail (it will not be scored).
    status: &'static str,
    what: String,
    detail: String,
}

#[derive(Serialize)]
struct Report {
    submission: String,
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    family: Option<String>,
    ready: bool,
    findings: Vec<Finding>,
}

impl Report {
    fn push(&mut self, status: &'static str, what: &str, detail: impl Into<String>) {
        self.findings.push(Finding { status, what: what.to_string(), detail: detail.into() });
    }
    fn ok(&mut self, what: &str, detail: impl Into<String>) {
        self.push("ok", what, detail);
    }
    fn warn(&mut self, what: &str, detail: impl Into<String>) {
        self.push("warn", what, detail);
    }
    fn fail(&mut self, what: &str, detail: impl Into<String>) {
        self.push("fail", what, detail);
    }
}

/// Where the probe's views come from.
struct Ground {
    probe: Probe,
    world: Option<World>,
}

const STEP_M: f64 = 30.0;
const HISTORY: usize = 5;
const SPACING_M: f64 = 50.0;

fn ground(args: &CheckArgs, candidates: Option<usize>) -> Result<Ground> {
    let steps = args.steps as usize;
    let with = candidates.map(|n| (n, SPACING_M));
    if let Some(dataset) = &args.dataset {
        let world = World::open(dataset, None, None).with_context(|| format!("opening {}", dataset.display()))?;
        let route = &world.routes[0];
        let probe = Probe::render(
            &world.map,
            &world.renderer,
            world.camera,
            (*route.plan).clone(),
            route.altitude_m,
            steps,
            STEP_M,
            HISTORY,
            with,
        )
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{}: rendering the probe views", dataset.display()))?;
        return Ok(Ground { probe, world: Some(world) });
    }
    let path = super::default_map();
    let map = Orthophoto::open(&path, &OpenOptions::default()).with_context(|| {
        format!("{}: the default map (scripts/setup.sh fetches it; or pass --dataset)", path.display())
    })?;
    let b = map.georef.bounds();
    let centre = MapPoint::new(0.5 * (b.min_x_m + b.max_x_m), 0.5 * (b.min_y_m + b.max_y_m));
    let length = STEP_M * (steps as f64 + 2.0);
    let plan = Polyline::new(vec![
        MapPoint::new(centre.x_m - 0.5 * length, centre.y_m),
        MapPoint::new(centre.x_m + 0.5 * length, centre.y_m),
    ]);
    let renderer = Renderer::new(&map);
    let probe = Probe::render(&map, &renderer, Camera::paper(), plan, 400.0, steps, STEP_M, HISTORY, with)
        .map_err(anyhow::Error::msg)
        .context("rendering the probe views from the default map")?;
    Ok(Ground { probe, world: None })
}

fn median(values: &[f64]) -> f64 {
    uavnav::metrics::quantile(values, 0.5).unwrap_or(0.0)
}

fn describe(answer: &Answer) -> String {
    match answer {
        Answer::Heading { heading_deg } => format!("heading {heading_deg:.3} deg"),
        Answer::Position { position } => format!("position ({:.2}, {:.2})", position.x_m, position.y_m),
    }
}

/// Findings of a probe run: the reset, every step's answer, the latency against the budget.
fn judge_run(report: &mut Report, label: &str, run: &ProbeRun, args: &CheckArgs) {
    if let Err(e) = &run.reset {
        report.fail(&format!("{label}: reset"), e.to_string());
        return;
    }
    match run.answers.iter().position(Result::is_err) {
        Some(i) => {
            if let Some(Err(e)) = run.answers.get(i) {
                report.fail(&format!("{label}: step {i}"), e.to_string());
            }
        }
        None => {
            let first = run.answers.first().and_then(|a| a.as_ref().ok()).map(describe).unwrap_or_default();
            report.ok(
                &format!("{label}: answers"),
                format!("{} steps answered, each parsed and finite; step 0: {first}", run.answers.len()),
            );
        }
    }
    let budget_ms = args.step_timeout * 1e3;
    let worst = run.latencies_ms.iter().copied().fold(0.0, f64::max);
    let detail = format!(
        "median {:.2} ms, slowest {:.2} ms per step on this machine; the host's budget is {:.0} ms (--step-timeout)",
        median(&run.latencies_ms),
        worst,
        budget_ms
    );
    if worst > budget_ms {
        report.fail(&format!("{label}: latency"), detail);
    } else if worst > 0.5 * budget_ms {
        report.warn(
            &format!("{label}: latency"),
            format!("{detail}: within a factor 2 of it, a slower host may time out"),
        );
    } else {
        report.ok(&format!("{label}: latency"), detail);
    }
}

/// Whether two runs answered alike, bit for bit.
fn judge_determinism(report: &mut Report, label: &str, a: &ProbeRun, b: &ProbeRun, fail: bool) {
    let whole = |r: &ProbeRun| r.reset.is_ok() && !r.answers.is_empty() && r.answers.iter().all(Result::is_ok);
    if !whole(a) || !whole(b) {
        return;
    }
    let differs = a.answers.iter().zip(&b.answers).enumerate().find(|(_, (x, y))| match (x, y) {
        (Ok(x), Ok(y)) => x != y,
        _ => false,
    });
    match differs {
        None => report.ok(&format!("{label}: deterministic"), "two fresh runs gave the same answers, bit for bit"),
        Some((i, (Ok(x), Ok(y)))) => {
            let detail = format!("step {i}: {} then {}: results would not reproduce", describe(x), describe(y));
            if fail {
                report.fail(&format!("{label}: deterministic"), detail);
            } else {
                report.warn(&format!("{label}: deterministic"), detail);
            }
        }
        Some(_) => {}
    }
}

fn check_onnx(args: &CheckArgs, path: &Path, report: &mut Report) -> Result<()> {
    let bytes = match contract::read_model_bytes(path) {
        Ok(bytes) => bytes,
        Err(ContractError::Read { path, source }) => bail!("{}: cannot read the model: {source}", path.display()),
        Err(e) => {
            report.fail("contract", e.to_string());
            return Ok(());
        }
    };
    let model = match contract::decode(path, &bytes) {
        Ok(model) => model,
        Err(e) => {
            report.fail("contract", e.to_string());
            return Ok(());
        }
    };
    let classes = match &args.dataset {
        Some(dataset) => read_classes(&dataset.join(CLASSES_FILE))?.len(),
        None => 100,
    };
    let frame_size = (320, 180);
    let found = match contract::inspect(path, &model, classes, frame_size) {
        Err(ContractError::ClassCount { found, .. }) if args.dataset.is_none() => {
            report.warn(
                "classes",
                format!("class_logits has {found} classes; a dataset of the built-in presets has 100 (pass --dataset to check against yours)"),
            );
            contract::inspect(path, &model, found, frame_size).map(|c| (c, found))
        }
        other => other.map(|c| (c, classes)),
    };
    let (contract, classes) = match found {
        Ok(found) => found,
        Err(e) => {
            report.fail("contract", e.to_string());
            report.warn("runtimes", "not loaded: the file breaks the contract");
            return Ok(());
        }
    };
    report.family = Some(contract.output.family().to_string());
    let inputs: Vec<String> =
        contract.input_shapes().iter().map(|(name, shape)| format!("{name} {shape:?} float32")).collect();
    let output = match contract.output {
        Output::ClassLogits { classes } => format!("class_logits [1, {classes}]"),
        Output::Embedding { width } => format!("embedding [1, {width}]"),
        Output::Heading => "heading [1, 2] (sin, cos)".into(),
        Output::Position => "position [1, 2]".into(),
    };
    report.ok(
        "contract",
        format!("family {}: inputs {}; output {output} float32", contract.output.family(), inputs.join(", ")),
    );
    report.ok("model", format!("opset {}, produced by {:?}, {} bytes", contract.opset, contract.producer, bytes.len()));
    let matching = matches!(contract.output, Output::Embedding { .. });
    let candidates = match (matching, args.candidates) {
        (true, Some(n)) => Some(n),
        (true, None) => {
            report.ok("candidates", "a matching model: checked with 9 candidates per step (--candidates)");
            Some(9)
        }
        (false, Some(_)) => {
            report.fail(
                "candidates",
                format!("--candidates is for matching models; this one answers {}", contract.output.tensor_name()),
            );
            None
        }
        (false, None) => None,
    };
    let track = Track::parse(&args.track).map_err(anyhow::Error::msg).context("--track")?;
    let ground = ground(args, candidates)?;
    let centroids: Vec<MapPoint> = match &args.dataset {
        Some(dataset) => read_classes(&dataset.join(CLASSES_FILE))?.into_iter().map(|c| c.centroid).collect(),
        None => {
            report.ok("centroids", "no dataset: class i stands at (i, 0), so a position's x is the class");
            (0..classes).map(|i| MapPoint::new(i as f64, 0.0)).collect()
        }
    };
    let ort = locate_ort_library(args.ort_library.as_deref());
    let mut answers: Vec<(String, ProbeRun)> = Vec::new();
    for runtime in [RuntimeKind::Tract, RuntimeKind::Ort] {
        let label = runtime.describe();
        if runtime == RuntimeKind::Tract && !TRACT_BUILT {
            report.warn(&label, "not in this build of uavnav (built without the `tract` feature), so not checked");
            continue;
        }
        if runtime == RuntimeKind::Ort && !ort.exists() {
            report.warn(
                "onnxruntime",
                format!("{}: not installed here (scripts/setup.sh fetches it), so not checked", ort.display()),
            );
            continue;
        }
        let options = OnnxOptions {
            runtime,
            ort_library: ort.clone(),
            threads: 1,
            class_centroids: centroids.clone(),
            frame_size: (ground.probe.camera.width_px as usize, ground.probe.camera.height_px as usize),
            candidates,
        };
        let factory = match OnnxFactory::open(path, &options) {
            Ok(factory) => factory,
            Err(e) => {
                report.fail(&label, format!("cannot load it: {e}"));
                continue;
            }
        };
        report.ok(&label, "loads it");
        let first = ground.probe.fly(&factory, track, 1, &mut || {});
        let second = ground.probe.fly(&factory, track, 1, &mut || {});
        match (first, second) {
            (Ok(a), Ok(b)) => {
                judge_run(report, &label, &a, args);
                judge_determinism(report, &label, &a, &b, true);
                answers.push((label, a));
            }
            (Err(e), _) | (_, Err(e)) => report.fail(&label, format!("cannot start a run: {e}")),
        }
    }
    if let [(a_name, a), (b_name, b)] = answers.as_slice() {
        let worst = a.answers.iter().zip(&b.answers).filter_map(|(x, y)| match (x, y) {
            (Ok(Answer::Heading { heading_deg: x }), Ok(Answer::Heading { heading_deg: y })) => {
                Some(((x - y + 540.0).rem_euclid(360.0) - 180.0).abs())
            }
            (Ok(Answer::Position { position: x }), Ok(Answer::Position { position: y })) => Some(x.distance_to(*y)),
            _ => None,
        });
        let worst = worst.fold(0.0, f64::max);
        let unit = if matches!(contract.output, Output::Heading) { "deg" } else { "m" };
        report.ok("runtimes agree", format!("{a_name} and {b_name}: answers within {worst:.4} {unit} of each other"));
    }
    if let (Some(count), Some(world)) = (candidates, &ground.world) {
        let mut total = 0u64;
        for route in &world.routes {
            total += world.candidate_storage_bytes(route, count, SPACING_M, STEP_M).map_err(anyhow::Error::msg)?;
        }
        report.ok(
            "storage",
            format!(
                "the candidate sets of the dataset's {} test routes: {:.1} MB, encoded as frames (the Storage column)",
                world.routes.len(),
                total as f64 / 1e6
            ),
        );
    } else if candidates.is_some() {
        report.ok("storage", "pass --dataset to count the candidate storage of its test routes");
    }
    Ok(())
}

/// A scratch folder removed when the check ends, however it ends.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Lines of an external policy's stderr that say the sandbox refused something.
fn denials(work_dir: &Path) -> Vec<String> {
    const SIGNS: [&str; 7] = [
        "Permission denied",
        "Read-only file system",
        "Operation not permitted",
        "Network is unreachable",
        "Temporary failure in name resolution",
        "Cannot allocate memory",
        "MemoryError",
    ];
    let mut found = Vec::new();
    let mut stack = vec![work_dir.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.file_name().is_some_and(|n| n == "stderr.log") {
                let text = std::fs::read_to_string(&path).unwrap_or_default();
                for line in text.lines().filter(|l| SIGNS.iter().any(|s| l.contains(s))) {
                    let line = line.trim().chars().take(300).collect::<String>();
                    if !found.contains(&line) {
                        found.push(line);
                    }
                }
            }
        }
    }
    found
}

fn check_process(args: &CheckArgs, command: &str, report: &mut Report) -> Result<()> {
    let mut command: Vec<String> = command.split_whitespace().map(str::to_string).collect();
    if command.is_empty() {
        bail!("process: no command given");
    }
    let candidates = match args.candidates {
        Some(n) => {
            check_candidate_count(n).map_err(anyhow::Error::msg).context("--candidates")?;
            Some(n)
        }
        None => None,
    };
    let track = Track::parse(&args.track).map_err(anyhow::Error::msg).context("--track")?;
    let ground = ground(args, candidates)?;
    let staging = Scratch(std::env::temp_dir().join(format!("uavnav-check-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&staging.0);
    let work_dir = staging.0.join("work");
    let sandbox = match find_program("bwrap") {
        Some(bwrap) if !args.no_sandbox => {
            let mut read_only = submission_folders(&mut command);
            if let Some(program) = command.first() {
                read_only.extend(program_installation(program));
            }
            let forbidden: Vec<PathBuf> = args.dataset.iter().cloned().collect();
            let limits = Limits { cpu_seconds: args.policy_cpu.max(1), ..Limits::default() };
            let sandbox = Sandbox::new(Some(bwrap), limits, &read_only, &forbidden)?;
            report.ok("sandbox", "runs in bubblewrap as bench runs it: no network, its own folders read-only, limited memory, processes and CPU");
            Some(sandbox)
        }
        _ => {
            report.warn(
                "sandbox",
                if args.no_sandbox {
                    "run unconfined (--no-sandbox)"
                } else {
                    "bwrap is not installed: run unconfined, unlike on a host"
                },
            );
            None
        }
    };
    let factory = match ProcessFactory::new(ProcessConfig {
        command,
        work_dir: work_dir.clone(),
        timeout: super::wait("--step-timeout", args.step_timeout, 1.0)?,
        start_timeout: super::wait("--start-timeout", args.start_timeout, 1.0)?,
        candidates,
        sandbox,
    }) {
        Ok(factory) => factory,
        Err(e) => {
            report.fail("start", e.to_string());
            return Ok(());
        }
    };
    let mut denied = Vec::new();
    let mut scan = || {
        for line in denials(&work_dir) {
            if !denied.contains(&line) {
                denied.push(line);
            }
        }
    };
    let first = ground.probe.fly(&factory, track, 1, &mut scan);
    let second = ground.probe.fly(&factory, track, 1, &mut scan);
    match (&first, &second) {
        (Ok(a), Ok(b)) => {
            if a.reset.is_ok() {
                let detail = format!(
                    "started and ready in {:.2} s; the host's budget is {:.0} s (--start-timeout)",
                    a.reset_s, args.start_timeout
                );
                if a.reset_s > 0.5 * args.start_timeout {
                    report.warn("reset", format!("{detail}: within a factor 2 of it"));
                } else {
                    report.ok("reset", detail);
                }
            }
            judge_run(report, "steps", a, args);
            judge_determinism(report, "steps", a, b, false);
        }
        (Err(e), _) | (_, Err(e)) => report.fail("start", e.to_string()),
    }
    for line in denied {
        report.warn("denied", format!("the policy's stderr says: {line}"));
    }
    Ok(())
}

pub fn run_check(args: CheckArgs) -> Result<ExitCode> {
    let submission = args.submission.clone();
    let mut report =
        Report { submission: submission.clone(), kind: "onnx", family: None, ready: false, findings: Vec::new() };
    if let Some(command) = submission.strip_prefix("process:") {
        report.kind = "process";
        check_process(&args, command, &mut report)?;
    } else {
        let path = submission.strip_prefix("onnx:").map(PathBuf::from).or_else(|| {
            Path::new(&submission).extension().is_some_and(|e| e == "onnx").then(|| PathBuf::from(&submission))
        });
        match path {
            Some(path) => check_onnx(&args, &path, &mut report)?,
            None => bail!("{submission:?}: expected onnx:FILE (or a .onnx path) or process:COMMAND"),
        }
    }
    report.ready = report.findings.iter().all(|f| f.status != "fail");
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
        Format::Text => {
            println!(
                "{} ({}{})",
                report.submission,
                report.kind,
                report.family.as_ref().map(|f| format!(", {f}")).unwrap_or_default()
            );
            for f in &report.findings {
                println!("  [{}] {}: {}", f.status, f.what, f.detail);
            }
            let failed = report.findings.iter().filter(|f| f.status == "fail").count();
            if report.ready {
                println!("ready: it will be scored");
            } else {
                println!("not ready: {failed} problem(s) above would stop it being scored");
            }
        }
    }
    Ok(if report.ready { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
