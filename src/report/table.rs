//! Tables: Markdown in the paper's Table 1 layout (ideal "w/o" and disturbed "w/" columns)
//! plus a row per trial set, and the same figures as CSV.

use std::fmt::Write as _;

use super::intervals::{Interval, ALPHA, CONFIDENCE, RESAMPLES};
use super::{Comparisons, RunResults, SetSummary, Summary};
use crate::metrics::{closest_approach_m, route_adherence, Metrics, Termination, CORRIDOR_M};

fn percent(share: f64) -> String {
    format!("{:.1}%", 100.0 * share)
}

/// A rate with its interval: `11.0% [5.0, 18.0]`.
fn rate(share: f64, ci: Option<Interval>) -> String {
    match ci {
        Some(ci) => format!("{:.1}% [{:.1}, {:.1}]", 100.0 * share, 100.0 * ci.lo, 100.0 * ci.hi),
        None => percent(share),
    }
}

fn metres(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| format!("{v:.1}"))
}

fn millis(value: Option<f64>) -> String {
    value.map_or("-".into(), |v| if v < 0.1 { format!("{v:.4}") } else { format!("{v:.2}") })
}

/// The cells of a model's Table 1 row after its name (SR@25, SR@50, MEPE, MRE, MRD w/o and
/// w/, ms/step, storage), each rate written by `rate` with its interval.
pub(crate) fn table1_cells(s: &Summary, rate: &dyn Fn(f64, Option<Interval>) -> String) -> Vec<String> {
    let (a, b) = (&s.ideal.metrics, &s.disturbed.metrics);
    // A scenario without an ideal set (`hard`), or without disturbed ones, has no rate there.
    let rate_of = |m: &Metrics, share: f64, ci: Option<Interval>| {
        if m.flights == 0 {
            "-".to_string()
        } else {
            rate(share, ci)
        }
    };
    vec![
        rate_of(a, a.sr25, s.ideal.sr25_ci),
        rate_of(b, b.sr25, s.disturbed.sr25_ci),
        rate_of(a, a.sr50, s.ideal.sr50_ci),
        rate_of(b, b.sr50, s.disturbed.sr50_ci),
        metres(a.mepe_m),
        metres(b.mepe_m),
        metres(a.mre_m),
        metres(b.mre_m),
        metres(a.mrd_m),
        metres(b.mrd_m),
        millis(a.latency_median_ms.or(b.latency_median_ms)),
        format!("{:.2}", a.storage_mb.max(b.storage_mb)),
    ]
}

/// What the brackets of the tables are.
pub fn interval_note() -> String {
    format!(
        "Rates in brackets: {:.0} % interval, bootstrap over the routes flown ({RESAMPLES} draws, seeded by the scenario; \
         for a rate of 0 or 100 %, the exact binomial bound over the routes).\n",
        100.0 * CONFIDENCE
    )
}

/// The Markdown tables of one or more models.
pub fn markdown(summaries: &[Summary]) -> String {
    let mut out = interval_note();
    out.push('\n');
    out.push_str(
        "| Model | SR@25 w/o | SR@25 w/ | SR@50 w/o | SR@50 w/ | MEPE w/o (m) | MEPE w/ (m) | MRE w/o (m) | MRE w/ (m) \
         | MRD w/o (m) | MRD w/ (m) | ms/step | Storage (MB) |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for s in summaries {
        let _ = writeln!(out, "| {} | {} |", s.model, table1_cells(s, &rate).join(" | "));
    }
    out.push('\n');
    out.push_str(
        "| Model | Set | Flights | Routes | SR@25 | SR@50 | MEPE (m) | MRE (m) | MRD (m) | ms median | ms p95 \
         | Arrived | Step limit | Left map | Policy failed |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for s in summaries {
        for set in &s.sets {
            out.push_str(&set_row(&s.model, set));
        }
    }
    let repeated: Vec<(&str, &SetSummary)> = summaries
        .iter()
        .flat_map(|s| {
            std::iter::once(&s.ideal)
                .chain(std::iter::once(&s.disturbed))
                .chain(&s.sets)
                .map(|set| (s.model.as_str(), set))
        })
        .filter(|(_, set)| set.repeats.is_some())
        .collect();
    if !repeated.is_empty() {
        out.push_str("\nSpread over repeats (the same flights, a different policy seed each time):\n\n");
        out.push_str("| Model | Set | Repeats | SR@25 min-max | SR@25 sd | SR@50 min-max | SR@50 sd |\n");
        out.push_str("|---|---|---|---|---|---|---|\n");
        for (model, set) in repeated {
            if let Some(r) = &set.repeats {
                let _ = writeln!(
                    out,
                    "| {model} | {} | {} | {:.1}-{:.1}% | {:.1} | {:.1}-{:.1}% | {:.1} |",
                    set.set,
                    r.repeats,
                    100.0 * r.sr25.min,
                    100.0 * r.sr25.max,
                    100.0 * r.sr25.sd,
                    100.0 * r.sr50.min,
                    100.0 * r.sr50.max,
                    100.0 * r.sr50.sd
                );
            }
        }
    }
    out
}

/// The paired differences of a report in Markdown: one row per pair, set and rate.
pub fn comparisons_markdown(comparisons: &Comparisons) -> String {
    let mut out = String::new();
    if comparisons.differences.is_empty() && comparisons.not_compared.is_empty() {
        return out;
    }
    let _ = writeln!(
        out,
        "Paired differences (A - B, the same flights; {:.0} % interval and p-value from a bootstrap over \
         routes; Holm-adjusted over the {} comparisons below; significant: adjusted p < {ALPHA}):",
        100.0 * CONFIDENCE,
        comparisons.differences.len()
    );
    out.push('\n');
    if !comparisons.differences.is_empty() {
        out.push_str("| A | B | Set | Rate | A | B | A - B | 95% interval | p | p (Holm) | Significant |\n");
        out.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
        for d in &comparisons.differences {
            let ci = d.ci.map_or("-".into(), |c| format!("[{:+.1}, {:+.1}]", 100.0 * c.lo, 100.0 * c.hi));
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} | {:+.1} | {ci} | {} | {} | {} |",
                d.a,
                d.b,
                d.set,
                d.rate,
                percent(d.rate_a),
                percent(d.rate_b),
                100.0 * d.difference,
                p_text(d.p),
                p_text(d.p_holm),
                if d.significant { "yes" } else { "no" }
            );
        }
    }
    for reason in &comparisons.not_compared {
        let _ = writeln!(out, "- not compared: {reason}");
    }
    out
}

/// A bootstrap p-value: below the resolution of the draws it is `< 1/RESAMPLES`.
pub(crate) fn p_text(p: f64) -> String {
    let floor = 1.0 / RESAMPLES as f64;
    if p < floor {
        format!("< {floor}")
    } else {
        format!("{p:.4}")
    }
}

/// The paired differences as CSV.
pub fn comparisons_csv(comparisons: &Comparisons) -> String {
    let mut out =
        String::from("a,b,set,rate,flights,routes,rate_a,rate_b,difference,ci_lo,ci_hi,p,p_holm,significant\n");
    for d in &comparisons.differences {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{:.6},{:.6},{:.6},{},{},{:.6},{:.6},{}",
            csv_field(&d.a),
            csv_field(&d.b),
            csv_field(&d.set),
            d.rate,
            d.flights,
            d.routes,
            d.rate_a,
            d.rate_b,
            d.difference,
            opt(d.ci.map(|c| c.lo)),
            opt(d.ci.map(|c| c.hi)),
            d.p,
            d.p_holm,
            d.significant
        );
    }
    out
}

fn set_row(model: &str, set: &SetSummary) -> String {
    let m = &set.metrics;
    format!(
        "| {model} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
        set.set,
        m.flights,
        set.routes,
        rate(m.sr25, set.sr25_ci),
        rate(m.sr50, set.sr50_ci),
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
         arrived,step_limit,left_map,policy_failed,routes,sr25_lo,sr25_hi,sr50_lo,sr50_hi,\
         repeats,sr25_repeat_sd,sr50_repeat_sd\n",
    );
    for s in summaries {
        for set in std::iter::once(&s.ideal).chain(std::iter::once(&s.disturbed)).chain(&s.sets) {
            let m = &set.metrics;
            let _ = writeln!(
                out,
                "{},{},{},{:.6},{:.6},{},{},{},{},{},{:.6},{},{},{},{},{},{},{},{},{},{},{},{}",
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
                set.policy_failed,
                set.routes,
                opt(set.sr25_ci.map(|c| c.lo)),
                opt(set.sr25_ci.map(|c| c.hi)),
                opt(set.sr50_ci.map(|c| c.lo)),
                opt(set.sr50_ci.map(|c| c.hi)),
                set.repeats.as_ref().map_or(1, |r| r.repeats),
                opt(set.repeats.as_ref().map(|r| r.sr25.sd)),
                opt(set.repeats.as_ref().map(|r| r.sr50.sd)),
            );
        }
    }
    out
}

/// One CSV row per flight.
pub fn flights_csv(results: &RunResults) -> String {
    let routes = results.polylines();
    let mut out = String::from(
        "flight_id,set,trial,route_id,effect,termination,reason,steps,closest_m,mre_m,mrd_m,latency_median_ms,repeat\n",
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
            "{},{},{},{},{},{},{},{},{},{},{},{},{}",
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
            f.repeat,
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(name: &str, flights: usize, sr25: f64) -> SetSummary {
        let mut metrics = crate::metrics::compute(&[], 0.0);
        metrics.flights = flights;
        metrics.sr25 = sr25;
        metrics.sr50 = sr25;
        let ci = (flights > 0).then_some(Interval { lo: sr25 - 0.1, hi: sr25 + 0.1 });
        SetSummary {
            set: name.into(),
            metrics,
            routes: flights,
            sr25_ci: ci,
            sr50_ci: ci,
            repeats: None,
            arrived: 0,
            step_limit: 0,
            left_map: 0,
            policy_failed: 0,
        }
    }

    #[test]
    fn a_scenario_without_an_ideal_set_has_no_rate_under_w_o() {
        let s =
            Summary { model: "m".into(), ideal: set("w/o", 0, 0.0), disturbed: set("w/", 40, 0.5), sets: Vec::new() };
        let cells = table1_cells(&s, &rate);
        assert_eq!(&cells[..4], ["-", "50.0% [40.0, 60.0]", "-", "50.0% [40.0, 60.0]"]);
    }
}
