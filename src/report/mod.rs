//! Benchmark results: the results file of a run (every flight's tracks, headings, termination
//! and latencies), metrics per trial set, the paper's Table 1 layout in Markdown, CSV, plots,
//! and the merge of shards and of several models' runs.

pub mod html;
pub mod intervals;
pub mod offline;
pub mod plot;
pub mod table;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::adapter::sandbox::Containment;
use crate::adapter::Needs;
use crate::dataset::manifest::ToolInfo;
use crate::dataset::Split;
use crate::geo::MapPoint;
use crate::metrics::{self, closest_approach_m, FlightTrack, Metrics, Termination};
use crate::route::Polyline;
use crate::sim::world::DatasetRef;
use crate::sim::{FlightRecord, Scenario, Shard, StepTiming};
use intervals::{Interval, Spread};

/// Version of the results file layout.
pub const RESULTS_FORMAT: &str = "uavnav-bench-results/1";
pub const RESULTS_FILE: &str = "results.json";
pub const TABLE_FILE: &str = "table.md";
pub const SUMMARY_CSV: &str = "summary.csv";
pub const FLIGHTS_CSV: &str = "flights.csv";
/// A board's page of every pair's differences (`report --pairs board`).
pub const DIFFERENCES_PAGE: &str = "differences.html";
pub const COMPARISONS_CSV: &str = "comparisons.csv";
pub const ROUTE_ERROR_PLOT: &str = "route_error.svg";

/// Errors of writing, reading and merging results.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a results file: {reason}")]
    Malformed { path: PathBuf, reason: String },
    #[error("{path}: output exists; pass --overwrite to replace it")]
    OutputExists { path: PathBuf },
    #[error("{model} on {scenario}: {reason}")]
    Merge { model: String, scenario: String, reason: String },
    #[error("plot {path}: {reason}")]
    Plot { path: PathBuf, reason: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io { path: path.to_path_buf(), source }
}

/// Writes a results folder `out` through `write` into a staging folder beside it, renamed into
/// place once complete (removed if `write` fails), so that no half-written folder is left.
///
/// # Errors
/// `out` exists without `overwrite`, or `write` or the file system fails.
pub fn write_staged(
    out: &Path,
    overwrite: bool,
    write: impl FnOnce(&Path) -> Result<(), ReportError>,
) -> Result<(), ReportError> {
    if out.exists() && !overwrite {
        return Err(ReportError::OutputExists { path: out.to_path_buf() });
    }
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "results".into());
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(io(&staging))?;
    }
    std::fs::create_dir_all(&staging).map_err(io(&staging))?;
    if let Err(e) = write(&staging) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(io(out))?;
    }
    std::fs::rename(&staging, out).map_err(io(out))
}

/// A test route as the results record it (for metrics and plots without the dataset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteSummary {
    pub route_id: i32,
    pub plan: Vec<[f64; 2]>,
}

impl RouteSummary {
    pub fn polyline(&self) -> Polyline {
        Polyline::new(self.plan.iter().map(|p| MapPoint::new(p[0], p[1])).collect())
    }
}

/// Wall time and the simulator's per-step split of a run (measured, so not deterministic).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunTiming {
    pub wall_s: f64,
    pub threads: usize,
    /// Flights stepped together (`bench --flights-together`; 1, or absent in runs made before
    /// it existed: each flight alone). The latencies are per flight either way.
    #[serde(default, skip_serializing_if = "is_one_or_less")]
    pub flights_together: usize,
    /// All sets together.
    pub steps: StepTiming,
    pub per_set: BTreeMap<String, StepTiming>,
    /// Flights taken from the journal of an interrupted run (`bench --resume`); `wall_s` is
    /// the resumed session's alone.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub resumed_flights: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_one_or_less(n: &usize) -> bool {
    *n <= 1
}

/// Everything a run produced. The `timing` section and the flights' `latencies_ms` are
/// measurements; everything else is a function of the dataset, scenario, model and seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunResults {
    pub format: String,
    pub tool: ToolInfo,
    pub model: String,
    /// The sha256 of each file the model was read from, by name; absent for built-in models.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub model_files: BTreeMap<String, String>,
    pub needs: Needs,
    /// The runtime and version that ran the model (`onnx:` models), else absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runtime: Option<String>,
    /// How an external (`process:`) policy was contained: the sandbox and its limits, or
    /// `none`; absent for models run in the runner.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub containment: Option<Containment>,
    pub scenario: Scenario,
    pub dataset: DatasetRef,
    pub shard: Shard,
    pub routes: Vec<RouteSummary>,
    pub flights: Vec<FlightRecord>,
    pub timing: RunTiming,
}

/// The results file: the run, and its summary (metrics and intervals per set) for readers
/// that do not recompute it.
#[derive(Serialize)]
struct ResultsFile<'a> {
    #[serde(flatten)]
    results: &'a RunResults,
    summary: &'a Summary,
}

/// Metrics of one trial set, or of the ideal or all disturbed sets pooled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetSummary {
    pub set: String,
    pub metrics: Metrics,
    /// Test routes among the set's flights (the bootstrap's unit).
    pub routes: usize,
    /// 95 % route-bootstrap intervals of SR@25 and SR@50; `None` without flights.
    pub sr25_ci: Option<Interval>,
    pub sr50_ci: Option<Interval>,
    /// The rates' spread over repeats, for runs with `--repeats` above 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub repeats: Option<RepeatSpread>,
    pub arrived: usize,
    pub step_limit: usize,
    pub left_map: usize,
    pub policy_failed: usize,
}

/// SR@25 and SR@50 computed per repeat, then their spread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RepeatSpread {
    pub repeats: usize,
    pub sr25: Spread,
    pub sr50: Spread,
}

/// Metrics of a run: ideal ("w/o"), disturbed ("w/") and every set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub model: String,
    pub ideal: SetSummary,
    pub disturbed: SetSummary,
    pub sets: Vec<SetSummary>,
}

impl RunResults {
    /// The name a run goes by in tables, plots and pages: its model, and the map it flew over
    /// when that was not the dataset's (`bench --flight-map`), so both runs of one model stay
    /// apart.
    pub fn label(&self) -> String {
        let mut label = match &self.dataset.flight_map_path {
            Some(path) => {
                let name =
                    Path::new(path).file_name().map_or_else(|| path.clone(), |n| n.to_string_lossy().into_owned());
                format!("{} over {name}", self.model)
            }
            None => self.model.clone(),
        };
        if self.dataset.routes != Split::Test {
            label.push_str(&format!(" on {} routes", self.dataset.routes.as_str()));
        }
        label
    }

    /// Reads a results file, or `results.json` inside a results directory.
    ///
    /// # Errors
    /// Missing, unreadable or malformed file.
    pub fn read(path: &Path) -> Result<RunResults, ReportError> {
        let file = if path.is_dir() { path.join(RESULTS_FILE) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).map_err(io(&file))?;
        let malformed = |e: serde_json::Error| ReportError::Malformed { path: file.clone(), reason: e.to_string() };
        let mut value: serde_json::Value = serde_json::from_str(&text).map_err(malformed)?;
        // The summary is derived from the flights; it is recomputed, never trusted.
        if let Some(object) = value.as_object_mut() {
            object.remove("summary");
        }
        let results: RunResults = serde_json::from_value(value).map_err(malformed)?;
        if results.format != RESULTS_FORMAT {
            return Err(ReportError::Malformed {
                path: file,
                reason: format!("format {:?}, expected {RESULTS_FORMAT:?}", results.format),
            });
        }
        Ok(results)
    }

    fn polylines(&self) -> BTreeMap<i32, Polyline> {
        self.routes.iter().map(|r| (r.route_id, r.polyline())).collect()
    }

    /// Metrics per set and pooled.
    pub fn summary(&self) -> Summary {
        let routes = self.polylines();
        let ideal_sets: Vec<&str> =
            self.scenario.sets.iter().filter(|s| s.is_ideal()).map(|s| s.name.as_str()).collect();
        let seed = self.scenario.seed;
        let pick =
            |name: &str, keep: &dyn Fn(&FlightRecord) -> bool| summarise(name, &self.flights, &routes, seed, keep);
        Summary {
            model: self.label(),
            ideal: pick("w/o", &|f| ideal_sets.contains(&f.set.as_str())),
            disturbed: pick("w/", &|f| !ideal_sets.contains(&f.set.as_str())),
            sets: self.scenario.sets.iter().map(|s| pick(&s.name, &|f| f.set == s.name)).collect(),
        }
    }

    /// Writes results, table, CSVs and plots into `out` through a staging directory, so a
    /// failure leaves no half-written output and an old one untouched.
    ///
    /// # Errors
    /// `out` exists without `overwrite`; I/O failure; a map that cannot be read for plots.
    pub fn write(&self, out: &Path, overwrite: bool, map: Option<&crate::geo::Orthophoto>) -> Result<(), ReportError> {
        write_staged(out, overwrite, |staging| self.write_files(staging, map))
    }

    fn write_files(&self, dir: &Path, map: Option<&crate::geo::Orthophoto>) -> Result<(), ReportError> {
        let path = dir.join(RESULTS_FILE);
        let summary = self.summary();
        let mut text = serde_json::to_string(&ResultsFile { results: self, summary: &summary })
            .map_err(|e| ReportError::Malformed { path: path.clone(), reason: e.to_string() })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(io(&path))?;
        let path = dir.join(TABLE_FILE);
        std::fs::write(&path, table::markdown(std::slice::from_ref(&summary))).map_err(io(&path))?;
        let path = dir.join(SUMMARY_CSV);
        std::fs::write(&path, table::summary_csv(std::slice::from_ref(&summary))).map_err(io(&path))?;
        let path = dir.join(FLIGHTS_CSV);
        std::fs::write(&path, table::flights_csv(self)).map_err(io(&path))?;
        plot::route_error(self, &dir.join(ROUTE_ERROR_PLOT))?;
        if let Some(map) = map {
            use rayon::prelude::*;
            self.scenario.sets.par_iter().try_for_each(|set| {
                plot::tracks(self, map, &set.name, &dir.join(format!("tracks_{}.svg", set.name)))
            })?;
        }
        Ok(())
    }
}

/// Whether a flight came within 25 m and within 50 m of the end, as 1 or 0.
fn successes(flight: &FlightRecord) -> [f64; 2] {
    let closest = closest_approach_m(&flight.positions(), MapPoint::new(flight.end[0], flight.end[1]));
    [f64::from(u8::from(closest <= 25.0)), f64::from(u8::from(closest <= 50.0))]
}

fn summarise(
    name: &str,
    flights: &[FlightRecord],
    routes: &BTreeMap<i32, Polyline>,
    seed: u64,
    keep: &dyn Fn(&FlightRecord) -> bool,
) -> SetSummary {
    let chosen: Vec<&FlightRecord> = flights.iter().filter(|f| keep(f)).collect();
    let positions: Vec<Vec<MapPoint>> = chosen.iter().map(|f| f.positions()).collect();
    let empty = Polyline::new(vec![MapPoint::default()]);
    let tracks: Vec<FlightTrack> = chosen
        .iter()
        .zip(&positions)
        .map(|(f, p)| FlightTrack {
            positions: p,
            end: MapPoint::new(f.end[0], f.end[1]),
            ideal: routes.get(&f.route_id).unwrap_or(&empty),
            latencies_ms: &f.latencies_ms,
        })
        .collect();
    let storage =
        if chosen.is_empty() { 0.0 } else { chosen.iter().map(|f| f.storage_mb).sum::<f64>() / chosen.len() as f64 };
    let count = |test: fn(&Termination) -> bool| chosen.iter().filter(|f| test(&f.termination)).count();
    let outcomes: Vec<[f64; 2]> = chosen.iter().map(|f| successes(f)).collect();
    let by_route = intervals::by_route(chosen.iter().zip(&outcomes).map(|(f, o)| (f.route_id, o.as_slice())));
    let draws = intervals::resample(&by_route, 2, seed);
    let metrics = metrics::compute(&tracks, storage);
    let mut per_repeat: BTreeMap<u32, (f64, [f64; 2])> = BTreeMap::new();
    for (f, o) in chosen.iter().zip(&outcomes) {
        let entry = per_repeat.entry(f.repeat).or_default();
        entry.0 += 1.0;
        entry.1[0] += o[0];
        entry.1[1] += o[1];
    }
    let rates = |k: usize| per_repeat.values().map(|(n, s)| s[k] / n).collect::<Vec<f64>>();
    let repeats = match (Spread::of(&rates(0)), Spread::of(&rates(1))) {
        (Some(sr25), Some(sr50)) if per_repeat.len() > 1 => {
            Some(RepeatSpread { repeats: per_repeat.len(), sr25, sr50 })
        }
        _ => None,
    };
    SetSummary {
        set: name.to_string(),
        routes: by_route.len(),
        sr25_ci: intervals::rate_interval(&draws[0], by_route.len(), metrics.sr25),
        sr50_ci: intervals::rate_interval(&draws[1], by_route.len(), metrics.sr50),
        repeats,
        metrics,
        arrived: count(|t| matches!(t, Termination::Arrived)),
        step_limit: count(|t| matches!(t, Termination::StepLimit)),
        left_map: count(|t| matches!(t, Termination::LeftMap)),
        policy_failed: count(|t| matches!(t, Termination::PolicyFailed { .. })),
    }
}

/// Merges runs: shards of the same model, scenario and dataset become one run; different
/// models stay side by side (in the order first seen).
///
/// # Errors
/// Shards that flew different model files under one name, disagree on their shard count,
/// repeat a shard, or leave one out.
pub fn merge(runs: Vec<RunResults>) -> Result<Vec<RunResults>, ReportError> {
    let mut groups: Vec<Vec<RunResults>> = Vec::new();
    for run in runs {
        let same = |g: &Vec<RunResults>| {
            let first = &g[0];
            first.model == run.model
                && first.runtime == run.runtime
                && first.containment == run.containment
                && first.scenario == run.scenario
                && first.dataset.manifest_sha256 == run.dataset.manifest_sha256
                && first.dataset.flight_map_sha256 == run.dataset.flight_map_sha256
                && first.dataset.routes == run.dataset.routes
        };
        match groups.iter_mut().find(|g| same(g)) {
            Some(group) => group.push(run),
            None => groups.push(vec![run]),
        }
    }
    groups.into_iter().map(merge_group).collect()
}

fn merge_group(mut group: Vec<RunResults>) -> Result<RunResults, ReportError> {
    let first = &group[0];
    let fail = |reason: String| ReportError::Merge {
        model: first.model.clone(),
        scenario: first.scenario.name.clone(),
        reason,
    };
    if let Some(other) = group.iter().find(|r| r.model_files != first.model_files) {
        let names: std::collections::BTreeSet<&String> =
            first.model_files.keys().chain(other.model_files.keys()).collect();
        let differing: Vec<&str> = names
            .into_iter()
            .filter(|n| first.model_files.get(*n) != other.model_files.get(*n))
            .map(String::as_str)
            .collect();
        return Err(fail(format!(
            "shards {} and {} flew different bytes under this name ({} differ)",
            first.shard,
            other.shard,
            differing.join(", ")
        )));
    }
    let count = first.shard.count;
    if group.iter().any(|r| r.shard.count != count) {
        return Err(fail("the runs were sharded differently".into()));
    }
    let mut seen = vec![false; count as usize];
    for run in &group {
        let slot = &mut seen[run.shard.index as usize];
        if *slot {
            return Err(fail(format!("shard {} given twice", run.shard)));
        }
        *slot = true;
    }
    let missing: Vec<String> =
        seen.iter().enumerate().filter(|(_, s)| !**s).map(|(i, _)| format!("{i}/{count}")).collect();
    if !missing.is_empty() {
        return Err(fail(format!("missing shard(s) {}", missing.join(", "))));
    }
    if group.len() == 1 {
        return Ok(group.remove(0));
    }
    let mut merged = group.remove(0);
    for run in group {
        merged.flights.extend(run.flights);
        for route in run.routes {
            if !merged.routes.iter().any(|r| r.route_id == route.route_id) {
                merged.routes.push(route);
            }
        }
        merged.timing.wall_s = merged.timing.wall_s.max(run.timing.wall_s);
        merged.timing.steps.add(&run.timing.steps);
        merged.timing.resumed_flights += run.timing.resumed_flights;
        for (set, timing) in run.timing.per_set {
            merged.timing.per_set.entry(set).or_default().add(&timing);
        }
    }
    merged.flights.sort_by_key(|f| f.flight_id);
    merged.routes.sort_by_key(|r| r.route_id);
    merged.shard = Shard::WHOLE;
    Ok(merged)
}

/// The paired difference of one rate between two runs that flew the same flights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Difference {
    pub a: String,
    pub b: String,
    /// `w/o` (the ideal sets) or `w/` (the disturbed sets).
    pub set: String,
    /// `SR@25` or `SR@50`.
    pub rate: String,
    pub flights: usize,
    pub routes: usize,
    pub rate_a: f64,
    pub rate_b: f64,
    /// `rate_a - rate_b`.
    pub difference: f64,
    /// 95 % route-bootstrap interval of the difference.
    pub ci: Option<Interval>,
    pub p: f64,
    /// `p` adjusted over every difference of the report (Holm).
    pub p_holm: f64,
    pub significant: bool,
}

/// Every pair of runs of a report compared, and the pairs that could not be, with why.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Comparisons {
    pub differences: Vec<Difference>,
    pub not_compared: Vec<String>,
}

/// Compares every pair of runs (in the order given) on SR@25 and SR@50, ideal and disturbed,
/// paired by flight and resampling routes; then adjusts all p-values together (Holm).
pub fn compare_all(runs: &[RunResults]) -> Comparisons {
    let pairs: Vec<(usize, usize)> = (0..runs.len()).flat_map(|i| (i + 1..runs.len()).map(move |j| (i, j))).collect();
    compare_pairs(runs, &pairs)
}

/// The leaderboard's order of the runs: by SR@25 under disturbance, best first, ties in the
/// order given.
pub fn ranking(summaries: &[Summary]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..summaries.len()).collect();
    order.sort_by(|a, b| {
        summaries[*b].disturbed.metrics.sr25.total_cmp(&summaries[*a].disturbed.metrics.sr25).then(a.cmp(b))
    });
    order
}

/// The pairs a board compares, as (A, B) indices into the runs: each entry that is not a
/// baseline against the entry ranked just above it (A the one above), and against every
/// baseline (A the entry). That is about 2n rows for n entries, where every pair is n²/2.
pub fn board_pairs(order: &[usize], baseline: &[bool]) -> Vec<(usize, usize)> {
    let entries: Vec<usize> = order.iter().copied().filter(|&i| !baseline[i]).collect();
    let baselines: Vec<usize> = order.iter().copied().filter(|&i| baseline[i]).collect();
    let mut pairs: Vec<(usize, usize)> = entries.windows(2).map(|w| (w[0], w[1])).collect();
    for &entry in &entries {
        pairs.extend(baselines.iter().map(|&b| (entry, b)));
    }
    pairs
}

/// Compares the given pairs of runs, as [`compare_all`] does every pair; the p-values are
/// adjusted over these rows together.
pub fn compare_pairs(runs: &[RunResults], pairs: &[(usize, usize)]) -> Comparisons {
    let mut out = Comparisons::default();
    for &(i, j) in pairs {
        let (a, b) = (&runs[i], &runs[j]);
        match paired(a, b) {
            Ok(rows) => out.differences.extend(rows),
            Err(reason) => out.not_compared.push(format!("{} vs {}: {reason}", a.label(), b.label())),
        }
    }
    let p: Vec<f64> = out.differences.iter().map(|d| d.p).collect();
    for (d, adjusted) in out.differences.iter_mut().zip(intervals::holm(&p)) {
        d.p_holm = adjusted;
        d.significant = adjusted < intervals::ALPHA;
    }
    out
}

fn paired(a: &RunResults, b: &RunResults) -> Result<Vec<Difference>, String> {
    let mut scenario = b.scenario.clone();
    scenario.track = a.scenario.track;
    if a.scenario != scenario {
        return Err(format!(
            "different scenarios ({} and {}, or their seeds, sets or repeats)",
            a.scenario.name, b.scenario.name
        ));
    }
    if a.dataset.manifest_sha256 != b.dataset.manifest_sha256 {
        return Err("different datasets".into());
    }
    if a.dataset.routes != b.dataset.routes {
        return Err(format!(
            "different routes ({} and {} split)",
            a.dataset.routes.as_str(),
            b.dataset.routes.as_str()
        ));
    }
    let flights_b: BTreeMap<u32, &FlightRecord> = b.flights.iter().map(|f| (f.flight_id, f)).collect();
    if a.flights.len() != flights_b.len()
        || a.flights
            .iter()
            .any(|f| flights_b.get(&f.flight_id).is_none_or(|g| g.set != f.set || g.route_id != f.route_id))
    {
        return Err("not the same flights (a shard, or another run)".into());
    }
    let ideal: Vec<&str> = a.scenario.sets.iter().filter(|s| s.is_ideal()).map(|s| s.name.as_str()).collect();
    let mut rows = Vec::new();
    for (label, want_ideal) in [("w/o", true), ("w/", false)] {
        let pairs: Vec<(i32, [f64; 2], [f64; 2])> = a
            .flights
            .iter()
            .filter(|f| ideal.contains(&f.set.as_str()) == want_ideal)
            .map(|f| (f.route_id, successes(f), successes(flights_b[&f.flight_id])))
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let diffs: Vec<[f64; 2]> = pairs.iter().map(|(_, x, y)| [x[0] - y[0], x[1] - y[1]]).collect();
        let by_route = intervals::by_route(pairs.iter().zip(&diffs).map(|(p, d)| (p.0, d.as_slice())));
        let draws = intervals::resample(&by_route, 2, a.scenario.seed);
        let n = pairs.len() as f64;
        for (k, rate) in ["SR@25", "SR@50"].into_iter().enumerate() {
            let rate_a = pairs.iter().map(|p| p.1[k]).sum::<f64>() / n;
            let rate_b = pairs.iter().map(|p| p.2[k]).sum::<f64>() / n;
            rows.push(Difference {
                a: a.label(),
                b: b.label(),
                set: label.into(),
                rate: rate.into(),
                flights: pairs.len(),
                routes: by_route.len(),
                rate_a,
                rate_b,
                difference: rate_a - rate_b,
                ci: intervals::percentile_interval(&draws[k]),
                p: intervals::p_value(&draws[k]),
                p_holm: 1.0,
                significant: false,
            });
        }
    }
    Ok(rows)
}
