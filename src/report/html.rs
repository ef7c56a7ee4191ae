//! The leaderboard page (`uavnav report --html OUT`): one static HTML file that reads offline
//! (no script or style from elsewhere), with the models ranked by SR@25 under disturbance,
//! every rate with its interval, the paired differences, and each run's per-set table and
//! plots (the SVGs beside it, in the run folders). A small inline script counts the images
//! that loaded into `body[data-images-loaded]`, so a headless browser can check the page.

use std::fmt::Write as _;

use super::intervals::{Interval, CONFIDENCE, RESAMPLES};
use super::offline::{OfflineResults, OfflineSummary};
use super::{Comparisons, RunResults, SetSummary, Summary, ROUTE_ERROR_PLOT};

/// Escapes text for HTML content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn rate(share: f64, ci: Option<Interval>) -> String {
    match ci {
        Some(ci) => {
            format!("{:.1}% <span class=\"ci\">[{:.1}, {:.1}]</span>", 100.0 * share, 100.0 * ci.lo, 100.0 * ci.hi)
        }
        None => format!("{:.1}%", 100.0 * share),
    }
}

fn metres(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| format!("{v:.1}"))
}

fn millis(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| if v < 0.1 { format!("{v:.4}") } else { format!("{v:.2}") })
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}\
th{background:#f0f0f0}td:first-child,th:first-child,td.name{text-align:left}.ci{color:#666;font-size:85%}\
.yes{font-weight:bold}img{max-width:100%;border:1px solid #ddd;margin:4px 0}\
.plots{display:flex;flex-wrap:wrap;gap:12px}.plots figure{margin:0;width:440px}figcaption{font-size:85%}";

const IMAGES_SCRIPT: &str = "window.addEventListener('load',function(){var i=Array.prototype.slice.call(document.images);\
document.body.setAttribute('data-images-loaded',i.filter(function(x){return x.complete&&x.naturalWidth>0}).length+'/'+i.length);});";

fn set_rows(out: &mut String, set: &SetSummary) {
    let m = &set.metrics;
    let _ = writeln!(
        out,
        "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
        escape(&set.set),
        m.flights,
        set.routes,
        rate(m.sr25, set.sr25_ci),
        rate(m.sr50, set.sr50_ci),
        metres(m.mepe_m),
        metres(m.mre_m),
        metres(m.mrd_m),
        millis(m.latency_median_ms),
        set.arrived,
        set.policy_failed
    );
}

/// The page. `plots[i]` is the folder (relative to the page) holding run `i`'s plots, and
/// whether it has the track plots (they need the map).
/// An offline run on the page: its results, summary and folder.
pub struct OfflineEntry<'a> {
    pub results: &'a OfflineResults,
    pub summary: &'a OfflineSummary,
    pub folder: String,
}

/// The offline track's table (clean and augmented rows of every run) and each run's sets.
fn offline_section(out: &mut String, offline: &[OfflineEntry]) {
    if offline.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "<h2 id=\"offline\">Offline localisation</h2>\n<p>Every test frame scored where it was taken \
         (<code>bench --offline</code>). R@K: one of the first K positions within the radius; dist: the first \
         position's distance; SDM@K as DenseUAV defines it, a result d m off weighing exp(-d / {:.2} m); heading \
         error against the bearing to the route's end. Brackets: {:.0} % interval, a bootstrap over the test \
         routes.</p>",
        crate::metrics::SDM_SCALE_M,
        100.0 * CONFIDENCE
    );
    let header: String = super::offline::COLUMNS.iter().map(|c| format!("<th>{}</th>", escape(c))).collect();
    let _ = writeln!(out, "<table id=\"offline-table\"><tr>{header}</tr>");
    for (i, entry) in offline.iter().enumerate() {
        for set in entry.summary.sets.iter().filter(|s| matches!(s.set.as_str(), "clean" | "augmented")) {
            let cells = super::offline::row_cells(set);
            let _ = writeln!(
                out,
                "<tr><td class=\"name\"><a href=\"#offline{i}\">{}</a></td><td>{}</td><td>{}</td>{}</tr>",
                escape(&entry.summary.model),
                escape(&cells[0]),
                escape(&set.set),
                cells[1..].iter().map(|c| format!("<td>{}</td>", escape(c))).collect::<String>()
            );
        }
    }
    out.push_str("</table>\n");
    for (i, entry) in offline.iter().enumerate() {
        let r = entry.results;
        let _ = writeln!(
            out,
            "<h3 id=\"offline{i}\">{}</h3>\n<p>{} frames of dataset <code>{}</code>; runtime {}; files in \
             <a href=\"{}/\">{}</a>.</p>",
            escape(&r.label()),
            r.frames.len(),
            escape(&r.dataset.path),
            escape(r.runtime.as_deref().unwrap_or("built in")),
            escape(&entry.folder),
            escape(&entry.folder)
        );
        let _ = writeln!(
            out,
            "<table><tr><th>Set</th>{header}</tr>",
            header = super::offline::COLUMNS[1..]
                .iter()
                .filter(|c| **c != "Set")
                .map(|c| format!("<th>{}</th>", escape(c)))
                .collect::<String>()
        );
        for set in &entry.summary.sets {
            let cells: String =
                super::offline::row_cells(set).iter().map(|c| format!("<td>{}</td>", escape(c))).collect();
            let _ = writeln!(out, "<tr><td>{}</td>{cells}</tr>", escape(&set.set));
        }
        let _ = writeln!(
            out,
            "</table>\n<div class=\"plots\"><figure style=\"width:100%\"><img src=\"{}/{}\" alt=\"localisation error of {}\">\
             <figcaption>Each frame's error along its route.</figcaption></figure></div>",
            escape(&entry.folder),
            super::offline::OFFLINE_PLOT,
            escape(&r.label())
        );
    }
}

/// What sets a board's page apart from a report's: its baselines, and the paired table that
/// compares each entry with its neighbour and the baselines only, every pair on a page of its own.
#[derive(Debug, Clone, Copy, Default)]
pub struct Board<'a> {
    /// Which runs are baselines (marked, and compared with every entry); empty: none.
    pub baselines: &'a [bool],
    /// The page of every pair's differences and its row count, when this page shows a board's
    /// pairs only ([`super::board_pairs`]).
    pub every_pair: Option<(&'a str, usize)>,
}

/// The paired-differences table (A - B per pair, set and rate) and the pairs not compared.
fn differences_table(out: &mut String, comparisons: &Comparisons) {
    out.push_str(
        "<p>A - B over the same flights, interval and p-value from the route bootstrap; p adjusted over all \
        rows (Holm); significant: adjusted p &lt; 0.05.</p>\n",
    );
    out.push_str(
        "<table id=\"differences\"><tr><th>A</th><th>B</th><th>Set</th><th>Rate</th><th>A</th><th>B</th>\
        <th>A - B</th><th>95% interval</th><th>p (Holm)</th><th>Significant</th></tr>\n",
    );
    for d in &comparisons.differences {
        let ci = d.ci.map_or("-".into(), |c| format!("[{:+.1}, {:+.1}]", 100.0 * c.lo, 100.0 * c.hi));
        let _ = writeln!(
            out,
            "<tr><td>{}</td><td class=\"name\">{}</td><td>{}</td><td>{}</td><td>{:.1}%</td><td>{:.1}%</td><td>{:+.1}</td>\
             <td>{ci}</td><td>{}</td><td class=\"{}\">{}</td></tr>",
            escape(&d.a),
            escape(&d.b),
            escape(&d.set),
            d.rate,
            100.0 * d.rate_a,
            100.0 * d.rate_b,
            100.0 * d.difference,
            escape(&super::table::p_text(d.p_holm)),
            if d.significant { "yes" } else { "no" },
            if d.significant { "yes" } else { "no" }
        );
    }
    out.push_str("</table>\n");
    for reason in &comparisons.not_compared {
        let _ = writeln!(out, "<p>Not compared: {}</p>", escape(reason));
    }
}

/// A page of its own for every pair's differences (a board's page shows only its neighbours'
/// and the baselines').
pub fn differences_page(comparisons: &Comparisons) -> String {
    let mut out = String::new();
    out.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n");
    out.push_str("<title>uavnav: every paired difference</title>\n");
    let _ = writeln!(out, "<style>{STYLE}</style></head><body>");
    out.push_str("<h1>Every paired difference</h1>\n<p><a href=\"index.html\">Back to the leaderboard</a></p>\n");
    differences_table(&mut out, comparisons);
    out.push_str("</body></html>\n");
    out
}

pub fn page(
    runs: &[RunResults],
    summaries: &[Summary],
    comparisons: &Comparisons,
    plots: &[(String, bool)],
    offline: &[OfflineEntry],
    board: Board<'_>,
) -> String {
    let mut out = String::new();
    out.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n");
    out.push_str("<title>uavnav leaderboard</title>\n");
    let _ = writeln!(out, "<style>{STYLE}</style></head><body>");
    out.push_str("<h1>uavnav leaderboard</h1>\n");
    let mut scenarios: Vec<String> = runs
        .iter()
        .map(|r| {
            format!(
                "scenario <b>{}</b> (seed {}, {} track), dataset <code>{}</code> (manifest {})",
                escape(&r.scenario.name),
                r.scenario.seed,
                r.scenario.track.name(),
                escape(&r.dataset.path),
                escape(&r.dataset.manifest_sha256[..r.dataset.manifest_sha256.len().min(12)])
            )
        })
        .collect();
    scenarios.dedup();
    for s in &scenarios {
        let _ = writeln!(out, "<p>{s}</p>");
    }
    let _ = writeln!(
        out,
        "<p>Ranked by SR@25 under disturbance (w/). Brackets: {:.0} % interval, a bootstrap over the routes flown \
         ({RESAMPLES} draws; for 0 or 100 %, the exact binomial bound over the routes). w/o = the ideal sets, \
         w/ = all disturbed sets. Written by uavnav {}.</p>",
        100.0 * CONFIDENCE,
        escape(&runs.first().map(|r| r.tool.version.clone()).unwrap_or_default())
    );
    let order = super::ranking(summaries);
    out.push_str(
        "<table id=\"leaderboard\"><tr><th>#</th><th>Model</th><th>SR@25 w/o</th><th>SR@25 w/</th><th>SR@50 w/o</th>\
        <th>SR@50 w/</th><th>MEPE w/o (m)</th><th>MEPE w/ (m)</th><th>MRE w/o (m)</th><th>MRE w/ (m)</th>\
        <th>MRD w/o (m)</th><th>MRD w/ (m)</th><th>ms/step</th><th>Storage (MB)</th></tr>\n",
    );
    let mut rank = 0;
    for &i in &order {
        let s = &summaries[i];
        let cells: String = super::table::table1_cells(s, &rate).iter().map(|c| format!("<td>{c}</td>")).collect();
        let baseline = board.baselines.get(i).copied().unwrap_or(false);
        let place = if baseline {
            "-".to_string()
        } else {
            rank += 1;
            rank.to_string()
        };
        let _ = writeln!(
            out,
            "<tr{}><td>{place}</td><td class=\"name\"><a href=\"#run{i}\">{}</a>{}</td>{cells}</tr>",
            if baseline { " class=\"baseline\"" } else { "" },
            escape(&s.model),
            if baseline { " (baseline)" } else { "" }
        );
    }
    out.push_str("</table>\n");

    if let Some((file, rows)) = board.every_pair {
        let _ = writeln!(
            out,
            "<h2>Paired differences</h2>\n<p>Each entry against the one ranked just above it and against every \
             baseline; every pair ({rows} rows) is on <a href=\"{}\">a page of its own</a>.</p>",
            escape(file)
        );
        differences_table(&mut out, comparisons);
    } else if !comparisons.differences.is_empty() || !comparisons.not_compared.is_empty() {
        out.push_str("<h2>Paired differences</h2>\n");
        differences_table(&mut out, comparisons);
    }

    for (i, (run, summary)) in runs.iter().zip(summaries).enumerate() {
        let (folder, tracks) = plots.get(i).map_or((".", false), |(f, t)| (f.as_str(), *t));
        let _ = writeln!(out, "<h2 id=\"run{i}\">{}</h2>", escape(&run.label()));
        let _ = writeln!(
            out,
            "<p>{} flights over {} {} routes; runtime {}; files in <a href=\"{}/\">{}</a>.</p>",
            run.flights.len(),
            run.routes.len(),
            run.dataset.routes.as_str(),
            escape(run.runtime.as_deref().unwrap_or("built in")),
            escape(folder),
            escape(folder)
        );
        out.push_str(
            "<table><tr><th>Set</th><th>Flights</th><th>Routes</th><th>SR@25</th><th>SR@50</th><th>MEPE (m)</th>\
            <th>MRE (m)</th><th>MRD (m)</th><th>ms median</th><th>Arrived</th><th>Policy failed</th></tr>\n",
        );
        for set in std::iter::once(&summary.ideal).chain(std::iter::once(&summary.disturbed)).chain(&summary.sets) {
            set_rows(&mut out, set);
        }
        out.push_str("</table>\n<div class=\"plots\">\n");
        let _ = writeln!(
            out,
            "<figure style=\"width:100%\"><img src=\"{}/{ROUTE_ERROR_PLOT}\" alt=\"distance from the route, {}\">\
             <figcaption>Distance from the ideal route along it, per set.</figcaption></figure>",
            escape(folder),
            escape(&run.label())
        );
        for set in &run.scenario.sets {
            let file = format!("{folder}/tracks_{}.svg", set.name);
            if tracks {
                let _ = writeln!(
                    out,
                    "<figure><img src=\"{}\" alt=\"tracks of {} in {}\" loading=\"eager\"><figcaption>{}: the flown \
                     tracks over the map.</figcaption></figure>",
                    escape(&file),
                    escape(&run.label()),
                    escape(&set.name),
                    escape(&set.name)
                );
            }
        }
        out.push_str("</div>\n");
    }
    offline_section(&mut out, offline);
    let _ = writeln!(out, "<script>{IMAGES_SCRIPT}</script>\n</body></html>");
    out
}
