//! uavnav release: the participants' copy holds the train split and the classes, nothing of
//! the test routes, says what it is a release of, and passes validate.

use tempfile::tempdir;
use uavnav::dataset::manifest::{sha256_file, Manifest};
use uavnav::dataset::{frames_file, tables, Split, CLASSES_FILE, MANIFEST_FILE, ROUTES_FILE};

use crate::bench::{bench, identity, ok, results, uavnav};
use crate::{build_tiny, fixture, hashes};

#[test]
fn a_release_holds_the_train_split_only_and_passes_validate() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let before = hashes(&dataset);
    let public = dir.path().join("public");
    let text = ok(uavnav().arg("release").arg(&dataset).arg("--out").arg(&public).output().unwrap());
    assert!(text.contains("withheld"), "{text}");
    assert_eq!(hashes(&dataset), before, "the full dataset is not touched");

    let full_routes = tables::read_routes(&dataset.join(ROUTES_FILE)).unwrap();
    let full_frames = tables::read_frame_records_in(&dataset).unwrap();
    let routes = tables::read_routes(&public.join(ROUTES_FILE)).unwrap();
    let frames = tables::read_frame_records(&public.join(frames_file(Split::Train))).unwrap();
    assert!(!public.join(frames_file(Split::Test)).exists(), "a release has no test frames file");
    assert!(routes.iter().all(|r| r.split == Split::Train) && frames.iter().all(|f| f.split == Split::Train));
    let train: Vec<_> = full_routes.iter().filter(|r| r.split == Split::Train).cloned().collect();
    assert_eq!(routes, train);
    let train_frames: Vec<_> = full_frames.iter().filter(|f| f.split == Split::Train).cloned().collect();
    assert_eq!(frames, train_frames);
    // Not a test frame, not a test route's plan survives anywhere in the release's files.
    let test_ids: Vec<i32> = full_routes.iter().filter(|r| r.split == Split::Test).map(|r| r.route_id).collect();
    assert!(!test_ids.is_empty());
    assert!(frames.iter().all(|f| !test_ids.contains(&f.route_id)));
    let classes = tables::read_classes(&public.join(CLASSES_FILE)).unwrap();
    assert_eq!(classes.iter().map(|c| c.frame_count).sum::<i64>(), frames.len() as i64);
    let full_classes = tables::read_classes(&dataset.join(CLASSES_FILE)).unwrap();
    assert!(classes.iter().zip(&full_classes).all(|(a, b)| a.centroid == b.centroid));

    let manifest = Manifest::read(&public).unwrap();
    let release = manifest.release_of.as_ref().unwrap();
    assert_eq!(release.manifest_sha256, sha256_file(&dataset.join(MANIFEST_FILE)).unwrap().0);
    assert_eq!(release.withheld_routes as usize, test_ids.len());
    assert_eq!(release.withheld_frames as usize, full_frames.len() - frames.len());
    assert_eq!((manifest.counts.test_frames, manifest.counts.frames), (0, frames.len() as u64));
    let report = ok(uavnav().arg("validate").arg(&public).output().unwrap());
    assert!(report.contains("dataset is valid") && report.contains("release of"), "{report}");

    // What the release is not for, each refused by name.
    let bench = uavnav()
        .args(["bench", "--model", "oracle", "--dataset"])
        .arg(&public)
        .arg("--scenario")
        .arg(fixture("tiny_scenario.toml"))
        .arg("--out")
        .arg(dir.path().join("r"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bench.stderr);
    assert!(err.contains("participants' release") && err.contains("--routes train"), "{bench:?}");
    let again = uavnav().arg("release").arg(&public).arg("--out").arg(dir.path().join("p2")).output().unwrap();
    assert!(String::from_utf8_lossy(&again.stderr).contains("already a release"));
    let inside = uavnav().arg("release").arg(&dataset).arg("--out").arg(dataset.join("pub")).output().unwrap();
    assert!(String::from_utf8_lossy(&inside.stderr).contains("outside the dataset"));
    let exists = uavnav().arg("release").arg(&dataset).arg("--out").arg(&public).output().unwrap();
    assert!(String::from_utf8_lossy(&exists.stderr).contains("--overwrite"));

    // A dataset edited after its build is not released, and nothing is written.
    let mut bytes = std::fs::read(dataset.join(ROUTES_FILE)).unwrap();
    let last = bytes.len() - 10;
    bytes[last] ^= 1;
    std::fs::write(dataset.join(ROUTES_FILE), bytes).unwrap();
    let out = dir.path().join("tampered");
    let run = uavnav().arg("release").arg(&dataset).arg("--out").arg(&out).output().unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("routes.parquet") && err.contains("changed after the build"), "{err}");
    assert!(!out.exists());
}

/// A participant holds the release only: `bench --routes train` flies its train routes, as the
/// full dataset's own train-route run flies them, and a report keeps such a run apart from the
/// test routes' runs.
#[test]
fn a_release_is_flown_on_its_train_routes() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let public = dir.path().join("public");
    ok(uavnav().arg("release").arg(&dataset).arg("--out").arg(&public).output().unwrap());
    let on_release = dir.path().join("release-train");
    let text = ok(bench(&public, "oracle", &on_release, &["--routes", "train"]));
    assert!(text.contains("train routes of"), "{text}");
    let full_train = dir.path().join("full-train");
    ok(bench(&dataset, "oracle", &full_train, &["--routes", "train"]));
    let full_test = dir.path().join("full-test");
    ok(bench(&dataset, "oracle", &full_test, &[]));

    let train_ids: Vec<i32> = tables::read_routes(&public.join(ROUTES_FILE))
        .unwrap()
        .iter()
        .filter(|r| r.augmentation == uavnav::augment::Augmentation::None)
        .map(|r| r.route_id)
        .collect();
    let flown = |run: &serde_json::Value| -> Vec<i32> {
        run["flights"].as_array().unwrap().iter().map(|f| f["route_id"].as_i64().unwrap() as i32).collect()
    };
    let (release_run, train_run, test_run) = (results(&on_release), results(&full_train), results(&full_test));
    assert_eq!(release_run["dataset"]["routes"], "train");
    assert!(test_run["dataset"].get("routes").is_none(), "a test-route run is written as before");
    assert!(flown(&release_run).iter().all(|id| train_ids.contains(id)), "{:?}", flown(&release_run));
    assert!(flown(&test_run).iter().all(|id| !train_ids.contains(id)));
    // The same flights, bit for bit, from the release as from the dataset it was made from.
    assert_eq!(identity(release_run.clone())["flights"], identity(train_run.clone())["flights"]);

    let report = ok(uavnav().arg("report").arg(&full_test).arg(&full_train).output().unwrap());
    assert!(report.contains("| oracle on train routes |"), "{report}");
    assert!(report.contains("not compared:") && report.contains("different routes (test and train split)"), "{report}");
    let bad = bench(&dataset, "oracle", &dir.path().join("bad"), &["--routes", "validation"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected test or train"), "{bad:?}");
}
