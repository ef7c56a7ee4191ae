//! Cluster runs (benchmark/cluster/): shard processes started side by side, the way a
//! Kubernetes Indexed Job or a Slurm array starts them, merge to exactly the single run.

use std::path::Path;
use std::process::{Command, Stdio};

use tempfile::tempdir;

use crate::bench::{bench, identity, ok, results};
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
