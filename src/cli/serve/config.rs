//! `challenge.toml`: what a hosted challenge scores, where it keeps its state, and its limits.
//!
//! ```toml
//! dataset = "out/quick"             # a built dataset; every phase flies its test routes
//! state = "challenge"               # the database, submitted files and runs (made by `serve init`)
//! address = "127.0.0.1:8080"        # loopback unless told otherwise
//! workers = 1                       # evaluations at a time
//! max_upload_mb = 64
//! baselines = ["dead-reckoning", "onnx:baselines/angle.onnx"]   # flown once per phase, on every board
//! process_archives = false          # also take process: programs (tar.gz), run in the sandbox
//!
//! [slurm]                           # optional: each evaluation a sharded Slurm array instead
//! partition = "gpu"                 # of a bench child (benchmark/cluster/slurm.sh, merge.sh)
//! shards = 8
//! cpus_per_task = 2                 # optional, as are mem = "8G" and time = "02:00:00"
//!
//! [[phases]]
//! name = "dev"
//! scenario = "quick"                # a built-in name or a scenario file
//! per_day = 5                       # submissions per team in any 24 hours
//! total = 50                        # submissions per team in the phase
//!
//! [[phases]]
//! name = "test"
//! scenario = "benchmark/scenarios/hidden.toml"
//! hidden = true                     # rates only: no tracks of its routes are shown
//! scores_open = false               # the host opens the scores (`scores_open = true`) later
//! ```
//!
//! Relative paths are the config file's folder's.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    dataset: PathBuf,
    state: PathBuf,
    #[serde(default = "default_address")]
    address: String,
    #[serde(default = "default_workers")]
    workers: usize,
    #[serde(default = "default_upload_mb")]
    max_upload_mb: u64,
    /// Seconds an evaluation may run before it is stopped and failed.
    #[serde(default = "default_eval_timeout")]
    eval_timeout_s: u64,
    /// `bench --model` values flown once per phase and shown on its board beside the teams.
    #[serde(default)]
    baselines: Vec<String>,
    /// Also take `process:` programs as archives; they run in bench's sandbox only.
    #[serde(default)]
    process_archives: bool,
    slurm: Option<Slurm>,
    phases: Vec<Phase>,
}

/// Evaluations on a Slurm cluster: each one a job array of `shards` tasks
/// (benchmark/cluster/slurm.sh) and a merge job after it (merge.sh), on storage the nodes share.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Slurm {
    pub partition: String,
    pub shards: u32,
    pub cpus_per_task: Option<u32>,
    pub mem: Option<String>,
    pub time: Option<String>,
}

fn default_address() -> String {
    "127.0.0.1:8080".into()
}
fn default_workers() -> usize {
    1
}
fn default_upload_mb() -> u64 {
    64
}
fn default_eval_timeout() -> u64 {
    6 * 3600
}

/// One phase of the challenge: its scenario and its quotas.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Phase {
    pub name: String,
    pub scenario: String,
    #[serde(default)]
    pub hidden: bool,
    #[serde(default = "default_true")]
    pub scores_open: bool,
    pub per_day: Option<u32>,
    pub total: Option<u32>,
    /// The scenario's flight count, from loading it once when the config is read.
    #[serde(skip)]
    pub flights: usize,
}

fn default_true() -> bool {
    true
}

/// The checked config, paths resolved.
#[derive(Debug, Clone)]
pub struct Config {
    pub path: PathBuf,
    pub dataset: PathBuf,
    /// The dataset's class count and frame size (width, height), as the ONNX contract wants them.
    pub classes: usize,
    pub frame: (usize, usize),
    pub state: PathBuf,
    pub address: SocketAddr,
    pub workers: usize,
    pub max_upload_bytes: u64,
    pub eval_timeout_s: u64,
    pub baselines: Vec<Baseline>,
    pub process_archives: bool,
    pub slurm: Option<Slurm>,
    pub phases: Vec<Phase>,
}

/// A model the host flies on every phase, for the teams to be compared with.
#[derive(Debug, Clone, PartialEq)]
pub struct Baseline {
    /// As the config gives it, and as the board shows it.
    pub name: String,
    /// The `bench --model` value: a file of an `onnx:` or `candle:` model made the config
    /// folder's when relative.
    pub model: String,
}

impl Config {
    /// Reads and checks `path`.
    ///
    /// # Errors
    /// An unreadable file, unknown or missing keys, or values out of range, each naming the
    /// file and the key.
    pub fn read(path: &Path) -> Result<Config> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the config", path.display()))?;
        let raw: RawConfig =
            toml::from_str(&text).with_context(|| format!("{}: not a challenge config", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &Path| if p.is_absolute() { p.to_path_buf() } else { base.join(p) };
        let address: SocketAddr = raw
            .address
            .parse()
            .with_context(|| format!("{}: address {:?} is not IP:PORT", path.display(), raw.address))?;
        if raw.workers == 0 || raw.workers > 64 {
            bail!("{}: workers = {}: expected 1 to 64", path.display(), raw.workers);
        }
        if raw.max_upload_mb == 0 || raw.max_upload_mb > 2048 {
            bail!("{}: max_upload_mb = {}: expected 1 to 2048", path.display(), raw.max_upload_mb);
        }
        if raw.phases.is_empty() {
            bail!("{}: no [[phases]]", path.display());
        }
        for (i, phase) in raw.phases.iter().enumerate() {
            let valid = !phase.name.is_empty()
                && phase.name.len() <= 32
                && phase.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !valid {
                bail!(
                    "{}: phases[{i}].name {:?}: expected 1 to 32 letters, digits, - or _",
                    path.display(),
                    phase.name
                );
            }
            if raw.phases[..i].iter().any(|p| p.name == phase.name) {
                bail!("{}: phase {:?} is named twice", path.display(), phase.name);
            }
        }
        if let Some(slurm) = &raw.slurm {
            let word = |w: &str| {
                !w.is_empty() && w.len() <= 64 && w.chars().all(|c| c.is_ascii_alphanumeric() || "-_:.".contains(c))
            };
            if !word(&slurm.partition) {
                bail!("{}: slurm.partition {:?}: expected a partition name", path.display(), slurm.partition);
            }
            if slurm.shards == 0 || slurm.shards > 1000 {
                bail!("{}: slurm.shards = {}: expected 1 to 1000", path.display(), slurm.shards);
            }
            for (key, value) in [("mem", &slurm.mem), ("time", &slurm.time)] {
                if value.as_deref().is_some_and(|v| !word(v)) {
                    bail!("{}: slurm.{key} {value:?}: expected a value sbatch takes (8G, 02:00:00)", path.display());
                }
            }
        }
        let mut baselines = Vec::new();
        for (i, name) in raw.baselines.iter().enumerate() {
            if name.trim().is_empty() || name.len() > 200 || raw.baselines[..i].contains(name) {
                bail!("{}: baselines[{i}] {name:?}: expected a `bench --model` value, each once", path.display());
            }
            let model = match name.split_once(':') {
                Some((kind @ ("onnx" | "candle"), file)) => format!("{kind}:{}", resolve(Path::new(file)).display()),
                _ => name.clone(),
            };
            baselines.push(Baseline { name: name.clone(), model });
        }
        let mut phases = raw.phases;
        for phase in &mut phases {
            // A scenario file is the config's folder's; a built-in name stays a name.
            let candidate = resolve(Path::new(&phase.scenario));
            if phase.scenario.ends_with(".toml") {
                phase.scenario = candidate.display().to_string();
            }
            let scenario = uavnav::sim::scenario::Scenario::load(&phase.scenario).with_context(|| {
                format!("{}: phase {:?}: scenario {:?}", path.display(), phase.name, phase.scenario)
            })?;
            phase.flights = scenario.total_flights();
        }
        // What an upload is checked against, read once: the dataset's classes and frame size.
        let dataset = resolve(&raw.dataset);
        let manifest = uavnav::dataset::manifest::Manifest::read(&dataset)
            .with_context(|| format!("{}: dataset {}", path.display(), dataset.display()))?;
        Ok(Config {
            path: path.to_path_buf(),
            classes: usize::try_from(manifest.counts.classes).unwrap_or(usize::MAX),
            frame: (manifest.image.width_px as usize, manifest.image.height_px as usize),
            dataset,
            state: resolve(&raw.state),
            address,
            workers: raw.workers,
            max_upload_bytes: raw.max_upload_mb * 1024 * 1024,
            eval_timeout_s: raw.eval_timeout_s,
            baselines,
            process_archives: raw.process_archives,
            slurm: raw.slurm,
            phases,
        })
    }

    pub fn phase(&self, name: &str) -> Option<&Phase> {
        self.phases.iter().find(|p| p.name == name)
    }

    pub fn database(&self) -> PathBuf {
        self.state.join("challenge.sqlite")
    }
    /// Submitted files, by sha256, outside anything the server serves.
    pub fn blobs(&self) -> PathBuf {
        self.state.join("submissions")
    }
    /// Unpacked `process:` archives, one folder each by sha256, shown to their sandboxes only.
    pub fn programs(&self) -> PathBuf {
        self.state.join("programs")
    }
    pub fn runs(&self) -> PathBuf {
        self.state.join("runs")
    }
    pub fn boards(&self) -> PathBuf {
        self.state.join("leaderboards")
    }
    /// Where `baseline` flies on `phase`: a folder named by its model's sha256, so that a
    /// config whose list changes keeps each baseline's run.
    pub fn baseline_run(&self, phase: &str, baseline: &Baseline) -> PathBuf {
        use sha2::{Digest, Sha256};
        let digest = Sha256::digest(baseline.model.as_bytes());
        let name: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
        self.state.join("baselines").join(phase).join(name)
    }
}
