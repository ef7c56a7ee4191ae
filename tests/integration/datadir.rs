//! Commands run from any working directory: the default map comes from the data folder
//! (`$UAVNAV_DATA`), a manifest records the map's absolute path, and a map that moved is found
//! again by its sha256 in the data folder's `maps/`.

use std::path::Path;
use std::process::Command;

use tempfile::tempdir;
use uavnav::dataset::manifest::Manifest;

use crate::bench::{ok, results};
use crate::fixture;

/// `uavnav` run in `cwd` with `data` as its data folder.
fn uavnav_in(cwd: &Path, data: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_uavnav"));
    command.current_dir(cwd).env("UAVNAV_DATA", data);
    command
}

#[test]
fn build_validate_and_bench_from_another_folder_with_the_data_folder_set() {
    let dir = tempdir().unwrap();
    let (data, work, elsewhere) = (dir.path().join("data"), dir.path().join("work"), dir.path().join("elsewhere"));
    for folder in [&data.join("maps"), &work, &elsewhere] {
        std::fs::create_dir_all(folder).unwrap();
    }
    // The data folder's default map (the test's small crop under the default's name).
    std::fs::copy(fixture("dc_crop_320.tif"), data.join(uavnav::datadir::DEFAULT_MAP)).unwrap();

    // build with no --map, from a folder with no data/ of its own, into a relative --out.
    ok(uavnav_in(&work, &data)
        .args(["build", "--preset-file"])
        .arg(fixture("tiny_preset.json"))
        .args(["--seed", "7", "--out", "d"])
        .output()
        .unwrap());
    let manifest = Manifest::read(&work.join("d")).unwrap();
    let recorded = Path::new(&manifest.source_map.path);
    assert!(recorded.is_absolute(), "{}", recorded.display());
    assert_eq!(
        std::fs::canonicalize(recorded).unwrap(),
        std::fs::canonicalize(data.join(uavnav::datadir::DEFAULT_MAP)).unwrap()
    );
    let run = uavnav_in(&elsewhere, &data).arg("validate").arg(work.join("d")).output().unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", String::from_utf8_lossy(&run.stdout));

    // The map moves to another name in the data folder: bench finds it by its sha256.
    std::fs::rename(data.join(uavnav::datadir::DEFAULT_MAP), data.join("maps/moved.tif")).unwrap();
    let out = elsewhere.join("bench");
    ok(uavnav_in(&elsewhere, &data)
        .args(["bench", "--dataset"])
        .arg(work.join("d"))
        .args(["--model", "oracle", "--scenario"])
        .arg(fixture("tiny_scenario.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap());
    assert!(results(&out)["flights"].as_array().is_some_and(|f| !f.is_empty()));

    // Without it anywhere, the error says where it looked and which flag helps.
    std::fs::remove_file(data.join("maps/moved.tif")).unwrap();
    let run = uavnav_in(&elsewhere, &data)
        .args(["bench", "--dataset"])
        .arg(work.join("d"))
        .args(["--model", "oracle", "--scenario"])
        .arg(fixture("tiny_scenario.toml"))
        .arg("--out")
        .arg(elsewhere.join("bench2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("no file with its sha256") && err.contains("--map"), "{err}");
    assert!(!elsewhere.join("bench2").exists());
}
