//! Tables: Markdown in the paper's Table 1 layout (ideal "w/o" and disturbed "w/" columns)
//! plus a row per trial set, and the same figures as CSV.

use std::fmt::Write as _;

use super::{RunResults, SetSummary, Summary};
use crate::metrics::{closest_approach_m, route_adherence, Termination, CORRIDOR_M};

fn percent(share: f64) -> String {
    format!("{:.1}%", 100.0 * share)
}

fn metres(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| format!("{v:.1}"))
}

fn millis(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| if v < 0.1 { format!("{v:.4}") } else { format!("{v:.2}") })
}

/// The Markdown tables of one or more models.
pub fn markdown(summaries: &[Summary]) -> String {
    let mut out = String::new();
    out.push_str(
        "| Model | SR@25 w/o | SR@25 w/ | SR@50 w/o | SR@50 w/ | MEPE w/o (m) | MEPE w/ (m) | MRE w/o (m) | MRE w/ (m) \
         | MRD w/o (m) | MRD w/ (m) | ms/step | Storage (MB) |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for s in summaries {
        let (a, b) = (&s.ideal.metrics, &s.disturbed.metrics);
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.2} |",
            s.model,
            percent(a.sr25),
            percent(b.sr25),
            percent(a.sr50),
            percent(b.sr50),
            metres(a.mepe_m),
            metres(b.mepe_m),
            metres(a.mre_m),
            metres(b.mre_m),
            metres(a.mrd_m),
            metres(b.mrd_m),
            millis(a.latency_median_ms.or(b.latency_median_ms)),
            a.storage_mb.max(b.storage_mb),
        );
    }
    out.push('\n');
    out.push_str(
        "| Model | Set | Flights | SR@25 | SR@50 | MEPE (m) | MRE (m) | MRD (m) | ms median | ms p95 \
         | Arrived | Step limit | Left map | Policy failed |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for s in summaries {
        for set in &s.sets {
            out.push_str(&set_row(&s.model, set));
        }
    }
    out
}

fn set_row(model: &str, set: &SetSummary) -> String {
    let m = &set.metrics;
    format!(
        "| {model} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
        set.set,
        m.flights,
        percent(m.sr25),
        percent(m.sr50),
        metres(m.mepe_m),
        metres(m.mre_m),
        metres(m.mrd_m),
        millis(m.latency_median_ms),
        millis(m.latency_p95_ms),
        set.arrived,
        set.step_limit,
        set.left_map,
        set.policy_failed
    )
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

fn opt(value: Option<f64>) -> String {
    value.map_or(String::new(), |v| format!("{v:.6}"))
}

/// One CSV row per model and set, plus the pooled `w/o` and `w/` rows.
pub fn summary_csv(summaries: &[Summary]) -> String {
    let mut out = String::from(
        "model,set,flights,sr25,sr50,mepe_m,mre_m,mrd_m,latency_median_ms,latency_p95_ms,storage_mb,\
         arrived,step_limit,left_map,policy_failed\n",
    );
    for s in summaries {
        for set in std::iter::once(&s.ideal).chain(std::iter::once(&s.disturbed)).chain(&s.sets) {
            let m = &set.metrics;
            let _ = writeln!(
                out,
                "{},{},{},{:.6},{:.6},{},{},{},{},{},{:.6},{},{},{},{}",
                csv_field(&s.model),
                csv_field(&set.set),
                m.flights,
                m.sr25,
                m.sr50,
                opt(m.mepe_m),
                opt(m.mre_m),
                opt(m.mrd_m),
                opt(m.latency_median_ms),
                opt(m.latency_p95_ms),
                m.storage_mb,
                set.arrived,
                set.step_limit,
                set.left_map,
                set.policy_failed
            );
        }
    }
    out
}

/// One CSV row per flight.
pub fn flights_csv(results: &RunResults) -> String {
    let routes = results.polylines();
    let mut out = String::from(
        "flight_id,set,trial,route_id,effect,termination,reason,steps,closest_m,mre_m,mrd_m,latency_median_ms\n",
    );
    for f in &results.flights {
        let positions = f.positions();
        let end = crate::geo::MapPoint::new(f.end[0], f.end[1]);
        let closest = closest_approach_m(&positions, end);
        let adherence = routes.get(&f.route_id).and_then(|r| route_adherence(&positions, r, CORRIDOR_M));
        let (kind, reason) = match &f.termination {
            Termination::Arrived => ("arrived", ""),
            Termination::StepLimit => ("step_limit", ""),
            Termination::LeftMap => ("left_map", ""),
            Termination::PolicyFailed { reason } => ("policy_failed", reason.as_str()),
        };
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            f.flight_id,
            csv_field(&f.set),
            f.trial,
            f.route_id,
            f.effect.as_deref().unwrap_or(""),
            kind,
            csv_field(reason),
            f.steps,
            if closest.is_finite() { format!("{closest:.3}") } else { String::new() },
            opt(adherence.map(|a| a.0)),
            opt(adherence.map(|a| a.1)),
            opt(crate::metrics::quantile(&f.latencies_ms, 0.5)),
        );
    }
    out
}
