//! Maps read window by window (`--map-cache-mb`): the same bytes as a map held in memory, and
//! a mosaic larger than the process's memory limit built, validated and flown by windows.

use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use tempfile::tempdir;

use crate::hashes;

/// The default map, as scripts/setup.sh fetches it.
fn default_map() -> PathBuf {
    let map = uavnav::datadir::locate(uavnav::datadir::DEFAULT_MAP);
    assert!(map.exists(), "{}: missing; run scripts/setup.sh", map.display());
    map
}

/// `uavnav` with an address-space limit (`ulimit -v`) of `limit_mb` MiB when given.
fn uavnav(limit_mb: Option<u64>) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_uavnav"));
    if let Some(mb) = limit_mb {
        let bytes = mb << 20;
        // SAFETY: setrlimit is async-signal-safe and touches nothing but the child's limit.
        unsafe {
            command.pre_exec(move || {
                let limit = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
                if libc::setrlimit(libc::RLIMIT_AS, &limit) == 0 {
                    Ok(())
                } else {
                    Err(std::io::Error::last_os_error())
                }
            });
        }
    }
    command
}

/// A small build of `map` into `out`: two base routes of the quick preset and their augmented
/// copies.
fn build(map: &Path, out: &Path, extra: &[&str], limit_mb: Option<u64>) -> Output {
    uavnav(limit_mb)
        .args(["build", "--preset", "quick", "--routes", "2", "--map"])
        .arg(map)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn text(output: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
}

#[test]
fn a_map_read_by_windows_builds_the_bytes_of_the_map_held_in_memory() {
    let dir = tempdir().unwrap();
    let map = default_map();
    let held = build(&map, &dir.path().join("held"), &[], None);
    assert!(held.status.success() && text(&held).contains("map: held in memory"), "{}", text(&held));
    // 2 MiB holds 8 tiles: views keep evicting and reading tiles again.
    let windowed = build(&map, &dir.path().join("windowed"), &["--map-cache-mb", "2"], None);
    assert!(windowed.status.success() && text(&windowed).contains("map: read by windows"), "{}", text(&windowed));
    let (a, b) = (hashes(&dir.path().join("held")), hashes(&dir.path().join("windowed")));
    assert!(a.len() >= 6, "{a:?}");
    assert_eq!(a, b);
}

#[test]
fn a_mosaic_larger_than_the_memory_limit_is_built_validated_and_flown_by_windows() {
    let dir = tempdir().unwrap();
    // The default map 20 x 20: 30820 x 38260 px, 3.5 GB as RGB, under a 2 GiB limit.
    let mosaic = dir.path().join("mosaic.vrt");
    uavnav::geo::write_mosaic_vrt(&default_map(), 20, 20, &mosaic).unwrap();
    let out = dir.path().join("d");
    let run = build(&mosaic, &out, &["--augmented-copies", "0"], Some(2048));
    assert!(run.status.success(), "{}", text(&run));
    assert!(text(&run).contains("map: read by windows, tile cache up to 512 MiB"), "{}", text(&run));
    let run = uavnav(Some(2048)).arg("validate").arg(&out).output().unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", text(&run));
    // Flown with end-frame homing, which renders and registers views of the map too.
    let results = dir.path().join("bench");
    let run = uavnav(Some(2048))
        .args([
            "bench",
            "--model",
            "dead-reckoning",
            "--homing",
            "--scenario",
            "paper",
            "--track",
            "full",
            "--shard",
            "0/20",
            "--dataset",
        ])
        .arg(&out)
        .arg("--out")
        .arg(&results)
        .output()
        .unwrap();
    assert!(run.status.success() && text(&run).contains("map: read by windows"), "{}", text(&run));
    assert!(results.join("results.json").exists());

    // Held in memory (a budget that says it fits), the same mosaic does not: refused, named,
    // and nothing written.
    let refused = dir.path().join("refused");
    let run = build(&mosaic, &refused, &["--augmented-copies", "0", "--map-cache-mb", "100000"], Some(2048));
    assert_eq!(run.status.code(), Some(2), "{}", text(&run));
    let message = text(&run);
    assert!(message.contains("mosaic.vrt") && message.contains("--map-cache-mb"), "{message}");
    assert!(!refused.exists());
}
