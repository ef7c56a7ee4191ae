//! A phase's leaderboard: each team's best scored submission, ranked by SR@25 without
//! disturbances, then with. An open phase also gets `uavnav report --html` over those runs
//! (relabelled by team), made again after every scored submission; a hidden phase shows its
//! rates only, never the tracks of its routes.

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
    (s.ideal.sr25, s.disturbed.sr25)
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
    if entries.is_empty() {
        return Ok(());
    }
    let staging = shared.config.boards().join(format!(".{phase}.entries"));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).with_context(|| format!("{}", staging.display()))?;
    let mut inputs = Vec::new();
    for (submission, _) in &entries {
        let source = run_dir(&shared.config, submission.id).join("results.json");
        let text = std::fs::read_to_string(&source).with_context(|| format!("{}", source.display()))?;
        let mut value: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not results", source.display()))?;
        // The board names an entry by its team and submission, not by the stored file's name.
        value["model"] = serde_json::Value::String(format!("{} #{}", submission.team, submission.id));
        let dir = staging.join(submission.id.to_string());
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join("results.json"), serde_json::to_vec(&value)?)?;
        inputs.push(dir);
    }
    let out = report_dir(shared, phase);
    let mut command = Command::new(&shared.exe);
    super::worker::die_with_server(&mut command);
    let status = command
        .arg("report")
        .args(&inputs)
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
