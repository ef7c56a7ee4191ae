//! The closed-loop benchmark from the command line: determinism across thread counts and
//! shards, the process protocol with the documented example policy, misbehaving policies, and
//! inputs that must be refused.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;
use tempfile::tempdir;

use crate::{build_tiny, fixture};

pub(crate) fn uavnav() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uavnav"))
}

/// Writes a policy script into `dir/policies/`: a folder of its own, as the sandbox requires
/// (it refuses a submission folder that holds the dataset or the results).
pub(crate) fn write_policy(dir: &Path, name: &str, text: &str) -> PathBuf {
    let folder = dir.join("policies");
    std::fs::create_dir_all(&folder).unwrap();
    let path = folder.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn example_policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("benchmark/policies/example_policy.py")
}

/// `uavnav bench` of `model` on the tiny scenario, ready to run.
pub(crate) fn bench_command(dataset: &Path, model: &str, out: &Path, extra: &[&str]) -> Command {
    let mut command = uavnav();
    command
        .args(["bench", "--dataset"])
        .arg(dataset)
        .args(["--model", model, "--scenario"])
        .arg(fixture("tiny_scenario.toml"))
        .arg("--out")
        .arg(out)
        .args(extra);
    command
}

pub(crate) fn bench(dataset: &Path, model: &str, out: &Path, extra: &[&str]) -> Output {
    bench_command(dataset, model, out, extra).output().unwrap()
}

pub(crate) fn ok(output: Output) -> String {
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

pub(crate) fn results(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap()
}

/// The results without what is measured rather than computed: timing and latencies (and the
/// summary, which holds the latencies' quantiles; the tables are compared on their own).
pub(crate) fn identity(mut results: Value) -> Value {
    results.as_object_mut().unwrap().remove("timing");
    results.as_object_mut().unwrap().remove("shard");
    results.as_object_mut().unwrap().remove("summary");
    for flight in results["flights"].as_array_mut().unwrap() {
        flight.as_object_mut().unwrap().remove("latencies_ms");
    }
    results
}

/// A Markdown table with its timing columns blanked.
fn without_timing(markdown: &str) -> String {
    let mut timing_columns = Vec::new();
    markdown
        .lines()
        .map(|line| {
            let cells: Vec<&str> = line.split('|').collect();
            if line.starts_with("| Model") {
                timing_columns = cells.iter().enumerate().filter(|(_, c)| c.contains("ms")).map(|(i, _)| i).collect();
            }
            cells
                .iter()
                .enumerate()
                .map(|(i, c)| if timing_columns.contains(&i) { "" } else { c })
                .collect::<Vec<_>>()
                .join("|")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

pub(crate) fn terminations(results: &Value) -> Vec<(u64, String)> {
    results["flights"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let t = &f["termination"];
            let text = match t["kind"].as_str().unwrap() {
                "policy_failed" => format!("policy_failed: {}", t["reason"].as_str().unwrap()),
                kind => kind.to_string(),
            };
            (f["flight_id"].as_u64().unwrap(), text)
        })
        .collect()
}

#[test]
fn oracle_results_are_identical_at_any_thread_count_and_shards_merge_to_the_same_table() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let one = dir.path().join("one");
    let two = dir.path().join("two");
    let text = ok(bench(&dataset, "oracle", &one, &["--threads", "1"]));
    assert!(text.contains("| oracle | ideal | 4 | ") && text.contains(" | 100.0% ["), "{text}");
    assert!(text.contains("steps/s") && text.contains("render"), "{text}");
    ok(bench(&dataset, "oracle", &two, &["--threads", "2"]));
    let reference = identity(results(&one));
    assert_eq!(reference, identity(results(&two)));
    assert_eq!(reference["flights"].as_array().unwrap().len(), 9);
    assert!(terminations(&reference).iter().all(|(_, t)| t == "arrived"), "{:?}", terminations(&reference));

    let shards: Vec<PathBuf> = (0..3).map(|i| dir.path().join(format!("shard{i}"))).collect();
    for (i, shard) in shards.iter().enumerate() {
        ok(bench(&dataset, "oracle", shard, &["--shard", &format!("{i}/3")]));
    }
    let merged = dir.path().join("merged");
    let text = ok(uavnav().arg("report").args(&shards).arg("--out").arg(&merged).output().unwrap());
    assert!(text.contains("merged 3 result file(s) into 1 run(s)"), "{text}");
    let run = merged.join("oracle__tiny");
    assert_eq!(reference, identity(results(&run)));
    let table = |dir: &Path| without_timing(&std::fs::read_to_string(dir.join("table.md")).unwrap());
    assert_eq!(table(&one), table(&run));
    for plot in ["route_error.svg", "tracks_ideal.svg", "tracks_combined.svg"] {
        let svg = std::fs::read_to_string(one.join(plot)).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("arrived") && svg.contains("(km"), "{plot}");
    }
    assert!(std::fs::read_to_string(one.join("tracks_ideal.svg")).unwrap().contains("data:image/png;base64,"));

    // A missing shard is refused by name.
    let run = uavnav().arg("report").args(&shards[..2]).output().unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("missing shard(s) 2/3"));

    // Shards that flew other bytes under one name are refused, naming the file.
    let file = shards[1].join("results.json");
    let mut edited = results(&shards[1]);
    edited["model_files"] = serde_json::json!({ "model.onnx": "ab".repeat(32) });
    std::fs::write(&file, serde_json::to_string(&edited).unwrap()).unwrap();
    let run = uavnav().arg("report").args(&shards).output().unwrap();
    assert_eq!(run.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("flew different bytes") && stderr.contains("model.onnx"), "{stderr}");
}

#[test]
fn the_documented_example_policy_scores_through_the_process_protocol() {
    let page = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/submissions.md")).unwrap();
    let script = std::fs::read_to_string(example_policy()).unwrap();
    assert!(page.contains(&script), "docs/submissions.md must carry benchmark/policies/example_policy.py verbatim");
    assert!(script.lines().count() <= 30);

    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    // A relative --out, as the README and the demo give it: the frame paths the policy is
    // sent must still be absolute (it runs in a sandbox that starts elsewhere).
    let out = dir.path().join("py");
    let model = format!("process:python3 {}", example_policy().display());
    let text = ok(bench_command(&dataset, &model, Path::new("py"), &[]).current_dir(dir.path()).output().unwrap());
    assert!(text.contains("process:example_policy.py"), "{text}");
    let flights = terminations(&results(&out));
    assert!(flights.iter().all(|(_, t)| !t.starts_with("policy_failed")), "{flights:?}");
    assert!(flights.iter().filter(|(_, t)| t == "arrived").count() >= 4, "{flights:?}");
    // The frame files and the journal live in a staging folder that is gone after the run.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(leftovers.iter().all(|n| !n.to_string_lossy().starts_with('.')), "{leftovers:?}");
}

/// A policy that starts slower than a step may take (as one loading its weights does), then
/// behaves by flight: 0 mod 4 flies, 1 crashes, 2 hangs at a step, 3 prints garbage; flight 4
/// never gets ready, flight 8 answers a wrong shape.
const FLAKY: &str = r#"
import json, math, sys, time
time.sleep(2.2)
flight = None
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        flight, end = m["flight_id"], m["end"]
        if flight == 4:
            time.sleep(30)
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        if flight % 4 == 1 and m["step"] == 2:
            sys.exit("deliberate crash")
        if flight % 4 == 2 and m["step"] == 1:
            time.sleep(30)
        if flight % 4 == 3:
            print("not json at all", flush=True)
            continue
        if flight == 8:
            print(json.dumps({"speed": 3}), flush=True)
            continue
        x, y = m["frames"][-1]["position_dr"]
        print(json.dumps({"heading_deg": math.degrees(math.atan2(end[1] - y, end[0] - x))}), flush=True)
    else:
        break
"#;

#[test]
fn misbehaving_policies_fail_their_flights_with_the_reason_and_the_run_goes_on() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "flaky.py", FLAKY);
    let out = dir.path().join("flaky");
    let model = format!("process:python3 {}", script.display());
    let text = ok(bench(
        &dataset,
        &model,
        &out,
        &["--sandbox", "--step-timeout", "2", "--start-timeout", "8", "--threads", "2"],
    ));
    assert!(text.contains("failed by the policy"), "{text}");
    let flights = terminations(&results(&out));
    assert_eq!(flights.len(), 9);
    for (id, termination) in &flights {
        let expected = match id {
            4 => "reset: not ready within 8 s of starting",
            8 => "wrong answer shape",
            id if id % 4 == 1 => "exited",
            id if id % 4 == 2 => "no answer within 2 s",
            id if id % 4 == 3 => "unparseable answer",
            _ => "",
        };
        if expected.is_empty() {
            assert!(!termination.starts_with("policy_failed"), "flight {id}: {termination}");
        } else {
            assert!(termination.contains(expected), "flight {id}: {termination}");
        }
    }
    let crash = flights.iter().find(|(id, _)| *id == 1).unwrap();
    assert!(crash.1.contains("step 2") && crash.1.contains("deliberate crash"), "{}", crash.1);
}

/// A policy that answers its first step with output that never ends its line.
const FLOOD: &str = r#"
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        chunk = "x" * 65536
        while True:
            sys.stdout.write(chunk)
            sys.stdout.flush()
    else:
        break
"#;

/// Peak resident memory of a running process, KiB (`VmHWM` in `/proc`), read until it exits.
pub(crate) fn peak_memory_kib(child: &mut std::process::Child) -> u64 {
    let status = format!("/proc/{}/status", child.id());
    let mut peak = 0;
    while child.try_wait().unwrap().is_none() {
        if let Ok(text) = std::fs::read_to_string(&status) {
            if let Some(line) = text.lines().find(|l| l.starts_with("VmHWM:")) {
                let kib: u64 = line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).unwrap_or(0);
                peak = peak.max(kib);
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    peak
}

#[test]
fn a_policy_that_floods_stdout_fails_its_flights_and_memory_stays_bounded() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "flood.py", FLOOD);
    let out = dir.path().join("flood");
    let model = format!("process:python3 {}", script.display());
    let mut child = bench_command(&dataset, &model, &out, &["--step-timeout", "5", "--threads", "2"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let peak_kib = peak_memory_kib(&mut child);
    assert!(child.wait().unwrap().success());
    let flights = terminations(&results(&out));
    assert_eq!(flights.len(), 9);
    for (id, termination) in &flights {
        assert!(termination.contains("answer line longer than 1048576 bytes"), "flight {id}: {termination}");
    }
    // Unbounded, the runner buffered gigabytes within the step timeout.
    eprintln!("runner peak memory with a flooding policy: {} MiB", peak_kib / 1024);
    assert!(peak_kib < 300 * 1024, "peak memory {peak_kib} KiB");
}

/// A matching policy: answers the position of the first candidate (the ideal route point).
const MATCHER: &str = r#"
import json, os, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        candidates = m["candidates"]
        assert len(candidates) == 9 and all(os.path.getsize(c["path"]) > 0 for c in candidates)
        print(json.dumps({"position": candidates[0]["position"]}), flush=True)
    else:
        break
"#;

#[test]
fn matching_policies_get_candidate_sets_and_their_storage_is_counted() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "matcher.py", MATCHER);
    let out = dir.path().join("m");
    let model = format!("process:python3 {}", script.display());
    ok(bench(&dataset, &model, &out, &["--candidates", "9"]));
    let results = results(&out);
    let flights = terminations(&results);
    assert!(flights.iter().all(|(_, t)| !t.starts_with("policy_failed")), "{flights:?}");
    let storage = results["flights"][0]["storage_mb"].as_f64().unwrap();
    assert!(storage > 0.1, "{storage}");
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert!(csv.lines().nth(1).unwrap().split(',').nth(10).unwrap().parse::<f64>().unwrap() > 0.1, "{csv}");
}

#[test]
fn bad_benchmark_inputs_are_refused_naming_the_problem() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let out = dir.path().join("r");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--model".into(), "process:/nonexistent/policy".into()], "cannot start the policy"),
        (vec!["--model".into(), "telepathy".into()], "unknown model"),
        (vec!["--model".into(), "oracle".into(), "--shard".into(), "2/2".into()], "shard 2/2"),
        (
            vec!["--model".into(), "oracle".into(), "--map".into(), fixture("help.txt").display().to_string()],
            "not the dataset's map",
        ),
        (vec!["--model".into(), "oracle".into(), "--candidates".into(), "9".into()], "--candidates"),
        (vec!["--model".into(), "process:python3".into(), "--start-timeout".into(), "1e30".into()], "--start-timeout"),
        (vec!["--model".into(), "process:python3".into(), "--step-timeout".into(), "0".into()], "--step-timeout"),
    ];
    for (args, expected) in cases {
        let run =
            uavnav().args(["bench", "--dataset"]).arg(&dataset).arg("--out").arg(&out).args(&args).output().unwrap();
        assert_eq!(run.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(err.contains(expected), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?} left an output behind");
    }
    let bad_scenario = dir.path().join("bad.toml");
    std::fs::write(&bad_scenario, "name = \"x\"\nstep_m = \"far\"\n").unwrap();
    let run = uavnav()
        .args(["bench", "--dataset"])
        .arg(&dataset)
        .args(["--model", "oracle", "--scenario"])
        .arg(&bad_scenario)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("bad.toml"), "{}", String::from_utf8_lossy(&run.stderr));
    let run = uavnav()
        .args(["bench", "--dataset", "/nonexistent/d", "--model", "oracle", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&run.stderr).contains("/nonexistent/d"),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    // An existing output is kept unless --overwrite.
    ok(bench(&dataset, "oracle", &out, &[]));
    let before = std::fs::read(out.join("results.json")).unwrap();
    let run = bench(&dataset, "oracle", &out, &[]);
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("--overwrite"));
    assert_eq!(before, std::fs::read(out.join("results.json")).unwrap());
}

/// Writes `dir/windy.toml`: the tiny dataset's scenario with seed `seed`, `windy` flights in
/// `wind` (a TOML inline table) and two in fog.
fn windy_scenario(dir: &Path, seed: u64, set: &str, windy: u32, wind: &str) -> PathBuf {
    let scenario = dir.join("windy.toml");
    let text = format!(
        "name = \"windy\"\nseed = {seed}\nstep_m = 30.0\narrival_m = 25.0\nmax_steps = 80\nstart_jitter_m = 25.0\n\
         history_frames = 3\ncandidate_spacing_m = 50.0\n\n[[sets]]\nname = \"{set}\"\nflights = {windy}\n\
         wind = {wind}\n\n[[sets]]\nname = \"fog\"\nflights = 2\nimage = {{ effects = [\"fog\"] }}\n"
    );
    std::fs::write(&scenario, text).unwrap();
    scenario
}

/// Flies `model` through `scenario` into `out` and returns its results.
fn fly(dataset: &Path, model: &str, scenario: &Path, out: &Path, extra: &[&str]) -> Value {
    let output = uavnav()
        .args(["bench", "--dataset"])
        .arg(dataset)
        .args(["--model", model, "--scenario"])
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    ok(output);
    results(out)
}

fn arrived(results: &Value) -> usize {
    terminations(results).iter().filter(|(_, t)| t == "arrived").count()
}

#[test]
fn homing_finds_the_end_that_wind_pushed_dead_reckoning_off() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    // A one-way wind strong enough to carry dead reckoning past its search square.
    let wind = "{ kind = \"one_way\", max_m_per_step = 2.0 }";
    let scenario = windy_scenario(dir.path(), 5, "one_way_wind", 6, wind);
    let run = |name: &str, extra: &[&str]| fly(&dataset, "dead-reckoning", &scenario, &dir.path().join(name), extra);
    let plain = run("plain", &[]);
    let one = run("one", &["--homing", "--threads", "1"]);
    let two = run("two", &["--homing", "--threads", "2"]);
    assert_eq!(one["model"], "dead-reckoning+homing");
    assert_eq!(identity(one.clone()), identity(two));
    assert_eq!(arrived(&one), 8, "{:?}", terminations(&one));
    assert!(arrived(&plain) < 8, "{:?}", terminations(&plain));
}

#[test]
fn gallery_nav_finds_its_start_and_the_end_frame_on_the_train_frames_and_arrives_on_the_paper_track() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    // Wind and fog, and no start or end given.
    let wind = "{ kind = \"random\", max_m_per_step = 2.0 }";
    let scenario = windy_scenario(dir.path(), 3, "random_wind", 4, wind);
    let cache = dir.path().join("cache");
    let run = |name: &str, threads: &str, more: &[&str]| {
        let mut extra = vec!["--track", "paper", "--threads", threads, "--cache", cache.to_str().unwrap()];
        extra.extend_from_slice(more);
        fly(&dataset, "gallery-nav", &scenario, &dir.path().join(name), &extra)
    };
    // The tiny dataset's train routes share their start, so a flight starts there.
    let one = run("one", "1", &[]);
    // The second run reads the descriptors the first one cached, and flies the same tracks.
    let two = run("two", "2", &[]);
    assert_eq!(one["model"], "gallery-nav");
    assert_eq!(identity(one.clone()), identity(two));
    assert!(arrived(&one) >= 5, "{:?}", terminations(&one));
    // Told not to, it finds its start on the gallery as on a dataset whose routes start apart.
    let found = run("found", "2", &["--start-by-retrieval"]);
    assert_eq!(found["model"], "gallery-nav-retrieval-start");
    assert!(arrived(&found) >= 5, "{:?}", terminations(&found));
}

/// A policy that checks what the paper track gives: no start, end, route or CRS, and
/// dead-reckoned positions relative to the start; it flies east.
const PAPER_TRACK: &str = r#"
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        leaked = [k for k in ("start", "end", "route", "crs") if k in m]
        if leaked or m["track"] != "paper":
            sys.exit(f"the paper track gave {leaked} on track {m['track']}")
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        if m["step"] == 0 and m["frames"][-1]["position_dr"] != [0.0, 0.0]:
            sys.exit(f"the first dead-reckoned position is {m['frames'][-1]['position_dr']}, not the start")
        print(json.dumps({"heading_deg": 0.0}), flush=True)
    else:
        break
"#;

#[test]
fn the_scenarios_track_says_what_a_policy_observes_and_policies_needing_more_are_refused() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "paper_track.py", PAPER_TRACK);
    let model = format!("process:python3 {}", script.display());
    let out = dir.path().join("paper");
    let text = ok(bench(&dataset, &model, &out, &["--track", "paper"]));
    assert!(text.contains("paper track"), "{text}");
    let results = results(&out);
    assert_eq!(results["scenario"]["track"], "paper");
    assert!(
        terminations(&results).iter().all(|(_, t)| !t.starts_with("policy_failed")),
        "{:?}",
        terminations(&results)
    );
    // The same policy on the full track sees the coordinates, and says so by failing.
    let out = dir.path().join("full");
    let flights = terminations(&crate::bench::results(&{
        ok(bench(&dataset, &model, &out, &[]));
        out.clone()
    }));
    assert!(flights.iter().all(|(_, t)| t.contains("the paper track gave")), "{flights:?}");

    // Policies that read the start, end or route are refused on the paper track, by name.
    for extra in [&["--model", "dead-reckoning"][..], &["--model", "oracle", "--homing"][..]] {
        let out = dir.path().join("refused");
        let run = uavnav()
            .args(["bench", "--dataset"])
            .arg(&dataset)
            .args(["--scenario", "paper", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(run.status.code(), Some(2), "{extra:?}");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(err.contains("needs the full track") && err.contains("--track full"), "{extra:?}: {err}");
        assert!(!out.exists());
    }
}

#[test]
fn a_dataset_edited_after_its_build_is_refused_before_flying_unless_told_not_to_check() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let intact = dir.path().join("intact");
    ok(bench(&dataset, "oracle", &intact, &[]));
    assert_eq!(results(&intact)["dataset"]["verified"], serde_json::json!(["routes.parquet", "classes.parquet"]));

    // Every end point moved, the manifest left as it was: a buggy re-export.
    let path = dataset.join("routes.parquet");
    let mut routes = uavnav::dataset::tables::read_routes(&path).unwrap();
    for route in &mut routes {
        route.end = uavnav::geo::MapPoint::new(route.end.x_m + 40.0, route.end.y_m);
        if let Some(last) = route.plan.last_mut() {
            last.x_m += 40.0;
        }
    }
    uavnav::dataset::tables::write_routes(&path, &routes).unwrap();
    let out = dir.path().join("edited");
    let run = bench(&dataset, "oracle", &out, &[]);
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("routes.parquet") && err.contains("changed after the build") && err.contains("--no-verify"),
        "{err}"
    );
    assert!(!out.exists());
    let text = ok(bench(&dataset, "oracle", &out, &["--no-verify"]));
    assert!(text.contains("not checked against the manifest"), "{text}");
    assert!(results(&out)["dataset"].get("verified").is_none());
}
