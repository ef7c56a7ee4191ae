//! Cluster runs (benchmark/cluster/): shard processes started side by side, the way a
//! Kubernetes Indexed Job or a Slurm array starts them, merge to exactly the single run.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tempfile::tempdir;

use crate::bench::{bench, identity, ok, results};
use crate::slurm::{required_or_skip, slurm_or_skip};
use crate::{build_tiny, fixture};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn shards_run_side_by_side_by_the_cluster_scripts_merge_to_the_single_run() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let single = dir.path().join("single");
    ok(bench(&dataset, "dead-reckoning", &single, &[]));

    let run = dir.path().join("run");
    let cluster = repo().join("benchmark/cluster");
    let task = |script: &str, index_variable: &str, index: u32| {
        let mut command = Command::new("bash");
        command
            .arg(cluster.join(script))
            .env(index_variable, index.to_string())
            .env("SHARDS", "3")
            .env("RUN", &run)
            .env("DATASET", &dataset)
            .env("MODEL", "dead-reckoning")
            .env("SCENARIO", fixture("tiny_scenario.toml"))
            .env("THREADS", "1")
            .env("UAVNAV", env!("CARGO_BIN_EXE_uavnav"))
            .env("SLURM_SUBMIT_DIR", repo());
        command
    };
    // One task per way a scheduler gives the index (INDEX by hand, a Kubernetes Indexed Job,
    // a Slurm array through slurm.sh), all three at once.
    let children: Vec<_> =
        [("shard.sh", "INDEX", 0), ("shard.sh", "JOB_COMPLETION_INDEX", 1), ("slurm.sh", "SLURM_ARRAY_TASK_ID", 2)]
            .into_iter()
            .map(|(script, variable, index)| {
                task(script, variable, index).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
            })
            .collect();
    for child in children {
        ok(child.wait_with_output().unwrap());
    }
    for i in 0..3 {
        assert!(run.join(format!("shard-{i}/results.json")).exists(), "shard {i}");
    }
    // A retried task whose shard is finished leaves it alone.
    let again = ok(task("shard.sh", "INDEX", 1).output().unwrap());
    assert!(again.contains("already finished"), "{again}");

    let mut merge = Command::new("bash");
    merge.arg(cluster.join("merge.sh")).env("RUN", &run).env("UAVNAV", env!("CARGO_BIN_EXE_uavnav"));
    let text = ok(merge.output().unwrap());
    assert!(text.contains("merged 3 result file(s) into 1 run(s)"), "{text}");
    assert_eq!(identity(results(&single)), identity(results(&run.join("report/dead-reckoning__tiny"))));

    // The Kubernetes Job is indexed, one completion per shard, each running the shard script.
    let job = std::fs::read_to_string(cluster.join("k8s-job.yaml")).unwrap();
    let value = |key: &str| {
        job.lines().find_map(|l| l.trim().strip_prefix(&format!("{key}:")).map(|v| v.trim().to_string())).unwrap()
    };
    assert_eq!(value("completionMode"), "Indexed");
    assert_eq!(value("completions"), value("parallelism"));
    let shards_line = job.lines().position(|l| l.contains("name: SHARDS")).unwrap();
    let shards = job.lines().nth(shards_line + 1).unwrap().trim().trim_start_matches("value:").trim().trim_matches('"');
    assert_eq!(shards, value("completions"));
    assert!(job.contains("benchmark/cluster/shard.sh"));
    // Without an index the script refuses to guess.
    let mut none = task("shard.sh", "UNUSED", 0);
    let output = none.output().unwrap();
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("no shard index"));
}

/// The one folder under `report` that holds a results.json.
fn merged_run(report: &Path) -> PathBuf {
    let runs: Vec<PathBuf> = std::fs::read_dir(report)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("results.json").exists())
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs[0].clone()
}

#[test]
fn a_slurm_array_scores_in_shards_resumes_a_requeued_task_and_merges_to_the_single_run() {
    let name = "a_slurm_array_scores_in_shards_resumes_a_requeued_task_and_merges_to_the_single_run";
    let Some(slurm) = slurm_or_skip(name) else { return };
    let started = Instant::now();
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    // In a folder of its own: the sandbox refuses a policy whose folder holds the dataset.
    std::fs::create_dir(dir.path().join("policy")).unwrap();
    let policy = dir.path().join("policy/slow_policy.py");
    // Half a second to get ready for each flight: slow enough for a task to be caught mid-shard.
    std::fs::write(&policy, crate::sandbox::slow_policy(0.5)).unwrap();
    let model = format!("process:python3 {}", policy.display());
    let single = dir.path().join("single");
    ok(Command::new(env!("CARGO_BIN_EXE_uavnav"))
        .args(["bench", "--dataset"])
        .arg(&dataset)
        .args(["--model", &model, "--scenario", "quick", "--threads", "2", "--out"])
        .arg(&single)
        .output()
        .unwrap());
    let flights = results(&single)["flights"].as_array().unwrap().len();

    // The array, as the script's header says to submit it (with a task's size cut to this
    // node), and the merge after it.
    let run = dir.path().join("run");
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let submit = |args: &[&str], script: &str| -> String {
        let out = slurm
            .command("sbatch")
            .args(["--parsable", "--cpus-per-task=1", "--mem=1G"])
            .args(args)
            .arg(repo().join("benchmark/cluster").join(script))
            .current_dir(repo())
            .env("SHARDS", "4")
            .env("RUN", &run)
            .env("DATASET", &dataset)
            .env("MODEL", &model)
            .env("SCENARIO", "quick")
            .env("UAVNAV", env!("CARGO_BIN_EXE_uavnav"))
            .output()
            .unwrap();
        let text = ok(out);
        text.trim().split(';').next().unwrap().to_string()
    };
    let task_log = logs.join("task-%a.out").display().to_string();
    let array = submit(&["--array=0-3", "--open-mode=append", "-o", &task_log], "slurm.sh");
    let merge_log = logs.join("merge.out").display().to_string();
    let merge = submit(&[&format!("--dependency=afterok:{array}"), "-o", &merge_log], "merge.sh");
    eprintln!("{name}: array {array} (slurm.sh, 4 tasks) and merge {merge} (afterok) submitted");

    // Task 0 is requeued while it runs, once its journal holds a flight.
    let journal = run.join(".shard-0.staging/journal.jsonl");
    let deadline = Instant::now() + Duration::from_secs(120);
    let journaled = loop {
        // The first line is the run's identity; each line after it a flight.
        let lines = std::fs::read_to_string(&journal).map(|t| t.lines().count()).unwrap_or(0);
        if lines > 1 {
            break lines - 1;
        }
        assert!(!run.join("shard-0/results.json").exists(), "task 0 finished before it could be requeued");
        assert!(Instant::now() < deadline, "task 0 journaled nothing in 120 s: {}", slurm.log("slurmd.log"));
        std::thread::sleep(Duration::from_millis(20));
    };
    let task = format!("{array}_0");
    slurm.output(&["scontrol", "requeue", &task]).unwrap();
    eprintln!("{name}: task {task} requeued with {journaled} flight(s) in its journal");
    // A requeued task waits (BeginTime, about two minutes) before it runs again; start it now.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let state = slurm.job_field(&task, "JobState");
        if slurm.job_field(&task, "Restarts").as_deref() == Some("1") && state.as_deref() != Some("COMPLETING") {
            if state.as_deref() == Some("PENDING") {
                slurm.output(&["scontrol", "update", &format!("JobId={task}"), "StartTime=now"]).unwrap();
            }
            break;
        }
        assert!(Instant::now() < deadline, "task 0 not requeued after 60 s: {state:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
    slurm.wait_gone(&merge, Duration::from_secs(300)).unwrap();
    let task_logs: String = (0..4)
        .map(|i| std::fs::read_to_string(logs.join(format!("task-{i}.out"))).unwrap_or_default())
        .collect::<Vec<_>>()
        .join("\n---\n");
    let merged = std::fs::read_to_string(&merge_log).unwrap_or_default();
    assert!(merged.contains("merged 4 result file(s) into 1 run(s)"), "merge: {merged}\ntasks: {task_logs}");
    assert_eq!(identity(results(&single)), identity(results(&merged_run(&run.join("report")))));
    eprintln!("{name}: merged results equal the single run's identity ({flights} flights)");

    // Task 0 ran twice, and its second run flew only what its journal lacked.
    assert_eq!(slurm.job_field(&task, "Restarts").as_deref(), Some("1"), "{task_logs}");
    let shard = results(&run.join("shard-0"));
    // Absent when no flight was resumed.
    let resumed = shard["timing"]["resumed_flights"].as_u64().unwrap_or(0) as usize;
    let in_shard = shard["flights"].as_array().unwrap().len();
    assert!(
        resumed >= journaled && resumed < in_shard,
        "resumed {resumed} of {in_shard}, {journaled} journaled; tasks: {task_logs}"
    );
    let first_log = std::fs::read_to_string(logs.join("task-0.out")).unwrap();
    assert!(first_log.contains(&format!("resumed: {resumed} flight(s)")), "{first_log}");
    assert_eq!(
        (1..4).map(|i| results(&run.join(format!("shard-{i}")))["flights"].as_array().unwrap().len()).sum::<usize>()
            + in_shard,
        flights
    );
    eprintln!(
        "{name}: {:.1} s, task 0 requeued after {journaled} journaled flight(s), resumed {resumed} of {in_shard}",
        started.elapsed().as_secs_f64()
    );
}

#[test]
fn a_slurm_array_builds_quick_in_three_shards_byte_for_byte_the_one_machine_build() {
    let name = "a_slurm_array_builds_quick_in_three_shards_byte_for_byte_the_one_machine_build";
    let Some(slurm) = slurm_or_skip(name) else { return };
    let dir = tempdir().unwrap();
    let uavnav = env!("CARGO_BIN_EXE_uavnav");
    let started = Instant::now();
    let single = dir.path().join("single");
    ok(Command::new(uavnav)
        .args(["build", "--preset", "quick", "--out"])
        .arg(&single)
        .current_dir(repo())
        .output()
        .unwrap());
    let single_s = started.elapsed().as_secs_f64();

    let (run, out, logs) = (dir.path().join("parts"), dir.path().join("merged"), dir.path().join("logs"));
    std::fs::create_dir_all(&logs).unwrap();
    let submit = |args: &[&str]| -> String {
        let text = ok(slurm
            .command("sbatch")
            .args(["--parsable", "--cpus-per-task=1", "--mem=2G"])
            .args(args)
            .current_dir(repo())
            .env("SHARDS", "3")
            .env("RUN", &run)
            .env("OUT", &out)
            .env("BUILD", "--preset quick")
            .env("UAVNAV", uavnav)
            .output()
            .unwrap());
        text.trim().split(';').next().unwrap().to_string()
    };
    let script = repo().join("benchmark/cluster/build.sh").display().to_string();
    let started = Instant::now();
    let task_log = logs.join("part-%a.out").display().to_string();
    let array = submit(&["--array=0-2", "-o", &task_log, &script]);
    let merge_log = logs.join("merge.out").display().to_string();
    let merge = submit(&[&format!("--dependency=afterok:{array}"), "-o", &merge_log, &script, "merge"]);
    slurm.wait_gone(&merge, Duration::from_secs(600)).unwrap();
    let sharded_s = started.elapsed().as_secs_f64();
    let merged = std::fs::read_to_string(&merge_log).unwrap_or_default();
    let parts: String = (0..3)
        .map(|i| std::fs::read_to_string(logs.join(format!("part-{i}.out"))).unwrap_or_default())
        .collect::<Vec<_>>()
        .join("\n---\n");
    assert!(merged.contains("merged 3 parts into"), "merge: {merged}\nparts: {parts}");
    assert_eq!(crate::hashes(&out), crate::hashes(&single), "the sharded build is the one-machine build");
    ok(Command::new(uavnav).arg("validate").arg(&out).output().unwrap());
    eprintln!("{name}: one machine {single_s:.1} s, 3 shards and the merge under Slurm {sharded_s:.1} s");
}

/// kubernetes-validate (setup installs it) checks files against the Kubernetes API's schemas,
/// which it carries: its verdict on `file`.
fn kubernetes_validate(file: &Path) -> Result<std::process::Output, String> {
    let output = Command::new("python3")
        .args(["-m", "kubernetes_validate", "--strict", "--quiet", "--no-warn"])
        .arg(file)
        .output()
        .map_err(|e| format!("python3: {e}"))?;
    let stderr = String::from_utf8_lossy(&output.stderr);
    if stderr.contains("No module named kubernetes_validate") {
        return Err("the kubernetes-validate package is not installed (scripts/setup.sh installs it)".into());
    }
    Ok(output)
}

#[test]
fn the_kubernetes_job_is_valid_against_the_kubernetes_api_schema() {
    let name = "the_kubernetes_job_is_valid_against_the_kubernetes_api_schema";
    let job = repo().join("benchmark/cluster/k8s-job.yaml");
    let Some(output) = required_or_skip(name, "Kubernetes schema validator", kubernetes_validate(&job)) else {
        return;
    };
    assert!(
        output.status.success(),
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    // The validator refuses what the API would: a misspelt field, a count that is not one.
    let dir = tempdir().unwrap();
    let text = std::fs::read_to_string(&job).unwrap();
    for (from, to, needle) in [
        ("completionMode: Indexed", "completionMode: Indexed\n  parallelismm: 3", "parallelismm"),
        ("restartPolicy:", "restartPolicyy:", "restartPolicyy"),
    ] {
        assert!(text.contains(from), "{from}");
        let bad = dir.path().join("bad.yaml");
        std::fs::write(&bad, text.replacen(from, to, 1)).unwrap();
        let output = kubernetes_validate(&bad).unwrap();
        let said = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
        assert!(!output.status.success() && said.contains(needle), "{from} -> {to}: {said}");
    }
}
