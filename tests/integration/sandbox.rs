//! Containing a submission: hostile `process:` policies under the bubblewrap sandbox (each
//! stopped, with its reason recorded and the runner's memory bounded), the same policy
//! unconfined as the control, and runs killed with `kill -9` that resume to the same results.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;
use tempfile::tempdir;

use crate::bench::{bench, bench_command, identity, ok, peak_memory_kib, results, terminations, write_policy};
use crate::build_tiny;

/// Tries one thing a policy must not do at its first step; says on stderr whether it was
/// blocked (and exits) or escaped (and flies on).
const HOSTILE: &str = r#"
import json, os, socket, sys

def attempt():
    if MODE == "socket":
        socket.create_connection(("127.0.0.1", int(TARGET)), timeout=2).sendall(b"escaped")
    elif MODE == "read":
        with open(TARGET, "rb") as f:
            f.read(16)
    elif MODE == "write":
        with open(TARGET, "w") as f:
            f.write("escaped")
    elif MODE == "fork":
        while True:
            os.fork()
    elif MODE == "allocate":
        block = bytearray(10 * 2**30)
        block[::4096] = b"x" * len(block[::4096])
    elif MODE == "spin":
        while True:
            pass

for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        if m["step"] == 0:
            try:
                attempt()
            except Exception as e:
                print(f"BLOCKED {MODE}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                sys.exit(3)
            print(f"ESCAPED {MODE}", file=sys.stderr, flush=True)
        print(json.dumps({"heading_deg": 0.0}), flush=True)
    else:
        break
"#;

pub(crate) fn hostile(dir: &Path, mode: &str, target: &str) -> String {
    let script =
        write_policy(dir, &format!("hostile_{mode}.py"), &format!("MODE = {mode:?}\nTARGET = {target:?}\n{HOSTILE}"));
    format!("process:python3 {}", script.display())
}

fn require_bwrap() {
    assert!(
        uavnav::adapter::sandbox::find_program("bwrap").is_some(),
        "bubblewrap is not installed; scripts/setup.sh installs it"
    );
}

/// Runs `bench` of `model`, returning the results and the runner's peak memory in MiB.
fn bench_measured(dataset: &Path, model: &str, out: &Path, extra: &[&str]) -> (Value, u64) {
    let log = out.with_extension("stderr");
    let stderr = std::fs::File::create(&log).unwrap();
    let mut child = bench_command(dataset, model, out, extra).stdout(Stdio::null()).stderr(stderr).spawn().unwrap();
    let peak_kib = peak_memory_kib(&mut child);
    assert!(child.wait().unwrap().success(), "{}", std::fs::read_to_string(&log).unwrap_or_default());
    (results(out), peak_kib / 1024)
}

#[test]
fn hostile_policies_are_stopped_by_the_sandbox_with_their_reason_and_the_run_goes_on() {
    require_bwrap();
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let port = listener.local_addr().unwrap().port().to_string();
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("manifest.json")).unwrap()).unwrap();
    let map = manifest["source_map"]["path"].as_str().unwrap().to_string();
    let outside = dir.path().join("escaped.txt");
    let own = dir.path().join("policies").join("escaped.txt");
    let frames = dataset.join("frames-train.parquet");
    let cases = [
        ("socket", port.as_str(), "ConnectionRefusedError"),
        ("read", frames.to_str().unwrap(), "FileNotFoundError"),
        ("read", map.as_str(), "FileNotFoundError"),
        ("write", outside.to_str().unwrap(), "PermissionError"),
        ("write", own.to_str().unwrap(), "Read-only file system"),
        ("fork", "", "BlockingIOError"),
        ("allocate", "", "MemoryError"),
    ];
    for (i, (mode, target, error)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("h{i}"));
        let (results, peak_mib) =
            bench_measured(&dataset, &hostile(dir.path(), mode, target), &out, &["--threads", "2"]);
        eprintln!("{mode} {target}: runner peak memory {peak_mib} MiB");
        assert!(
            results["containment"]["sandbox"].as_str().unwrap().starts_with("bubblewrap"),
            "{}",
            results["containment"]
        );
        let flights = terminations(&results);
        assert_eq!(flights.len(), 9);
        for (id, termination) in &flights {
            assert!(
                termination.contains(&format!("BLOCKED {mode}")) && termination.contains(error),
                "{mode} {target}: flight {id}: {termination}"
            );
        }
        assert!(peak_mib < 300, "{mode}: runner peak memory {peak_mib} MiB");
    }
    assert!(listener.accept().is_err(), "a sandboxed policy reached a host port");
    assert!(!outside.exists() && !own.exists());

    // CPU time: a policy that spins past its limit is killed, named as such.
    let out = dir.path().join("spin");
    let (results, _) =
        bench_measured(&dataset, &hostile(dir.path(), "spin", ""), &out, &["--policy-cpu", "1", "--threads", "2"]);
    for (id, termination) in terminations(&results) {
        assert!(termination.contains("CPU time limit"), "flight {id}: {termination}");
    }
    assert_eq!(results["containment"]["limits"]["cpu_seconds"], 1);
}

#[test]
fn unconfined_the_same_policy_reads_the_dataset_and_the_results_say_so() {
    // The control of the test above: what the sandbox stops does work without it.
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let model = hostile(dir.path(), "read", dataset.join("frames-train.parquet").to_str().unwrap());
    let out = dir.path().join("free");
    ok(bench(&dataset, &model, &out, &["--no-sandbox"]));
    let results = results(&out);
    assert_eq!(results["containment"]["sandbox"], "none");
    assert!(terminations(&results).iter().all(|(_, t)| !t.starts_with("policy_failed")));

    // A submission whose folder holds the dataset or the results is refused before flying.
    require_bwrap();
    let script = dir.path().join("beside.py");
    std::fs::write(&script, HOSTILE).unwrap();
    let output = bench(&dataset, &format!("process:python3 {}", script.display()), &dir.path().join("x"), &[]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("give the submission a folder of its own"), "{stderr}");
    assert!(!dir.path().join("x").exists());
}

/// A deterministic policy that takes its time: heads for the end from dead reckoning, after
/// a pause of `pause_s` seconds at each flight's start.
pub(crate) fn slow_policy(pause_s: f64) -> String {
    format!(
        r#"
import json, math, sys, time
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        end = m["end"]
        time.sleep({pause_s})
        print(json.dumps({{"type": "ready"}}), flush=True)
    elif m["type"] == "step":
        x, y = m["frames"][-1]["position_dr"]
        print(json.dumps({{"heading_deg": math.degrees(math.atan2(end[1] - y, end[0] - x))}}), flush=True)
    else:
        break
"#
    )
}

fn journal_of(out: &Path) -> PathBuf {
    let name = out.file_name().unwrap().to_string_lossy();
    out.with_file_name(format!(".{name}.staging")).join("journal.jsonl")
}

fn journaled_flights(journal: &Path) -> usize {
    std::fs::read_to_string(journal).map_or(0, |text| text.matches('\n').count().saturating_sub(1))
}

/// Starts a run and kills it (SIGKILL: no cleanup of any kind) once `count` flights are
/// journaled; returns how many were. One thread: flights end a pause apart, so the kill
/// lands between the ones asked.
fn kill_after_flights(dataset: &Path, model: &str, out: &Path, count: usize) -> usize {
    let journal = journal_of(out);
    let mut child = bench_command(dataset, model, out, &["--threads", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while journaled_flights(&journal) < count {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before {count} flights were journaled");
        assert!(started.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    journaled_flights(&journal)
}

#[test]
fn a_run_killed_at_any_point_resumes_to_the_results_of_an_uninterrupted_one() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "slow.py", &slow_policy(0.25));
    let model = format!("process:python3 {}", script.display());
    let whole = dir.path().join("whole");
    ok(bench(&dataset, &model, &whole, &["--threads", "2"]));
    let reference = identity(results(&whole));
    let (sha, _) = uavnav::dataset::manifest::sha256_file(&script).unwrap();
    assert_eq!(results(&whole)["model_files"][script.display().to_string()], sha.as_str());

    for kill_after in [1, 4, 8] {
        let out = dir.path().join(format!("killed{kill_after}"));
        let journal = journal_of(&out);
        let journaled = kill_after_flights(&dataset, &model, &out, kill_after);
        assert!(!out.exists() && (kill_after..9).contains(&journaled), "killed after {journaled} flights");

        if kill_after == 4 {
            // A journal of another run is refused, naming the difference; it stays usable.
            for (extra, named) in [(&["--seed", "99"][..], "scenario.seed"), (&[][..], "model")] {
                let other = if named == "model" { "dead-reckoning" } else { model.as_str() };
                let mut args = vec!["--threads", "2", "--resume"];
                args.extend_from_slice(extra);
                let output = bench(&dataset, other, &out, &args);
                assert_eq!(output.status.code(), Some(2));
                let stderr = String::from_utf8_lossy(&output.stderr);
                assert!(stderr.contains("another run") && stderr.contains(named), "{stderr}");
            }
            // The same command over a changed script is another model: refused, and the
            // journal is kept for the original script.
            let original = std::fs::read(&script).unwrap();
            std::fs::write(&script, [original.as_slice(), b"\n# edited\n"].concat()).unwrap();
            let output = bench(&dataset, &model, &out, &["--threads", "2", "--resume"]);
            assert_eq!(output.status.code(), Some(2));
            let stderr = String::from_utf8_lossy(&output.stderr);
            assert!(stderr.contains("another run") && stderr.contains("model_files"), "{stderr}");
            std::fs::write(&script, original).unwrap();
            // Without --resume the journal is not thrown away silently.
            let output = bench(&dataset, &model, &out, &["--threads", "2"]);
            assert!(String::from_utf8_lossy(&output.stderr).contains("pass --resume"));
            // A last line cut short by the crash is dropped, and its flight flown again.
            let mut file = std::fs::OpenOptions::new().append(true).open(&journal).unwrap();
            file.write_all(br#"{"record":{"flight_id":7,"set":"comb"#).unwrap();
        }
        let text = ok(bench(&dataset, &model, &out, &["--threads", "2", "--resume"]));
        assert!(text.contains("benched"), "{text}");
        let resumed = results(&out);
        assert_eq!(resumed["timing"]["resumed_flights"].as_u64().unwrap() as usize, journaled);
        assert_eq!(identity(resumed), reference, "killed after {journaled} flights");
        assert!(!journal.exists(), "the staging folder outlived the finished run");
    }

    // A journal damaged in the middle is refused, naming the line.
    let out = dir.path().join("damaged");
    let journal = journal_of(&out);
    kill_after_flights(&dataset, &model, &out, 3);
    let text = std::fs::read_to_string(&journal).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[2] = "{\"record\": garbage}";
    std::fs::write(&journal, lines.join("\n") + "\n").unwrap();
    let output = bench(&dataset, &model, &out, &["--threads", "1", "--resume"]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("journal.jsonl: line 3"), "{stderr}");
}
