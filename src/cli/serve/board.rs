//! A phase's leaderboard: each team's best scored submission, ranked as the report page ranks
//! (SR@25 with disturbances, then without), and the config's baselines beside them, unranked.
//! An open phase also gets `uavnav report --html --pairs board` over those runs (relabelled by
//! team), made again after every scored submission: its paired table compares each entry with
//! the one above it and with the baselines, every pair on a page of its own. A hidden phase
//! shows its rates only, never the tracks of its routes.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};

use super::store::Submission;
use super::worker::{run_dir, Scores, Shared};

/// The ranked entries: the best submission of each team, best first.
pub fn entries(shared: &Shared, phase: &str) -> Result<Vec<(Submission, Scores)>> {
    let mut best: Vec<(Submission, Scores)> = Vec::new();
    for s in shared.store().scored(phase)? {
        let Some(scores) = s.scores.as_deref().and_then(|j| serde_json::from_str::<Scores>(j).ok()) else { continue };
        match best.iter_mut().find(|(b, _)| b.team_id == s.team_id) {
            Some(entry) if key(&scores) > key(&entry.1) => *entry = (s, scores),
            Some(_) => {}
            None => best.push((s, scores)),
        }
    }
    best.sort_by(|a, b| {
        key(&b.1).partial_cmp(&key(&a.1)).unwrap_or(std::cmp::Ordering::Equal).then(a.0.id.cmp(&b.0.id))
    });
    Ok(best)
}

fn key(s: &Scores) -> (f64, f64) {
    (s.disturbed.sr25, s.ideal.sr25)
}

/// The config's baselines that have flown on `phase`, in the config's order, with their scores.
pub fn baselines(shared: &Shared, phase: &str) -> Vec<(super::config::Baseline, Scores)> {
    let mut known = shared.baseline_scores.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    shared
        .config
        .baselines
        .iter()
        .filter_map(|b| {
            let key = (phase.to_string(), b.model.clone());
            if let Some(scores) = known.get(&key) {
                return Some((b.clone(), scores.clone()));
            }
            let run = shared.config.baseline_run(phase, b);
            let scores = run.join("results.json").is_file().then(|| super::worker::scores_of(&run).ok()).flatten()?;
            known.insert(key, scores.clone());
            Some((b.clone(), scores))
        })
        .collect()
}

/// Where a phase's report page is.
pub fn report_dir(shared: &Shared, phase: &str) -> PathBuf {
    shared.config.boards().join(phase)
}

/// Makes the phase's report page again (open phases only).
///
/// # Errors
/// A run that cannot be read or a report that fails.
pub fn regenerate(shared: &Shared, phase: &str) -> Result<()> {
    let Some(config_phase) = shared.config.phase(phase) else { return Ok(()) };
    if config_phase.hidden {
        return Ok(());
    }
    let _one_at_a_time = shared.boards.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let entries = entries(shared, phase)?;
    let baselines: Vec<_> = shared
        .config
        .baselines
        .iter()
        .map(|b| (b, shared.config.baseline_run(phase, b)))
        .filter(|(_, run)| run.join("results.json").is_file())
        .collect();
    if entries.is_empty() && baselines.is_empty() {
        return Ok(());
    }
    let staging = shared.config.boards().join(format!(".{phase}.entries"));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).with_context(|| format!("{}", staging.display()))?;
    // The board names an entry by its team and submission, not by the stored file's name, and
    // a baseline as the config does.
    let relabel = |run: &Path, label: String, dir: PathBuf| -> Result<PathBuf> {
        let source = run.join("results.json");
        let text = std::fs::read_to_string(&source).with_context(|| format!("{}", source.display()))?;
        let mut value: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not results", source.display()))?;
        value["model"] = serde_json::Value::String(label);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join("results.json"), serde_json::to_vec(&value)?)?;
        Ok(dir)
    };
    let mut inputs = Vec::new();
    for (submission, _) in &entries {
        let label = format!("{} #{}", submission.team, submission.id);
        let run = run_dir(&shared.config, submission.id);
        inputs.push(relabel(&run, label, staging.join(submission.id.to_string()))?);
    }
    let mut baseline_inputs = Vec::new();
    for (i, (baseline, run)) in baselines.iter().enumerate() {
        baseline_inputs.push(relabel(
            run,
            format!("baseline {}", baseline.name),
            staging.join(format!("baseline-{i}")),
        )?);
    }
    let out = report_dir(shared, phase);
    let mut command = Command::new(&shared.exe);
    super::worker::die_with_server(&mut command);
    let status = command
        .arg("report")
        .args(&inputs)
        .args(baseline_inputs.iter().flat_map(|b| [std::ffi::OsStr::new("--baseline"), b.as_os_str()]))
        .args(["--pairs", "board"])
        .arg("--html")
        .arg(&out)
        .arg("--overwrite")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .with_context(|| format!("cannot start {}", shared.exe.display()))?;
    let _ = std::fs::remove_dir_all(&staging);
    if !status.status.success() {
        bail!("report failed: {}", String::from_utf8_lossy(&status.stderr).trim());
    }
    Ok(())
}

/// A file of a phase's report page, if `relative` names one inside it.
pub fn report_file(shared: &Shared, phase: &str, relative: &str) -> Option<PathBuf> {
    let root = report_dir(shared, phase).canonicalize().ok()?;
    let clean = Path::new(relative);
    if clean.components().any(|c| !matches!(c, std::path::Component::Normal(_))) {
        return None;
    }
    let file = root.join(clean).canonicalize().ok()?;
    (file.starts_with(&root) && file.is_file()).then_some(file)
}
