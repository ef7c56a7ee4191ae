//! The binary: exit codes, messages and the help text.

use std::path::Path;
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

#[test]
fn bench_help_names_an_example_policy_that_exists() {
    let run = uavnav().args(["bench", "--help"]).output().unwrap();
    let help = String::from_utf8(run.stdout).unwrap();
    let named: Vec<&str> =
        help.split_whitespace().map(|w| w.trim_matches('\'')).filter(|w| w.ends_with(".py")).collect();
    assert!(!named.is_empty(), "{help}");
    for path in named {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
        assert!(path.is_file(), "bench --help names {}, which does not exist", path.display());
    }
}

#[test]
fn augment_writes_one_image_and_refuses_bad_input() {
    let dir = tempdir().unwrap();
    let input = dir.path().join("in.png");
    image::RgbImage::from_fn(320, 180, |x, y| image::Rgb([x as u8, y as u8, 60])).save(&input).unwrap();
    let output = dir.path().join("out.png");
    let run = uavnav().args(["augment", "--kind", "rain", "--seed", "3"]).arg(&input).arg(&output).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let first = std::fs::read(&output).unwrap();
    uavnav().args(["augment", "--kind", "rain", "--seed", "3"]).arg(&input).arg(&output).output().unwrap();
    assert_eq!(first, std::fs::read(&output).unwrap(), "same seed, same bytes");

    let expect_error = |args: &[&str], input: &std::path::Path, needle: &str| {
        let run = uavnav().args(args).arg(input).arg(dir.path().join("x.png")).output().unwrap();
        assert_eq!(run.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    };
    expect_error(&["augment", "--kind", "hail"], &input, "unknown augmentation kind `hail`");
    expect_error(
        &["augment", "--kind", "rain", "--params", r#"{"speed": {"min": 0.1, "max": 7}}"#],
        &input,
        "parameter `speed`",
    );
    expect_error(
        &["augment", "--kind", "fog", "--params", r#"{"thickness": 1}"#],
        &input,
        "`thickness`: unknown parameter",
    );
    let grey = dir.path().join("grey.png");
    image::GrayImage::new(32, 32).save(&grey).unwrap();
    expect_error(&["augment", "--kind", "snow"], &grey, "not an RGB image");
    let broken = dir.path().join("broken.png");
    std::fs::write(&broken, b"\x89PNG not really").unwrap();
    expect_error(&["augment", "--kind", "snow"], &broken, "broken.png");
}
