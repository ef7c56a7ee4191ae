//! `uavnav serve` and `uavnav submit` over loopback: a submission scored as the CLI scores it,
//! the API's refusals (each storing nothing), quotas, a hidden phase, a server killed with
//! `kill -9` mid-run, databases that must be refused, many clients at once, and a submission
//! made through the page's form in headless Chromium.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use tempfile::{tempdir, TempDir};

use crate::bench::{bench, ok, results, uavnav};
use crate::browser::Page;
use crate::{build_tiny, fixture};

fn angle_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/onnx/angle_tiny.onnx")
}

/// A challenge over the tiny dataset: an open `dev` phase and a hidden `test` one.
struct Challenge {
    dir: TempDir,
    config: PathBuf,
    port: u16,
    server: Option<Child>,
    /// Set in the server's environment.
    env: Vec<(String, PathBuf)>,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Challenge {
    fn new(per_day: u32, workers: usize) -> Challenge {
        Challenge::with_options(per_day, workers, &[], false)
    }

    fn with_options(per_day: u32, workers: usize, baselines: &[&str], process_archives: bool) -> Challenge {
        let dir = tempdir().unwrap();
        let (dataset, _) = build_tiny(dir.path(), "tiny");
        let port = free_port();
        let config = dir.path().join("challenge.toml");
        let scenario = fixture("tiny_scenario.toml");
        std::fs::write(
            &config,
            format!(
                "dataset = {dataset:?}\nstate = \"state\"\naddress = \"127.0.0.1:{port}\"\nworkers = {workers}\n\
                 max_upload_mb = 1\nbaselines = {baselines:?}\nprocess_archives = {process_archives}\n\n[[phases]]\nname = \"dev\"\nscenario = {scenario:?}\nper_day = {per_day}\n\n\
                 [[phases]]\nname = \"test\"\nscenario = {scenario:?}\nhidden = true\nscores_open = false\n"
            ),
        )
        .unwrap();
        ok(uavnav().args(["serve", "init", "--config"]).arg(&config).output().unwrap());
        Challenge { dir, config, port, server: None, env: Vec::new() }
    }

    fn team(&self, name: &str) -> String {
        ok(uavnav().args(["serve", "team", "add", name, "--config"]).arg(&self.config).output().unwrap())
            .trim()
            .to_string()
    }

    fn start(&mut self) {
        let mut child = uavnav()
            .args(["serve", "--config"])
            .arg(&self.config)
            .envs(self.env.iter().map(|(k, v)| (k, v)))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let first = lines.next().unwrap().unwrap();
        assert!(first.starts_with("serving"), "{first}");
        // Keep reading its log so that it never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        self.server = Some(child);
    }

    fn kill(&mut self) {
        if let Some(mut child) = self.server.take() {
            child.kill().unwrap();
            child.wait().unwrap();
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    fn state(&self) -> PathBuf {
        self.dir.path().join("state")
    }

    fn submit(&self, token: &str, phase: &str, file: &Path, wait: bool) -> std::process::Output {
        let mut command = uavnav();
        command.args(["submit", "--server", &self.url(""), "--token", token, "--phase", phase]);
        if wait {
            command.arg("--wait");
        }
        command.arg(file).output().unwrap()
    }

    /// The status of a submission as its team sees it, once it is scored or failed.
    fn finished(&self, token: &str, id: i64) -> Value {
        let started = Instant::now();
        loop {
            let (status, body) = get(&self.url(&format!("/api/submissions/{id}")), Some(token));
            assert_eq!(status, 200, "{body}");
            if body["status"] == "scored" || body["status"] == "failed" {
                return body;
            }
            assert!(started.elapsed() < Duration::from_secs(300), "submission {id} never finished: {body}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Challenge {
    fn drop(&mut self) {
        self.kill();
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder().http_status_as_error(false).build().into()
}

fn read(mut response: ureq::http::Response<ureq::Body>) -> (u16, Value) {
    let status = response.status().as_u16();
    let text = response.body_mut().read_to_string().unwrap_or_default();
    (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

fn get(url: &str, token: Option<&str>) -> (u16, Value) {
    let mut request = agent().get(url);
    if let Some(token) = token {
        request = request.header("Authorization", format!("Bearer {token}"));
    }
    read(request.call().unwrap())
}

/// A multipart body of `fields` and one file.
fn multipart(fields: &[(&str, &str)], file_name: &str, bytes: &[u8]) -> (String, Vec<u8>) {
    let boundary = "test-boundary-7f3a";
    let mut body = Vec::new();
    for (name, value) in fields {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n").as_bytes(),
        );
    }
    body.extend_from_slice(
        format!("--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{file_name}\"\r\n\r\n")
            .as_bytes(),
    );
    body.extend_from_slice(bytes);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

fn post(url: &str, token: Option<&str>, content_type: &str, body: &[u8]) -> (u16, Value) {
    let mut request = agent().post(url).header("Content-Type", content_type);
    if let Some(token) = token {
        request = request.header("Authorization", format!("Bearer {token}"));
    }
    read(request.send(body).unwrap())
}

fn stored_files(state: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(state.join("submissions"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

fn flights_without_timing(run: &Path) -> Vec<Value> {
    let mut flights = results(run)["flights"].as_array().unwrap().clone();
    for f in &mut flights {
        f.as_object_mut().unwrap().remove("latencies_ms");
    }
    flights.sort_by_key(|f| f["flight_id"].as_i64());
    flights
}

#[test]
fn a_submission_is_scored_as_bench_scores_it_and_leads_its_phase() {
    let mut challenge = Challenge::with_options(2, 1, &["dead-reckoning"], false);
    let token = challenge.team("Team A");
    let other = challenge.team("Team B");
    challenge.start();
    let out = challenge.submit(&token, "dev", &angle_model(), true);
    let stdout = ok(out);
    assert!(stdout.contains("scored: SR@25"), "{stdout}");
    let status = challenge.finished(&token, 1);
    assert_eq!(status["family"], "angle");
    // The same file flown by the CLI: the same flights.
    let cli = challenge.dir.path().join("cli");
    let dataset = challenge.dir.path().join("tiny");
    ok(bench(&dataset, &format!("onnx:{}", angle_model().display()), &cli, &[]));
    let served = challenge.state().join("runs/1");
    assert_eq!(flights_without_timing(&served), flights_without_timing(&cli));
    // Its log and results, to its team only.
    let (code, log) = get(&challenge.url("/api/submissions/1/log"), Some(&token));
    assert!(code == 200 && log.as_str().is_some_and(|l| l.contains("== 1.log")), "{code} {log}");
    let (code, served_results) = get(&challenge.url("/api/submissions/1/results"), Some(&token));
    assert_eq!(code, 200);
    assert_eq!(served_results["flights"].as_array().map(Vec::len), results(&cli)["flights"].as_array().map(Vec::len));
    for what in ["log", "results"] {
        let (code, answer) = get(&challenge.url(&format!("/api/submissions/1/{what}")), Some(&other));
        assert_eq!(code, 404, "another team's {what}: {answer}");
    }
    let (code, board) = get(&challenge.url("/api/leaderboard/dev"), None);
    assert_eq!(code, 200);
    assert_eq!(board["entries"][0]["team"], "Team A");
    assert_eq!(board["entries"][0]["scores"]["ideal"]["sr25"], status["sr25_ideal"]);
    // The board's page and the report behind it (made after the score, so wait for it).
    let page = agent().get(challenge.url("/leaderboard/dev")).call().unwrap().into_body().read_to_string().unwrap();
    assert!(page.contains("Team A") && page.contains("#1"), "{page}");
    let started = Instant::now();
    let report_page = challenge.state().join("leaderboards/dev/index.html");
    while !std::fs::read_to_string(&report_page).is_ok_and(|t| t.contains("Team A #1")) {
        assert!(started.elapsed() < Duration::from_secs(60), "no report page");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (code, report) = get(&challenge.url("/leaderboard/dev/report/index.html"), None);
    assert_eq!(code, 200);
    // The baseline flew before the queue was taken, as the CLI flies it, and sits on the board
    // unranked; the report's pairs are the board's, every pair a link away.
    assert_eq!(board["baselines"][0]["baseline"], "dead-reckoning", "{board}");
    let runs: Vec<PathBuf> = std::fs::read_dir(challenge.state().join("baselines/dev"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    let cli_baseline = challenge.dir.path().join("cli-baseline");
    ok(bench(&dataset, "dead-reckoning", &cli_baseline, &[]));
    assert_eq!(flights_without_timing(&runs[0]), flights_without_timing(&cli_baseline));
    assert!(page.contains("baseline dead-reckoning"), "{page}");
    let report = report.as_str().unwrap_or_default().to_string();
    assert!(report.contains("baseline dead-reckoning</a> (baseline)"), "{report}");
    assert!(report.contains("href=\"differences.html\""), "{report}");
    let (code, _) = get(&challenge.url("/leaderboard/dev/report/differences.html"), None);
    assert_eq!(code, 200);
    let (code, _) = get(&challenge.url("/leaderboard/dev/report/../../challenge.toml"), None);
    assert_ne!(code, 200, "a path out of the report");
    // The quota: two a day. The second is taken, the third refused with when it may come.
    ok(challenge.submit(&token, "dev", &angle_model(), false));
    let refused = challenge.submit(&token, "dev", &angle_model(), false);
    assert_eq!(refused.status.code(), Some(2));
    let text = String::from_utf8_lossy(&refused.stderr);
    assert!(text.contains("429") && text.contains("the next is allowed at"), "{text}");
    // One file, stored once by its sha256.
    assert_eq!(stored_files(&challenge.state()).len(), 1);
}

#[test]
fn the_api_refuses_bad_requests_and_stores_nothing_of_them() {
    let mut challenge = Challenge::new(50, 1);
    let a = challenge.team("Team A");
    let b = challenge.team("Team B");
    challenge.start();
    let url = challenge.url("/api/submissions");
    let model = std::fs::read(angle_model()).unwrap();
    let (kind, body) = multipart(&[("phase", "dev")], "model.onnx", &model);
    let wrong = format!("{}.{}", a.split('.').next().unwrap(), "0".repeat(64));
    let cases: Vec<(&str, u16, (u16, Value))> = vec![
        ("no token", 401, post(&url, None, &kind, &body)),
        ("a wrong token", 401, post(&url, Some(&wrong), &kind, &body)),
        ("a file that is no model", 422, {
            let (k, junk) = multipart(&[("phase", "dev")], "junk.onnx", b"this is not a protobuf model at all");
            post(&url, Some(&a), &k, &junk)
        }),
        ("an oversized file", 413, {
            let (k, big) = multipart(&[("phase", "dev")], "big.onnx", &vec![7u8; 1_200_000]);
            post(&url, Some(&a), &k, &big)
        }),
        ("a path in the file name", 400, {
            let (k, pathy) = multipart(&[("phase", "dev")], "../../escape.onnx", &model);
            post(&url, Some(&a), &k, &pathy)
        }),
        ("a broken multipart body", 400, {
            let cut = &body[..body.len() / 2];
            post(&url, Some(&a), &kind, cut)
        }),
        ("an unknown phase", 400, {
            let (k, other) = multipart(&[("phase", "final")], "model.onnx", &model);
            post(&url, Some(&a), &k, &other)
        }),
        ("a process: archive where only ONNX files are taken", 422, {
            let program = tar_gz(&[("policy.toml", b"command = \"python3 policy.py\"\n"), ("policy.py", b"")]);
            let (k, archive) = multipart(&[("phase", "dev")], "program.tar.gz", &program);
            post(&url, Some(&a), &k, &archive)
        }),
    ];
    for (what, expected, (status, answer)) in &cases {
        assert_eq!(status, expected, "{what}: {answer}");
        assert!(answer["error"].as_str().is_some_and(|e| !e.is_empty()), "{what}: {answer}");
    }
    assert!(stored_files(&challenge.state()).is_empty(), "{:?}", stored_files(&challenge.state()));
    // A good one, then another team may not see it, and it looks missing to them.
    let (status, queued) = post(&url, Some(&a), &kind, &body);
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_i64().unwrap();
    let (status, other) = get(&challenge.url(&format!("/api/submissions/{id}")), Some(&b));
    assert_eq!(status, 404);
    assert!(!other.to_string().contains("sha256"), "{other}");
    let (status, mine) = get(&challenge.url("/api/submissions"), Some(&b));
    assert_eq!((status, mine.as_array().map(Vec::len)), (200, Some(0)));
    let (status, _) = get(&challenge.url(&format!("/api/submissions/{id}")), None);
    assert_eq!(status, 401);
    challenge.finished(&a, id);
    assert_eq!(stored_files(&challenge.state()).len(), 1);
}

#[test]
fn a_hidden_phase_shows_no_scores_until_opened_and_never_its_tracks() {
    let mut challenge = Challenge::new(5, 1);
    let token = challenge.team("Team A");
    challenge.start();
    let stdout = ok(challenge.submit(&token, "test", &angle_model(), true));
    assert!(stdout.contains("hidden"), "{stdout}");
    let status = challenge.finished(&token, 1);
    assert_eq!((status["sr25_ideal"].clone(), status["scores_hidden"].clone()), (Value::Null, Value::Bool(true)));
    let (_, board) = get(&challenge.url("/api/leaderboard/test"), None);
    assert_eq!(board["entries"].as_array().map(Vec::len), Some(0));
    let (code, _) = get(&challenge.url("/leaderboard/test/report/index.html"), None);
    assert_eq!(code, 404);
    assert!(!challenge.state().join("leaderboards/test").exists(), "no report of a hidden phase is made");
    // Neither its log nor its results, even to its team, while the scores are closed.
    for what in ["log", "results"] {
        let (code, answer) = get(&challenge.url(&format!("/api/submissions/1/{what}")), Some(&token));
        assert_eq!(code, 404, "{what}: {answer}");
    }
    // The host opens the scores: the rates show, still no flight of a hidden route.
    challenge.kill();
    let config =
        std::fs::read_to_string(&challenge.config).unwrap().replace("scores_open = false", "scores_open = true");
    std::fs::write(&challenge.config, config).unwrap();
    challenge.start();
    let (_, board) = get(&challenge.url("/api/leaderboard/test"), None);
    assert_eq!(board["entries"].as_array().map(Vec::len), Some(1), "{board}");
    let (code, results) = get(&challenge.url("/api/submissions/1/results"), Some(&token));
    assert_eq!(code, 200, "{results}");
    assert!(results["ideal"]["metrics"]["sr25"].is_number() && results.get("flights").is_none(), "{results}");
    assert!(!results.to_string().contains("track_true"), "{results}");
    let (code, _) = get(&challenge.url("/api/submissions/1/log"), Some(&token));
    assert_eq!(code, 404);
}

#[test]
fn a_server_killed_mid_run_resumes_it_and_scores_what_bench_scores() {
    let mut challenge = Challenge::new(5, 1);
    let token = challenge.team("Team A");
    challenge.start();
    ok(challenge.submit(&token, "dev", &angle_model(), false));
    // Wait until some flights are journaled, then kill -9.
    let journal = challenge.state().join("runs/.1.staging/journal.jsonl");
    let started = Instant::now();
    while std::fs::read_to_string(&journal).map_or(0, |t| t.lines().count()) < 3 {
        assert!(started.elapsed() < Duration::from_secs(120), "the run never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    challenge.kill();
    // Its evaluation died with it: the journal stops growing.
    std::thread::sleep(Duration::from_millis(300));
    let lines = std::fs::read_to_string(&journal).unwrap().lines().count();
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(std::fs::read_to_string(&journal).unwrap().lines().count(), lines, "the evaluation outlived the server");
    challenge.start();
    let status = challenge.finished(&token, 1);
    assert_eq!((status["status"].as_str(), status["attempts"].as_i64()), (Some("scored"), Some(2)), "{status}");
    let served = challenge.state().join("runs/1");
    assert!(results(&served)["timing"]["resumed_flights"].as_u64().unwrap() > 0);
    let cli = challenge.dir.path().join("cli");
    ok(bench(&challenge.dir.path().join("tiny"), &format!("onnx:{}", angle_model().display()), &cli, &[]));
    assert_eq!(flights_without_timing(&served), flights_without_timing(&cli));
    let integrity = ok(uavnav().args(["serve", "status", "--config"]).arg(&challenge.config).output().unwrap());
    assert!(integrity.contains("integrity_check\tok"), "{integrity}");
}

#[test]
fn a_missing_or_corrupt_database_is_refused_and_kept() {
    let challenge = Challenge::new(5, 1);
    let database = challenge.state().join("challenge.sqlite");
    std::fs::remove_file(&database).unwrap();
    let out = uavnav().args(["serve", "--config"]).arg(&challenge.config).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no database"));
    assert!(!database.exists(), "a missing database is not made again");
    std::fs::write(&database, b"someone's notes, not a database").unwrap();
    for args in [&["serve"][..], &["serve", "init"], &["serve", "team", "add", "x"]] {
        let out = uavnav().args(args).arg("--config").arg(&challenge.config).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let text = String::from_utf8_lossy(&out.stderr);
        assert!(text.contains("challenge.sqlite"), "{args:?}: {text}");
    }
    assert_eq!(std::fs::read(&database).unwrap(), b"someone's notes, not a database");
}

#[test]
fn many_clients_at_once_lose_nothing_and_score_nothing_twice() {
    // 10 teams send 5 submissions each, all 50 at once; the quota takes 1 per team and refuses the rest.
    let mut challenge = Challenge::new(1, 2);
    let tokens: Vec<String> = (0..10).map(|i| challenge.team(&format!("team {i}"))).collect();
    challenge.start();
    let url = challenge.url("/api/submissions");
    let model = std::fs::read(angle_model()).unwrap();
    let started = Instant::now();
    // Every submission in its own thread, so that a team's five race each other for its quota.
    let answers: Vec<(u16, Value)> = std::thread::scope(|scope| {
        let handles: Vec<_> = tokens
            .iter()
            .flat_map(|token| std::iter::repeat_n(token, 5))
            .map(|token| {
                let (url, model) = (&url, &model);
                scope.spawn(move || {
                    let (kind, body) = multipart(&[("phase", "dev")], "m.onnx", model);
                    post(url, Some(token), &kind, &body)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let accepted: Vec<i64> =
        answers.iter().filter(|(s, _)| *s == 202).map(|(_, v)| v["id"].as_i64().unwrap()).collect();
    let refused = answers.iter().filter(|(s, _)| *s == 429).count();
    assert_eq!((accepted.len(), refused), (10, 40), "{answers:?}");
    // Every accepted one ends scored, once.
    for token in &tokens {
        let (_, mine) = get(&challenge.url("/api/submissions"), Some(token));
        for s in mine.as_array().unwrap() {
            let done = challenge.finished(token, s["id"].as_i64().unwrap());
            assert_eq!((done["status"].as_str(), done["attempts"].as_i64()), (Some("scored"), Some(1)), "{done}");
        }
    }
    assert!(started.elapsed() < Duration::from_secs(400));
    let status = ok(uavnav().args(["serve", "status", "--config"]).arg(&challenge.config).output().unwrap());
    assert!(status.contains("scored\t10") && status.contains("integrity_check\tok"), "{status}");
}

#[test]
fn a_submission_made_through_the_page_form_is_scored_and_shown_on_the_board() {
    let mut challenge = Challenge::new(5, 1);
    let token = challenge.team("Browser Team");
    challenge.start();
    let mut page = Page::open();
    page.goto(&challenge.url("/"));
    let index = page.text();
    assert!(index.contains("Submit an ONNX model") && index.contains("test (hidden test phase)"), "{index}");
    // As a participant does it: the token typed, the phase chosen, the file picked, the button pressed.
    page.eval(&format!(
        "document.querySelector('input[name=token]').value = {}; \
         document.querySelector('select[name=phase]').value = 'dev'; true",
        serde_json::json!(token)
    ));
    page.choose_file("input[name=file]", &angle_model().canonicalize().unwrap());
    let ready =
        page.eval("[document.querySelector('input[name=file]').files.length, document.forms.submit.checkValidity()]");
    assert_eq!(ready, serde_json::json!([1, true]), "the form is not ready to send");
    page.eval("document.querySelector('#submit button').click(); true");
    let at = page.wait_for("/submissions/");
    let id: i64 = at.trim_start_matches("/submissions/").parse().unwrap();
    let status = page.text();
    assert!(status.contains("Browser Team") && status.contains("angle_tiny.onnx"), "{status}");
    assert!(["queued", "running", "scored"].iter().any(|s| status.contains(s)), "{status}");
    let scored = challenge.finished(&token, id);
    assert_eq!(scored["status"], "scored", "{scored}");
    // The page again, with the cookie the form's answer set: now scored, with its rates.
    page.goto(&challenge.url(&format!("/submissions/{id}")));
    let status = page.text();
    assert!(status.contains("scored") && status.contains("SR@25 w/o, w/"), "{status}");
    page.goto(&challenge.url("/leaderboard/dev"));
    let board = page.eval("document.querySelector('#board').innerText").as_str().unwrap_or_default().to_string();
    assert!(board.contains("Browser Team") && board.contains(&format!("#{id}")), "{board}");
    // The hidden phase's board shows no score.
    page.goto(&challenge.url("/leaderboard/test"));
    assert!(page.text().contains("Scores are hidden"), "{}", page.text());
}

/// An archive's members: (name, bytes).
type Members<'a> = &'a [(&'a str, &'a [u8])];

/// A gzipped tar of `members`: (name, bytes) files, or (name, target) symlinks when the bytes
/// start with `->`. Names are written raw, so that ones tar's own checks refuse still go in.
fn tar_gz(members: Members) -> Vec<u8> {
    let mut builder = tar::Builder::new(flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast()));
    for (name, bytes) in members {
        let mut header = tar::Header::new_gnu();
        header.set_mode(0o644);
        header.as_old_mut().name[..name.len()].copy_from_slice(name.as_bytes());
        if let Some(target) = bytes.strip_prefix(b"->") {
            header.set_entry_type(tar::EntryType::Symlink);
            header.set_size(0);
            header.as_old_mut().linkname[..target.len()].copy_from_slice(target);
            header.set_cksum();
            builder.append(&header, &[][..]).unwrap();
        } else {
            header.set_entry_type(tar::EntryType::Regular);
            header.set_size(bytes.len() as u64);
            header.set_cksum();
            builder.append(&header, *bytes).unwrap();
        }
    }
    builder.into_inner().unwrap().finish().unwrap()
}

#[test]
fn a_process_archive_is_scored_in_the_sandbox_and_a_bad_one_is_refused_with_why() {
    let mut challenge = Challenge::with_options(10, 1, &[], true);
    let token = challenge.team("Programs");
    challenge.start();
    let policy =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("benchmark/policies/example_policy.py")).unwrap();
    let command: &[u8] = b"command = \"python3 policy.py\"\n";
    let archive = challenge.dir.path().join("program.tar.gz");
    std::fs::write(&archive, tar_gz(&[("policy.toml", command), ("policy.py", &policy)])).unwrap();
    ok(challenge.submit(&token, "dev", &archive, true));
    let status = challenge.finished(&token, 1);
    assert_eq!((status["status"].as_str(), status["family"].as_str()), (Some("scored"), Some("process")), "{status}");
    // It ran sandboxed, from its own folder, and flew as the CLI flies the same program.
    let served = challenge.state().join("runs/1");
    assert_ne!(results(&served)["containment"]["sandbox"], "none", "{}", results(&served)["containment"]);
    let unpacked = challenge.state().join("programs").join(status["sha256"].as_str().unwrap());
    let cli = challenge.dir.path().join("cli");
    let model = format!("process:python3 {}", unpacked.join("policy.py").display());
    ok(bench(&challenge.dir.path().join("tiny"), &model, &cli, &["--sandbox"]));
    assert_eq!(flights_without_timing(&served), flights_without_timing(&cli));
    // Each refused with the archive's problem named, and nothing stored.
    let before = stored_files(&challenge.state());
    let cases: [(Members, &str); 4] = [
        (&[("policy.toml", command), ("../escape.py", b"x")], "a relative path inside the archive"),
        (&[("policy.toml", command), ("/etc/cron.d/x", b"x")], "a relative path inside the archive"),
        (&[("policy.toml", command), ("policy.py", b"->/etc/shadow")], "only plain files and folders"),
        (&[("policy.py", &policy)], "no policy.toml"),
    ];
    for (members, why) in cases {
        let (kind, body) = multipart(&[("phase", "dev")], "bad.tar.gz", &tar_gz(members));
        let (code, answer) = post(&challenge.url("/api/submissions"), Some(&token), &kind, &body);
        assert_eq!(code, 422, "{answer}");
        assert!(answer["error"].as_str().unwrap_or_default().contains(why), "{why}: {answer}");
    }
    assert_eq!(stored_files(&challenge.state()), before);
}

#[test]
fn with_a_slurm_partition_an_evaluation_is_a_sharded_array_merged_to_what_bench_scores() {
    let name = "with_a_slurm_partition_an_evaluation_is_a_sharded_array_merged_to_what_bench_scores";
    let Some(slurm) = crate::slurm::slurm_or_skip(name) else { return };
    let mut challenge = Challenge::new(5, 1);
    let mut config = std::fs::read_to_string(&challenge.config).unwrap();
    config.push_str("\n[slurm]\npartition = \"test\"\nshards = 3\ncpus_per_task = 1\nmem = \"1G\"\n");
    std::fs::write(&challenge.config, config).unwrap();
    challenge.env.push(("SLURM_CONF".into(), slurm.conf().to_path_buf()));
    let token = challenge.team("Cluster Team");
    challenge.start();
    ok(challenge.submit(&token, "dev", &angle_model(), true));
    let status = challenge.finished(&token, 1);
    assert_eq!(status["status"], "scored", "{status}");
    // Three array tasks, one shard each, then the merge; the jobs are Slurm's own.
    let cluster = challenge.state().join("runs/1.slurm");
    for shard in 0..3 {
        assert!(cluster.join(format!("shard-{shard}/results.json")).is_file(), "shard {shard}");
    }
    let jobs = std::fs::read_to_string(cluster.join("jobs")).unwrap();
    let array = jobs.split_whitespace().next().unwrap();
    assert_eq!(slurm.job_field(&format!("{array}_2"), "JobState").as_deref(), Some("COMPLETED"), "{jobs}");
    // The merged run scores what one bench run of the same file scores.
    let cli = challenge.dir.path().join("cli");
    ok(bench(&challenge.dir.path().join("tiny"), &format!("onnx:{}", angle_model().display()), &cli, &[]));
    assert_eq!(flights_without_timing(&challenge.state().join("runs/1")), flights_without_timing(&cli));
}
