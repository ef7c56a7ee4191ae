//! Evaluations as Slurm job arrays: the cluster scripts of benchmark/cluster/ submitted with
//! `sbatch`, one array task per shard (`slurm.sh`) and a merge job that waits for all of them
//! (`merge.sh`, `--dependency=afterok`). The shards, their journals and the merge live in
//! `runs/ID.slurm/` of the state folder, which the nodes must share. The job ids are kept
//! there too: a server killed while the jobs run waits for the same jobs when it starts
//! again, and one whose jobs ended without a merged run submits the array again, whose tasks
//! skip the shards that finished and resume the others from their journals.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::config::{Phase, Slurm};
use super::worker::Shared;

/// The cluster scripts: the checkout's the binary was built from.
fn scripts() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("benchmark/cluster")
}

/// The (array, merge) job ids kept for a run.
fn read_jobs(file: &Path) -> Option<(String, String)> {
    let text = std::fs::read_to_string(file).ok()?;
    let (array, merge) = text.trim().split_once(' ')?;
    Some((array.to_string(), merge.to_string()))
}

fn sbatch(cluster: &Path, args: &[String], script: &str, env: &[(&str, String)]) -> Result<String> {
    let path = scripts().join(script);
    if !path.is_file() {
        bail!("{}: the cluster script is missing (it comes with uavnav's checkout)", path.display());
    }
    let mut command = Command::new("sbatch");
    command.arg("--parsable").args(args).arg(&path).current_dir(cluster).stdin(Stdio::null());
    // The scripts find the checkout by UAVNAV_REPO; every task gets the server's environment.
    command.env("UAVNAV_REPO", Path::new(env!("CARGO_MANIFEST_DIR")));
    for (key, value) in env {
        command.env(key, value);
    }
    let out = command.output().context("cannot run sbatch (is Slurm's client installed?)")?;
    if !out.status.success() {
        bail!("sbatch {script}: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or_default().to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch {script}: no job id in {text:?}");
    }
    Ok(id)
}

/// Whether Slurm still knows any of `jobs` as pending or running.
fn queued(jobs: &[&str]) -> Result<bool> {
    let out = Command::new("squeue")
        .args(["-h", "-o", "%i", "-j", &jobs.join(",")])
        .stdin(Stdio::null())
        .output()
        .context("cannot run squeue")?;
    // squeue fails for ids it no longer knows: gone, as an empty list is.
    Ok(out.status.success() && !String::from_utf8_lossy(&out.stdout).trim().is_empty())
}

/// The merged run of `report/`, once merge.sh has written it: its one model folder.
fn merged(report: &Path) -> Option<PathBuf> {
    std::fs::read_dir(report).ok()?.flatten().map(|e| e.path()).find(|p| p.join("results.json").is_file())
}

fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(3)..].join(" | ")
}

/// Flies `model` on `phase` as a Slurm array and moves the merged run to `out`.
pub fn fly(shared: &Shared, slurm: &Slurm, model: &str, phase: &Phase, out: &Path) -> Result<()> {
    let config = &shared.config;
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let cluster = out.with_file_name(format!("{name}.slurm"));
    std::fs::create_dir_all(&cluster).with_context(|| format!("{}", cluster.display()))?;
    let cluster = cluster.canonicalize()?;
    let jobs_file = cluster.join("jobs");
    let report = cluster.join("report");
    let started = Instant::now();
    loop {
        if let Some(run) = merged(&report) {
            std::fs::rename(&run, out).with_context(|| format!("moving {} to {}", run.display(), out.display()))?;
            let _ = std::fs::remove_dir_all(&report);
            return Ok(());
        }
        let jobs = read_jobs(&jobs_file);
        let alive = match &jobs {
            Some((array, merge)) => queued(&[array, merge])?,
            None => false,
        };
        if !alive {
            if let Some((_, merge)) = &jobs {
                // The jobs ended and no run was merged: why, then submit again (at most once
                // more than the first time, so a broken model fails instead of looping).
                let why = tail(&cluster.join("merge.out"));
                if cluster.join("resubmitted").exists() {
                    bail!("the Slurm jobs of this evaluation ended without a merged run (merge job {merge}: {why})");
                }
                std::fs::write(cluster.join("resubmitted"), why)?;
            }
            submit(shared, slurm, model, phase, &cluster, &jobs_file)?;
            continue;
        }
        if shared.stop.load(Ordering::Relaxed) {
            // The jobs go on without the server; its next start waits for them.
            bail!("the server stopped");
        }
        if started.elapsed() > Duration::from_secs(config.eval_timeout_s) {
            if let Some((array, merge)) = &jobs {
                let _ = Command::new("scancel").args([array, merge]).stdin(Stdio::null()).output();
            }
            bail!("the evaluation ran longer than eval_timeout_s = {} s", config.eval_timeout_s);
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn submit(shared: &Shared, slurm: &Slurm, model: &str, phase: &Phase, cluster: &Path, jobs_file: &Path) -> Result<()> {
    let config = &shared.config;
    let mut args = vec![
        format!("--partition={}", slurm.partition),
        format!("--array=0-{}", slurm.shards - 1),
        "--open-mode=append".to_string(),
        format!("--output={}", cluster.join("task-%a.out").display()),
    ];
    if let Some(cpus) = slurm.cpus_per_task {
        args.push(format!("--cpus-per-task={cpus}"));
    }
    if let Some(mem) = &slurm.mem {
        args.push(format!("--mem={mem}"));
    }
    if let Some(time) = &slurm.time {
        args.push(format!("--time={time}"));
    }
    let exe = shared.exe.display().to_string();
    // The tasks start in another folder, maybe on another node: every path absolute.
    let absolute = |p: &Path| p.canonicalize().with_context(|| format!("{}", p.display()));
    let dataset = absolute(&config.dataset)?.display().to_string();
    let scenario = if phase.scenario.ends_with(".toml") {
        absolute(Path::new(&phase.scenario))?.display().to_string()
    } else {
        phase.scenario.clone()
    };
    let env = [
        ("SHARDS", slurm.shards.to_string()),
        ("RUN", cluster.display().to_string()),
        ("DATASET", dataset),
        ("MODEL", model.to_string()),
        ("SCENARIO", scenario),
        ("UAVNAV", exe.clone()),
        ("EXTRA", if model.starts_with("process:") { "--sandbox".to_string() } else { String::new() }),
    ];
    let array = sbatch(cluster, &args, "slurm.sh", &env)?;
    let merge_args = [
        format!("--partition={}", slurm.partition),
        format!("--dependency=afterok:{array}"),
        "--open-mode=append".to_string(),
        format!("--output={}", cluster.join("merge.out").display()),
    ];
    let merge = sbatch(cluster, &merge_args, "merge.sh", &[("RUN", cluster.display().to_string()), ("UAVNAV", exe)])?;
    let temp = jobs_file.with_extension("partial");
    std::fs::write(&temp, format!("{array} {merge}\n"))?;
    std::fs::rename(&temp, jobs_file)?;
    eprintln!("serve: {} on {}: Slurm array {array} ({} shards), merge {merge}", model, phase.name, slurm.shards);
    Ok(())
}
