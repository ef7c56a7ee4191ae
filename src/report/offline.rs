//! Results of the offline localisation track (`bench --offline`): every test frame's answer,
//! and per set of frames (the clean ones, the augmented ones, each augmentation) the numbers
//! of the retrieval community: Recall@1 and Recall@5 at 25 and 50 m, the distance of the first
//! prediction, SDM@1 and SDM@5 (DenseUAV's, [`SDM_SCALE_M`]), and for heading answers the
//! error against the bearing to the route's end. Rates carry the same route bootstrap as the
//! closed-loop tables, over the unaugmented routes (a route and its copies move together).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use super::intervals::{by_route, percentile_interval, rate_interval, resample, Interval};
use super::ReportError;
use crate::adapter::sandbox::Containment;
use crate::adapter::Needs;
use crate::dataset::manifest::ToolInfo;
use crate::geo::MapPoint;
use crate::metrics::{heading_error_deg, hit_at, quantile, sdm_at, HIT_RADII_M, SDM_SCALE_M};
use crate::sim::offline::FrameScore;
use crate::sim::world::DatasetRef;
use crate::sim::Scenario;

/// Version of the offline results file layout (its `format`; closed-loop runs have theirs).
pub const OFFLINE_FORMAT: &str = "uavnav-offline-results/1";
pub const FRAMES_CSV: &str = "frames.csv";
pub const OFFLINE_PLOT: &str = "localisation_error.svg";
/// Top-1 errors above this are drawn at it.
const PLOT_CAP_M: f64 = 1000.0;

/// Wall time of an offline run (measured).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineTiming {
    pub wall_s: f64,
    pub threads: usize,
}

/// Everything an offline run produced; `timing` and the frames' `latency_ms` are measured, the
/// rest is a function of the dataset, the model and the scenario's seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineResults {
    pub format: String,
    pub tool: ToolInfo,
    pub model: String,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub model_files: BTreeMap<String, String>,
    pub needs: Needs,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runtime: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub containment: Option<Containment>,
    /// The scenario whose track, step, history length and seed the replay used (its trial sets
    /// are not flown).
    pub scenario: Scenario,
    pub dataset: DatasetRef,
    /// Positions asked of ranking models per frame.
    pub ranked: usize,
    /// The spacing of the views of a matching model's route gallery, metres (absent when the
    /// model takes no candidates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gallery_step_m: Option<f64>,
    pub frames: Vec<FrameScore>,
    pub timing: OfflineTiming,
}

/// A rate and its 95 % route-bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub value: f64,
    pub ci: Option<Interval>,
}

/// The offline numbers of one set of frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OfflineSet {
    pub set: String,
    pub frames: usize,
    /// Unaugmented routes among the frames (the bootstrap's unit).
    pub routes: usize,
    /// Frames the policy gave no answer for (misses in every rate).
    pub failed: usize,
    /// Position answers: `None` when the model answered none (a heading model).
    pub recall1_25: Option<Rate>,
    pub recall1_50: Option<Rate>,
    pub recall5_25: Option<Rate>,
    pub recall5_50: Option<Rate>,
    pub sdm1: Option<Rate>,
    pub sdm5: Option<Rate>,
    /// Distance of the first prediction, over the frames with one, metres.
    pub distance_mean_m: Option<f64>,
    pub distance_median_m: Option<f64>,
    /// Heading answers against the bearing to the route's end, degrees.
    pub headings: usize,
    pub heading_error_mean_deg: Option<f64>,
    pub heading_error_median_deg: Option<f64>,
    pub latency_median_ms: Option<f64>,
}

/// An offline run's sets: `clean` (unaugmented frames), `augmented` (all the others), then
/// each augmentation alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OfflineSummary {
    pub model: String,
    pub sets: Vec<OfflineSet>,
}

/// The results file: the run and its summary (recomputed on reading, never trusted).
#[derive(Serialize)]
struct OfflineFile<'a> {
    #[serde(flatten)]
    results: &'a OfflineResults,
    summary: &'a OfflineSummary,
}

fn point(p: [f64; 2]) -> MapPoint {
    MapPoint::new(p[0], p[1])
}

/// The per-frame quantities the rates average: four hits, two SDMs.
fn frame_values(frame: &FrameScore) -> [f64; 6] {
    let truth = point(frame.truth);
    let predictions: Vec<MapPoint> = frame.predictions.iter().copied().map(point).collect();
    let hit = |k, r| f64::from(u8::from(hit_at(&predictions, truth, k, r)));
    [
        hit(1, HIT_RADII_M[0]),
        hit(1, HIT_RADII_M[1]),
        hit(5, HIT_RADII_M[0]),
        hit(5, HIT_RADII_M[1]),
        sdm_at(&predictions, truth, 1),
        sdm_at(&predictions, truth, 5),
    ]
}

/// The numbers of `frames` (one set), intervals seeded by `seed`.
pub fn summarise_set(name: &str, frames: &[&FrameScore], seed: u64) -> OfflineSet {
    let values: Vec<[f64; 6]> = frames.iter().map(|f| frame_values(f)).collect();
    let routes = by_route(frames.iter().zip(&values).map(|(f, v)| (f.base_route_id, v.as_slice())));
    let draws = resample(&routes, 6, seed);
    let n = frames.len().max(1) as f64;
    let localised = frames.iter().any(|f| !f.predictions.is_empty());
    let rate = |q: usize, binary: bool| -> Option<Rate> {
        if !localised || frames.is_empty() {
            return None;
        }
        let value = values.iter().map(|v| v[q]).sum::<f64>() / n;
        let ci = if binary { rate_interval(&draws[q], routes.len(), value) } else { percentile_interval(&draws[q]) };
        Some(Rate { value, ci })
    };
    let distances: Vec<f64> =
        frames.iter().filter_map(|f| f.predictions.first().map(|p| point(*p).distance_to(point(f.truth)))).collect();
    let heading_errors: Vec<f64> =
        frames.iter().filter_map(|f| f.heading_deg.map(|h| heading_error_deg(h, f.target_heading_deg))).collect();
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let latencies: Vec<f64> = frames.iter().filter(|f| f.error.is_none()).map(|f| f.latency_ms).collect();
    OfflineSet {
        set: name.to_string(),
        frames: frames.len(),
        routes: routes.len(),
        failed: frames.iter().filter(|f| f.error.is_some()).count(),
        recall1_25: rate(0, true),
        recall1_50: rate(1, true),
        recall5_25: rate(2, true),
        recall5_50: rate(3, true),
        sdm1: rate(4, false),
        sdm5: rate(5, false),
        distance_mean_m: mean(&distances),
        distance_median_m: quantile(&distances, 0.5),
        headings: heading_errors.len(),
        heading_error_mean_deg: mean(&heading_errors),
        heading_error_median_deg: quantile(&heading_errors, 0.5),
        latency_median_ms: quantile(&latencies, 0.5),
    }
}

/// Whether `path` (a results file or folder) holds an offline run, by its `format`; a file that
/// cannot be read is not (the closed-loop reader then says what is wrong with it).
pub fn is_offline(path: &Path) -> bool {
    let file = if path.is_dir() { path.join(super::RESULTS_FILE) } else { path.to_path_buf() };
    #[derive(Deserialize)]
    struct Format {
        format: String,
    }
    std::fs::read_to_string(file)
        .ok()
        .and_then(|text| serde_json::from_str::<Format>(&text).ok())
        .is_some_and(|f| f.format == OFFLINE_FORMAT)
}

impl OfflineResults {
    /// The name a run goes by in tables and pages.
    pub fn label(&self) -> String {
        format!("{} (offline)", self.model)
    }

    /// The clean frames, the augmented ones, then each augmentation (in name order).
    pub fn summary(&self) -> OfflineSummary {
        let seed = self.scenario.seed;
        let clean: Vec<&FrameScore> = self.frames.iter().filter(|f| f.augmentation == "none").collect();
        let augmented: Vec<&FrameScore> = self.frames.iter().filter(|f| f.augmentation != "none").collect();
        let mut sets = vec![summarise_set("clean", &clean, seed)];
        if !augmented.is_empty() {
            sets.push(summarise_set("augmented", &augmented, seed));
            let mut tags: Vec<&str> = augmented.iter().map(|f| f.augmentation.as_str()).collect();
            tags.sort_unstable();
            tags.dedup();
            for tag in tags {
                let frames: Vec<&FrameScore> = augmented.iter().copied().filter(|f| f.augmentation == tag).collect();
                sets.push(summarise_set(tag, &frames, seed));
            }
        }
        OfflineSummary { model: self.label(), sets }
    }

    /// Reads an offline results file (or `results.json` in a results directory).
    ///
    /// # Errors
    /// A missing, unreadable or malformed file, or one of another format.
    pub fn read(path: &Path) -> Result<OfflineResults, ReportError> {
        let file = if path.is_dir() { path.join(super::RESULTS_FILE) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).map_err(|source| ReportError::Io { path: file.clone(), source })?;
        let malformed = |e: serde_json::Error| ReportError::Malformed { path: file.clone(), reason: e.to_string() };
        let mut value: serde_json::Value = serde_json::from_str(&text).map_err(malformed)?;
        if let Some(object) = value.as_object_mut() {
            object.remove("summary");
        }
        let results: OfflineResults = serde_json::from_value(value).map_err(malformed)?;
        if results.format != OFFLINE_FORMAT {
            return Err(ReportError::Malformed {
                path: file,
                reason: format!("format {:?}, expected {OFFLINE_FORMAT:?}", results.format),
            });
        }
        Ok(results)
    }

    /// Writes results.json, table.md, frames.csv and the error plot into `out`, through a
    /// staging folder renamed into place.
    ///
    /// # Errors
    /// `out` exists without `overwrite`, or writing fails.
    pub fn write(&self, out: &Path, overwrite: bool) -> Result<(), ReportError> {
        super::write_staged(out, overwrite, |staging| self.write_files(staging))
    }

    /// The files of [`OfflineResults::write`], into `dir` as it is.
    ///
    /// # Errors
    /// Writing or drawing fails.
    pub fn write_files(&self, dir: &Path) -> Result<(), ReportError> {
        let summary = self.summary();
        let path = dir.join(super::RESULTS_FILE);
        let mut text = serde_json::to_string(&OfflineFile { results: self, summary: &summary })
            .map_err(|e| ReportError::Malformed { path: path.clone(), reason: e.to_string() })?;
        text.push('\n');
        let write = |path: &Path, text: &str| {
            std::fs::write(path, text).map_err(|source| ReportError::Io { path: path.to_path_buf(), source })
        };
        write(&path, &text)?;
        write(&dir.join(super::TABLE_FILE), &markdown(std::slice::from_ref(&summary)))?;
        write(&dir.join(FRAMES_CSV), &frames_csv(self))?;
        let plot = dir.join(OFFLINE_PLOT);
        write(&plot, &error_svg(self).map_err(|reason| ReportError::Plot { path: plot.clone(), reason })?)
    }
}

fn rate_text(rate: Option<Rate>) -> String {
    match rate {
        Some(Rate { value, ci: Some(ci) }) => {
            format!("{:.1}% [{:.1}, {:.1}]", 100.0 * value, 100.0 * ci.lo, 100.0 * ci.hi)
        }
        Some(Rate { value, ci: None }) => format!("{:.1}%", 100.0 * value),
        None => "-".into(),
    }
}

fn score_text(rate: Option<Rate>) -> String {
    match rate {
        Some(Rate { value, ci: Some(ci) }) => format!("{value:.3} [{:.3}, {:.3}]", ci.lo, ci.hi),
        Some(Rate { value, ci: None }) => format!("{value:.3}"),
        None => "-".into(),
    }
}

fn number(value: Option<f64>, digits: usize) -> String {
    value.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// One row's cells after the model and set: frames, the four recalls, the distances, the two
/// SDMs, the heading error and the latency (the page shares them).
pub fn row_cells(set: &OfflineSet) -> Vec<String> {
    vec![
        format!("{}{}", set.frames, if set.failed > 0 { format!(" ({} failed)", set.failed) } else { String::new() }),
        rate_text(set.recall1_25),
        rate_text(set.recall1_50),
        rate_text(set.recall5_25),
        rate_text(set.recall5_50),
        number(set.distance_mean_m, 1),
        number(set.distance_median_m, 1),
        score_text(set.sdm1),
        score_text(set.sdm5),
        match (set.heading_error_mean_deg, set.heading_error_median_deg) {
            (Some(mean), Some(median)) => format!("{mean:.1} / {median:.1}"),
            _ => "-".into(),
        },
        number(set.latency_median_ms, 2),
    ]
}

pub const COLUMNS: [&str; 13] = [
    "Model",
    "Frames",
    "Set",
    "R@1 25 m",
    "R@1 50 m",
    "R@5 25 m",
    "R@5 50 m",
    "dist mean (m)",
    "dist median (m)",
    "SDM@1",
    "SDM@5",
    "heading error mean / median (deg)",
    "ms/frame",
];

/// The offline table: a row per run and set (clean and augmented; each augmentation in the
/// run's own table).
pub fn markdown(summaries: &[OfflineSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Offline localisation: every test frame scored where it was taken. R@K: one of the first K positions within \
         the radius. dist: the first position's distance. SDM@K as DenseUAV defines it, a result d metres off \
         weighing exp(-d / {SDM_SCALE_M:.2} m). Heading error: against the bearing from the frame to its route's end. \
         Brackets: 95 % interval, a bootstrap over the test routes.\n"
    );
    let header = ["Model", "Set", "Frames"].iter().chain(&COLUMNS[3..]).copied().collect::<Vec<_>>();
    let _ = writeln!(out, "| {} |", header.join(" | "));
    let _ = writeln!(out, "|{}", "---|".repeat(header.len()));
    let many = summaries.len() > 1;
    for summary in summaries {
        for set in &summary.sets {
            if many && !matches!(set.set.as_str(), "clean" | "augmented") {
                continue;
            }
            let cells = row_cells(set);
            let _ = writeln!(out, "| {} | {} | {} |", summary.model, set.set, cells.join(" | "));
        }
    }
    out
}

/// One row per frame.
pub fn frames_csv(results: &OfflineResults) -> String {
    let mut out = String::from(
        "frame_id,route_id,base_route_id,frame_index,augmentation,truth_x_m,truth_y_m,first_x_m,first_y_m,\
         first_distance_m,hit1_25,hit5_25,hit1_50,hit5_50,sdm5,heading_deg,target_heading_deg,heading_error_deg,latency_ms,error\n",
    );
    for f in &results.frames {
        let truth = point(f.truth);
        let v = frame_values(f);
        let first = f.predictions.first().map(|p| point(*p));
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
        let _ = writeln!(
            out,
            "{},{},{},{},{},{:.3},{:.3},{},{},{},{},{},{},{},{:.4},{},{:.3},{},{:.3},{}",
            f.frame_id,
            f.route_id,
            f.base_route_id,
            f.frame_index,
            f.augmentation,
            truth.x_m,
            truth.y_m,
            opt(first.map(|p| p.x_m)),
            opt(first.map(|p| p.y_m)),
            opt(first.map(|p| p.distance_to(truth))),
            v[0],
            v[2],
            v[1],
            v[3],
            v[5],
            opt(f.heading_deg),
            f.target_heading_deg,
            opt(f.heading_deg.map(|h| heading_error_deg(h, f.target_heading_deg))),
            f.latency_ms,
            f.error.as_deref().unwrap_or("").replace([',', '\n'], ";")
        );
    }
    out
}

/// Each frame's error along its route (the first position's distance, or the heading error
/// for a heading model), the clean frames and the augmented ones in two panels, as SVG.
///
/// # Errors
/// Drawing failure.
pub fn error_svg(results: &OfflineResults) -> Result<String, String> {
    let headings = results.frames.iter().all(|f| f.predictions.is_empty());
    let (y_max, y_desc) =
        if headings { (180.0, "heading error (deg)") } else { (PLOT_CAP_M, "first position off (m)") };
    let error = |f: &FrameScore| -> Option<f64> {
        if headings {
            f.heading_deg.map(|h| heading_error_deg(h, f.target_heading_deg))
        } else {
            f.predictions.first().map(|p| point(*p).distance_to(point(f.truth)).min(PLOT_CAP_M))
        }
    };
    let x_max = results.frames.iter().map(|f| f64::from(f.frame_index)).fold(1.0, f64::max);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (840, 300)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        for (panel, clean) in root.split_evenly((1, 2)).iter().zip([true, false]) {
            let frames: Vec<&FrameScore> =
                results.frames.iter().filter(|f| (f.augmentation == "none") == clean).collect();
            let scored = frames.iter().filter(|f| error(f).is_some()).count();
            let title = format!("{}: {} frames", if clean { "clean" } else { "augmented" }, scored);
            let mut chart = ChartBuilder::on(panel)
                .caption(title, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(0.0..x_max, 0.0..y_max)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("frame along the route")
                .y_desc(y_desc)
                .label_style(("sans-serif", 11))
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(|e| e.to_string())?;
            if !headings {
                chart
                    .draw_series(DashedLineSeries::new(
                        [(0.0, HIT_RADII_M[0]), (x_max, HIT_RADII_M[0])],
                        6,
                        4,
                        BLACK.mix(0.5).stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?;
            }
            let points = frames.iter().filter_map(|f| {
                error(f).map(|e| Circle::new((f64::from(f.frame_index), e), 2, RGBColor(40, 90, 200).mix(0.5).filled()))
            });
            chart.draw_series(points).map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(route: i32, augmentation: &str, truth: [f64; 2], predictions: Vec<[f64; 2]>) -> FrameScore {
        FrameScore {
            frame_id: 0,
            route_id: route,
            base_route_id: route,
            frame_index: 0,
            augmentation: augmentation.into(),
            truth,
            predictions,
            heading_deg: None,
            target_heading_deg: 0.0,
            error: None,
            latency_ms: 1.0,
        }
    }

    #[test]
    fn a_set_counts_hits_at_one_and_five_and_its_distances() {
        let frames = [
            frame(1, "none", [0.0, 0.0], vec![[10.0, 0.0]]),
            frame(1, "none", [0.0, 0.0], vec![[40.0, 0.0], [0.0, 20.0]]),
            frame(2, "none", [0.0, 0.0], vec![[300.0, 0.0], [200.0, 0.0], [100.0, 0.0], [60.0, 0.0], [45.0, 0.0]]),
            frame(2, "none", [0.0, 0.0], Vec::new()),
        ];
        let refs: Vec<&FrameScore> = frames.iter().collect();
        let set = summarise_set("clean", &refs, 1);
        assert_eq!((set.frames, set.routes), (4, 2));
        assert_eq!(set.recall1_25.unwrap().value, 0.25);
        assert_eq!(set.recall1_50.unwrap().value, 0.5);
        assert_eq!(set.recall5_25.unwrap().value, 0.5);
        assert_eq!(set.recall5_50.unwrap().value, 0.75);
        assert_eq!(set.distance_median_m, Some(40.0));
        assert!((set.distance_mean_m.unwrap() - 350.0 / 3.0).abs() < 1e-9);
        let ci = set.recall5_50.unwrap().ci.unwrap();
        assert!(ci.lo <= 0.75 && 0.75 <= ci.hi);
        assert!(set.heading_error_mean_deg.is_none());
    }

    #[test]
    fn a_heading_model_has_heading_errors_and_no_recall() {
        let mut f = frame(1, "none", [0.0, 0.0], Vec::new());
        f.heading_deg = Some(100.0);
        f.target_heading_deg = 80.0;
        let set = summarise_set("clean", &[&f], 1);
        assert!(set.recall1_25.is_none() && set.sdm5.is_none());
        assert_eq!(set.heading_error_mean_deg, Some(20.0));
    }
}
