//! The evaluation workers: each first flies the config's baselines that a phase has no run of
//! yet, then takes the oldest queued submission and scores it with a `uavnav bench` child
//! process (the limits bench applies to any submission hold there), then makes the phase's
//! leaderboard again. A run journals every flight, so one the server was killed in resumes
//! where it stopped.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::config::Config;
use super::store::{Store, Submission};

/// A scored run's rates, as the leaderboard shows them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Scores {
    pub ideal: Rate,
    pub disturbed: Rate,
}

/// SR@25 of a set of flights, 0-1, with its route-bootstrap interval.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Rate {
    pub flights: usize,
    pub sr25: f64,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
}

/// What every worker shares.
pub struct Shared {
    pub config: Config,
    pub store: Mutex<Store>,
    /// The `uavnav` binary the evaluations run.
    pub exe: PathBuf,
    pub stop: AtomicBool,
    /// Serialises the leaderboards' regeneration.
    pub boards: Mutex<()>,
    /// Baseline runs (phase, model) a worker has taken since the server started: each is
    /// flown once, and one that failed is not tried again until the next start.
    pub baselines_taken: Mutex<std::collections::BTreeSet<(String, String)>>,
    /// The scores of the baseline runs (phase, model) read so far: a finished run does not
    /// change, and the board would otherwise recompute its summary at every request.
    pub baseline_scores: Mutex<std::collections::BTreeMap<(String, String), Scores>>,
}

impl Shared {
    pub fn store(&self) -> std::sync::MutexGuard<'_, Store> {
        // A worker that panicked while holding the lock left the connection itself usable.
        self.store.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// The family recorded for a `process:` archive (an ONNX file's is its contract's).
pub const PROCESS_FAMILY: &str = "process";

/// Where a submitted file is kept: an ONNX file, or a `process:` archive.
pub fn blob_path(config: &Config, sha256: &str, family: &str) -> PathBuf {
    let extension = if family == PROCESS_FAMILY { "tar.gz" } else { "onnx" };
    config.blobs().join(format!("{sha256}.{extension}"))
}

pub fn run_dir(config: &Config, id: i64) -> PathBuf {
    config.runs().join(format!("{id}"))
}

/// The journal bench keeps while a run into `out` is under way ([`uavnav::sim::journal`]).
fn journal_path(out: &Path) -> PathBuf {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!(".{name}.staging")).join("journal.jsonl")
}

/// Flights done and to do of a running submission, from its journal (the first line is the
/// run's identity, each other one a flight).
pub fn progress(config: &Config, submission: &Submission) -> Option<(usize, usize)> {
    let total = config.phase(&submission.phase)?.flights;
    let text = std::fs::read_to_string(journal_path(&run_dir(config, submission.id))).unwrap_or_default();
    Some((text.lines().count().saturating_sub(1).min(total), total))
}

/// Starts `count` workers.
pub fn start(shared: &Arc<Shared>, count: usize) -> Vec<std::thread::JoinHandle<()>> {
    (0..count)
        .map(|i| {
            let shared = Arc::clone(shared);
            std::thread::Builder::new()
                .name(format!("evaluation-{i}"))
                .spawn(move || work(&shared))
                .unwrap_or_else(|e| panic!("cannot start an evaluation thread: {e}"))
        })
        .collect()
}

/// Takes a baseline that a phase has no run of and no worker has taken, if any.
fn take_baseline(shared: &Shared) -> Option<(String, super::config::Baseline)> {
    let mut taken = shared.baselines_taken.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    for phase in &shared.config.phases {
        for baseline in &shared.config.baselines {
            let key = (phase.name.clone(), baseline.model.clone());
            if taken.contains(&key) {
                continue;
            }
            taken.insert(key);
            if !shared.config.baseline_run(&phase.name, baseline).join("results.json").is_file() {
                return Some((phase.name.clone(), baseline.clone()));
            }
        }
    }
    None
}

fn work(shared: &Shared) {
    while !shared.stop.load(Ordering::Relaxed) {
        if let Some((phase, baseline)) = take_baseline(shared) {
            let out = shared.config.baseline_run(&phase, &baseline);
            match fly(shared, &baseline.model, &phase, &out) {
                Ok(()) => {
                    if let Err(e) = super::board::regenerate(shared, &phase) {
                        eprintln!("serve: the {phase} leaderboard: {e:#}");
                    }
                }
                Err(e) => eprintln!("serve: baseline {} on {phase}: {e:#}", baseline.name),
            }
            continue;
        }
        let claimed = shared.store().claim();
        match claimed {
            Ok(Some(submission)) => {
                let id = submission.id;
                let outcome = evaluate(shared, &submission);
                let recorded = match outcome {
                    Ok(scores) => {
                        let json = serde_json::to_string(&scores).unwrap_or_default();
                        shared.store().finish_scored(id, Some(scores.ideal.sr25), Some(scores.disturbed.sr25), &json)
                    }
                    Err(e) if shared.stop.load(Ordering::Relaxed) => {
                        // Stopped with the server: it stays running, and is queued again at the next start.
                        eprintln!("serve: submission {id} stopped with the server: {e:#}");
                        Ok(())
                    }
                    Err(e) => shared.store().finish_failed(id, &format!("{e:#}")),
                };
                if let Err(e) = recorded {
                    eprintln!("serve: submission {id}: cannot record its outcome: {e:#}");
                }
                if let Err(e) = super::board::regenerate(shared, &submission.phase) {
                    eprintln!("serve: the {} leaderboard: {e:#}", submission.phase);
                }
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(250)),
            Err(e) => {
                eprintln!("serve: the queue: {e:#}");
                std::thread::sleep(Duration::from_secs(2));
            }
        }
    }
}

/// Flies one submission (or finishes its interrupted run) and reads its scores.
fn evaluate(shared: &Shared, submission: &Submission) -> Result<Scores> {
    let config = &shared.config;
    let out = run_dir(config, submission.id);
    let blob = blob_path(config, &submission.sha256, &submission.family);
    let model = if submission.family == PROCESS_FAMILY {
        // Unpacked once, by its sha256; bench runs it in the sandbox or not at all.
        let folder = config.programs().join(&submission.sha256);
        let command = super::archive::unpack(&blob, &folder, super::archive_limit(config))
            .with_context(|| format!("the archive of submission {}", submission.id))?;
        format!("process:{}", command.join(" "))
    } else {
        format!("onnx:{}", blob.display())
    };
    fly(shared, &model, &submission.phase, &out)?;
    scores_of(&out)
}

/// Flies `model` (a `bench --model` value) on `phase`'s scenario into `out`, unless `out`
/// has its results: from its journal if a run into it was stopped, with its log beside it.
fn fly(shared: &Shared, model: &str, phase: &str, out: &Path) -> Result<()> {
    let config = &shared.config;
    let phase =
        config.phase(phase).with_context(|| format!("phase {phase:?} is no longer in {}", config.path.display()))?;
    if !out.join("results.json").is_file() {
        if let Some(parent) = out.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("{}", parent.display()))?;
        }
        if let Some(slurm) = &config.slurm {
            return super::slurm::fly(shared, slurm, model, phase, out);
        }
        let threads =
            (std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get) / config.workers).max(1);
        let mut command = Command::new(&shared.exe);
        command
            .arg("bench")
            .arg("--dataset")
            .arg(&config.dataset)
            .arg("--scenario")
            .arg(&phase.scenario)
            .arg("--model")
            .arg(model)
            .args(if model.starts_with("process:") { &["--sandbox"][..] } else { &[] })
            .arg("--threads")
            .arg(threads.to_string())
            .arg("--out")
            .arg(out);
        // A run the server was stopped in goes on from its journal.
        command.arg(if journal_path(out).is_file() { "--resume" } else { "--overwrite" });
        let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let log_path = out.with_file_name(format!("{name}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("{}: cannot write the run's log", log_path.display()))?;
        command.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
        die_with_server(&mut command);
        let mut child = command.spawn().with_context(|| format!("cannot start {}", shared.exe.display()))?;
        let started = Instant::now();
        let limit = Duration::from_secs(config.eval_timeout_s);
        let status = loop {
            if let Some(status) = child.try_wait()? {
                break status;
            }
            if shared.stop.load(Ordering::Relaxed) || started.elapsed() > limit {
                let _ = child.kill();
                let _ = child.wait();
                if shared.stop.load(Ordering::Relaxed) {
                    anyhow::bail!("the server stopped");
                }
                anyhow::bail!("the evaluation ran longer than eval_timeout_s = {} s", config.eval_timeout_s);
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        if !status.success() {
            anyhow::bail!("bench failed ({status}): {}", last_error(&log_path));
        }
    }
    Ok(())
}

/// Makes a child process end when the server does, even by `kill -9`: an evaluation left
/// running would write the journal the restarted server resumes from.
pub fn die_with_server(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    let server = std::process::id();
    // SAFETY: between fork and exec the closure calls only async-signal-safe functions
    // (prctl, getppid) and allocates nothing on success.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The server may have died before prctl took effect.
            if u32::try_from(libc::getppid()).ok() != Some(server) {
                return Err(std::io::Error::other("the server is gone"));
            }
            Ok(())
        });
    }
}

/// The run's SR@25 with and without disturbances, and their intervals.
pub fn scores_of(run: &Path) -> Result<Scores> {
    let summary = uavnav::report::RunResults::read(run)?.summary();
    let rate = |s: &uavnav::report::SetSummary| Rate {
        flights: s.metrics.flights,
        sr25: s.metrics.sr25,
        lo: s.sr25_ci.map(|c| c.lo),
        hi: s.sr25_ci.map(|c| c.hi),
    };
    Ok(Scores { ideal: rate(&summary.ideal), disturbed: rate(&summary.disturbed) })
}

/// The last `error:` line of a run's log, or its last line.
fn last_error(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    let line = lines.iter().rev().find(|l| l.starts_with("error:")).or(lines.last()).copied().unwrap_or("no output");
    line.chars().take(600).collect()
}
