//! The server's pages: plain HTML made on the server, every value escaped.

use super::config::{Config, Phase};
use super::store::Submission;
use super::worker::Scores;
use uavnav::report::html::escape;

/// Seconds since 1970 as `YYYY-MM-DD HH:MM UTC`.
pub fn utc(seconds: i64) -> String {
    let days = seconds.div_euclid(86_400);
    let rest = seconds.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02} UTC", rest / 3600, rest % 3600 / 60)
}

fn page(title: &str, body: &str) -> String {
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n\
         <style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}table{{border-collapse:collapse}}\
         td,th{{border:1px solid #ccc;padding:.2em .6em;text-align:left}}</style></head>\n<body>\n{body}\n</body></html>\n",
        escape(title)
    )
}

pub fn index(config: &Config) -> String {
    let mut body = String::from("<h1>Challenge</h1>\n<h2>Phases</h2>\n<ul>\n");
    for phase in &config.phases {
        body.push_str(&format!(
            "<li><a href=\"/leaderboard/{0}\">{0}</a>{1}</li>\n",
            escape(&phase.name),
            if phase.hidden { " (hidden test phase)" } else { "" }
        ));
    }
    body.push_str(if config.process_archives {
        "</ul>\n<h2>Submit an ONNX model or a process: archive</h2>\n<p>An archive is a .tar.gz with a policy.toml \
         (command = \"python3 policy.py\") beside its program; it runs in a sandbox.</p>\n"
    } else {
        "</ul>\n<h2>Submit an ONNX model</h2>\n"
    });
    body.push_str(
        "<form id=\"submit\" method=\"post\" action=\"/api/submissions\" enctype=\"multipart/form-data\">\n\
         <p><label>Team token <input name=\"token\" type=\"password\" required></label></p>\n<p><label>Phase <select name=\"phase\">",
    );
    for phase in &config.phases {
        body.push_str(&format!("<option>{}</option>", escape(&phase.name)));
    }
    body.push_str("</select></label></p>\n<p><label>Model <input name=\"file\" type=\"file\" accept=\"");
    body.push_str(if config.process_archives { ".onnx,.tar.gz,.tgz" } else { ".onnx" });
    body.push_str("\" required></label></p>\n<p><button type=\"submit\">Submit</button></p>\n</form>\n");
    page("Challenge", &body)
}

fn percent(rate: f64) -> String {
    format!("{:.1} %", 100.0 * rate)
}

fn rate_cell(rate: &super::worker::Rate) -> String {
    match (rate.lo, rate.hi) {
        (Some(lo), Some(hi)) => format!("{} [{:.1}, {:.1}]", percent(rate.sr25), 100.0 * lo, 100.0 * hi),
        _ => percent(rate.sr25),
    }
}

pub fn status(view: &serde_json::Value) -> String {
    let field =
        |k: &str| view.get(k).map_or(String::new(), |v| v.as_str().map_or_else(|| v.to_string(), str::to_string));
    let mut body = format!(
        "<h1>Submission {}</h1>\n<table>\n<tr><th>team</th><td>{}</td></tr>\n<tr><th>phase</th><td>{}</td></tr>\n\
         <tr><th>file</th><td>{} ({} bytes, sha256 {})</td></tr>\n<tr><th>family</th><td>{}</td></tr>\n\
         <tr><th>status</th><td id=\"status\">{}</td></tr>\n",
        escape(&field("id")),
        escape(&field("team")),
        escape(&field("phase")),
        escape(&field("file_name")),
        escape(&field("bytes")),
        escape(&field("sha256")),
        escape(&field("family")),
        escape(&field("status")),
    );
    if let Some(p) = view.get("progress") {
        body.push_str(&format!(
            "<tr><th>progress</th><td>{} of {} flights</td></tr>\n",
            p["flights_done"], p["flights"]
        ));
    }
    if let Some(reason) = view.get("reason").and_then(|r| r.as_str()) {
        body.push_str(&format!("<tr><th>reason</th><td>{}</td></tr>\n", escape(reason)));
    }
    if view.get("scores_hidden").is_some() {
        body.push_str("<tr><th>SR@25</th><td>hidden until the host opens the phase's scores</td></tr>\n");
    } else if let (Some(i), Some(d)) = (view["sr25_ideal"].as_f64(), view["sr25_disturbed"].as_f64()) {
        body.push_str(&format!("<tr><th>SR@25 w/o, w/</th><td>{}, {}</td></tr>\n", percent(i), percent(d)));
    }
    body.push_str(&format!(
        "</table>\n<p><a href=\"/api/submissions/{0}/log\">The run's log</a> · <a href=\"/api/submissions/{0}/results\">its \
         results</a> (open phases; a hidden one's rates only, once its scores are open) · <a href=\"/\">Back</a></p>\n",
        escape(&field("id"))
    ));
    page("Submission", &body)
}

pub fn board(
    phase: &Phase,
    entries: &[(Submission, Scores)],
    baselines: &[(super::config::Baseline, Scores)],
    report: bool,
) -> String {
    let mut body = format!("<h1>Leaderboard: {}</h1>\n", escape(&phase.name));
    if !phase.scores_open {
        body.push_str(&format!(
            "<p>Scores are hidden until the host opens them. {} team(s) have a scored submission.</p>\n",
            entries.len()
        ));
        return page("Leaderboard", &body);
    }
    if entries.is_empty() {
        body.push_str("<p>No scored submission yet.</p>\n");
    }
    if !entries.is_empty() || !baselines.is_empty() {
        body.push_str(
            "<p>Each team's best submission, ranked by SR@25 with disturbances, then without; in brackets the \
             95 % interval over test routes. Baselines are the host's, unranked.</p>\n<table id=\"board\">\n<tr><th>rank</th><th>team</th><th>submission</th>\
             <th>SR@25 w/o</th><th>SR@25 w/</th></tr>\n",
        );
        for (i, (s, scores)) in entries.iter().enumerate() {
            body.push_str(&format!(
                "<tr><td>{}</td><td>{}</td><td>#{}</td><td>{}</td><td>{}</td></tr>\n",
                i + 1,
                escape(&s.team),
                s.id,
                rate_cell(&scores.ideal),
                rate_cell(&scores.disturbed)
            ));
        }
        for (baseline, scores) in baselines {
            body.push_str(&format!(
                "<tr class=\"baseline\"><td>-</td><td>baseline {}</td><td></td><td>{}</td><td>{}</td></tr>\n",
                escape(&baseline.name),
                rate_cell(&scores.ideal),
                rate_cell(&scores.disturbed)
            ));
        }
        body.push_str("</table>\n");
    }
    if report {
        body.push_str(&format!(
            "<p><a href=\"/leaderboard/{}/report/index.html\">The full report</a>: every metric, per set, with plots.</p>\n",
            escape(&phase.name)
        ));
    } else if phase.hidden {
        body.push_str("<p>A hidden phase shows its rates only.</p>\n");
    }
    page("Leaderboard", &body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_print_as_utc_dates() {
        assert_eq!(utc(0), "1970-01-01 00:00 UTC");
        assert_eq!(utc(951_782_400), "2000-02-29 00:00 UTC");
        assert_eq!(utc(1_798_070_400 + 3_661), "2026-12-24 01:01 UTC");
    }

    #[test]
    fn a_team_name_is_escaped_on_the_board() {
        let phase = Phase {
            name: "dev".into(),
            scenario: "quick".into(),
            hidden: false,
            scores_open: true,
            per_day: None,
            total: None,
            flights: 4,
        };
        let rate = super::super::worker::Rate { flights: 4, sr25: 0.5, lo: Some(0.25), hi: Some(0.75) };
        let scores = Scores { ideal: rate.clone(), disturbed: rate };
        let submission = Submission {
            id: 7,
            team_id: 1,
            team: "<script>alert(1)</script>".into(),
            phase: "dev".into(),
            sha256: String::new(),
            file_name: "m.onnx".into(),
            bytes: 1,
            family: "angle".into(),
            status: super::super::store::Status::Scored,
            reason: None,
            created_s: 0,
            started_s: None,
            finished_s: None,
            attempts: 1,
            sr25_ideal: Some(0.5),
            sr25_disturbed: Some(0.5),
            scores: None,
        };
        let page = board(&phase, &[(submission, scores)], &[], false);
        assert!(page.contains("&lt;script&gt;alert(1)&lt;/script&gt;") && !page.contains("<script>"), "{page}");
        assert!(page.contains("50.0 % [25.0, 75.0]"), "{page}");
    }
}
