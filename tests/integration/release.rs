//! uavnav release: the participants' copy holds the train split and the classes, nothing of
//! the test routes, says what it is a release of, and passes validate.

use tempfile::tempdir;
use uavnav::dataset::manifest::{sha256_file, Manifest};
use uavnav::dataset::{frames_file, tables, Split, CLASSES_FILE, MANIFEST_FILE, ROUTES_FILE};

use crate::bench::{ok, uavnav};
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
    assert!(String::from_utf8_lossy(&bench.stderr).contains("participants' release"), "{bench:?}");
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
