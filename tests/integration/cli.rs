//! The binary: exit codes, messages and the help text.

use std::process::Command;

use tempfile::tempdir;

use crate::fixture;

fn uavnav() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uavnav"))
}

#[test]
fn build_validate_split_round_trip_with_exit_codes() {
    let dir = tempdir().unwrap();
    let out = dir.path().join("d");
    let run = uavnav()
        .args(["build", "--preset-file"])
        .arg(fixture("tiny_preset.json"))
        .arg("--map")
        .arg(fixture("dc_crop_320.tif"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(text.contains("8 routes") && text.contains("frames/s"), "{text}");

    let run = uavnav().arg("validate").arg(&out).output().unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", String::from_utf8_lossy(&run.stdout));
    let run = uavnav().args(["validate", "--format", "json"]).arg(&out).output().unwrap();
    let json: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(json["passed"], true);

    let run = uavnav().arg("split").arg(&out).args(["--split", "spatial", "--test-fraction", "0.25"]).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));

    // Again without --overwrite: refused, exit 2, the path named.
    let run =
        uavnav().args(["build", "--map"]).arg(fixture("dc_crop_320.tif")).arg("--out").arg(&out).output().unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("output exists") && err.contains("--overwrite"), "{err}");

    std::fs::write(out.join("routes.png"), b"scribble").unwrap();
    let run = uavnav().arg("validate").arg(&out).output().unwrap();
    assert_eq!(run.status.code(), Some(1));
    let report = String::from_utf8_lossy(&run.stdout);
    assert!(report.contains("FAIL V001 manifest") && report.contains("routes.png"), "{report}");
}

#[test]
fn missing_map_is_an_error_naming_it() {
    let dir = tempdir().unwrap();
    let run =
        uavnav().args(["build", "--map", "/nonexistent/map.tif", "--out"]).arg(dir.path().join("d")).output().unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("/nonexistent/map.tif: file not found"), "{err}");
    assert!(!dir.path().join("d").exists());
}

#[test]
fn help_matches_the_golden_file() {
    let run = uavnav().arg("--help").output().unwrap();
    let help = String::from_utf8(run.stdout).unwrap();
    let golden = fixture("help.txt");
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::write(&golden, &help).unwrap();
    }
    assert_eq!(help, std::fs::read_to_string(&golden).unwrap(), "run with UPDATE_GOLDEN=1 to accept");
}
