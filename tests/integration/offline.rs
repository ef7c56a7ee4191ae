//! The offline localisation track (`bench --offline`): every test frame scored where it was
//! taken, through the same adapter as flights; its numbers, its files, its determinism, and its
//! place in `report` beside closed-loop runs.

use serde_json::Value;
use tempfile::tempdir;

use crate::bench::{bench, ok, results, uavnav, write_policy};
use indicatif::ProgressBar;
use uavnav::dataset::build_dataset;

use crate::tiny_options;

/// A matching policy that ranks the route gallery by distance to the frame's dead-reckoned
/// place, which on the full track is where the frame was taken. With `FIRST = "near"` its first
/// guess is the nearest view and its alternatives the next four; with `"far"` its first guess
/// is the nearest view over 100 m off, then the nearest four: Recall@1 falls, Recall@5 not.
const RANKER: &str = r#"
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        x, y = m["frames"][-1]["position_dr"]
        assert m["rank"] == 5, m.get("rank")
        d2 = lambda c: (c["position"][0] - x) ** 2 + (c["position"][1] - y) ** 2
        c = sorted(m["candidates"], key=d2)
        if FIRST == "near":
            first, rest = c[0], c[1:5]
        else:
            far = [p for p in c if d2(p) > 100 ** 2]
            first, rest = (far[0] if far else c[-1]), c[:4]
        print(json.dumps({"position": first["position"], "alternatives": [d["position"] for d in rest]}), flush=True)
    else:
        break
"#;

fn set<'a>(results: &'a Value, name: &str) -> &'a Value {
    results["summary"]["sets"].as_array().unwrap().iter().find(|s| s["set"] == name).unwrap()
}

fn rate(set: &Value, name: &str) -> f64 {
    set[name]["value"].as_f64().unwrap()
}

/// The results without what is measured.
fn identity(mut results: Value) -> Value {
    let object = results.as_object_mut().unwrap();
    object.remove("timing");
    object.remove("summary");
    for frame in object["frames"].as_array_mut().unwrap() {
        frame.as_object_mut().unwrap().remove("latency_ms");
    }
    results
}

#[test]
fn every_test_frame_is_scored_and_the_numbers_say_what_the_answers_were() {
    let dir = tempdir().unwrap();
    // With an augmented copy of every route, so that both sets are scored.
    let dataset = dir.path().join("d");
    let mut options = tiny_options(&dataset);
    options.preset.augmented_copies = 1;
    build_dataset(&options, &ProgressBar::hidden()).unwrap();

    // The oracle answers where each frame was taken: every rate is 1, every distance 0.
    let oracle = dir.path().join("oracle");
    let printed = ok(bench(&dataset, "oracle", &oracle, &["--offline", "--threads", "2"]));
    assert!(printed.contains("R@1 25 m") && printed.contains("scored oracle offline"), "{printed}");
    let r = results(&oracle);
    assert_eq!(r["format"], "uavnav-offline-results/1");
    let frames = r["frames"].as_array().unwrap();
    let test_rows =
        uavnav::dataset::tables::row_count(&dataset.join(uavnav::dataset::frames_file(uavnav::dataset::Split::Test)))
            .unwrap();
    assert_eq!(frames.len() as u64, test_rows, "every test frame, augmented copies too");
    for name in ["clean", "augmented"] {
        let s = set(&r, name);
        for rate_name in ["recall1_25", "recall1_50", "recall5_25", "recall5_50", "sdm1"] {
            assert_eq!(rate(s, rate_name), 1.0, "{name} {rate_name}");
        }
        assert_eq!(s["distance_median_m"].as_f64().unwrap(), 0.0);
        assert!(s["heading_error_mean_deg"].is_null());
    }
    // SDM@5 of a single exact answer: the four missing results weigh 0.8 + 0.6 + 0.4 + 0.2 of 3.
    assert!((rate(set(&r, "clean"), "sdm5") - 1.0 / 3.0).abs() < 1e-9);
    for file in ["table.md", "frames.csv", "localisation_error.svg"] {
        assert!(std::fs::metadata(oracle.join(file)).unwrap().len() > 100, "{file}");
    }

    // A heading model: no recall, a heading error against the bearing to the route's end.
    let dr = dir.path().join("dr");
    ok(bench(&dataset, "dead-reckoning", &dr, &["--offline"]));
    let r = results(&dr);
    let clean = set(&r, "clean");
    assert!(clean["recall1_25"].is_null(), "{clean}");
    let error = clean["heading_error_median_deg"].as_f64().unwrap();
    assert!((0.0..=180.0).contains(&error), "{error}");
    assert_eq!(clean["headings"].as_u64().unwrap(), clean["frames"].as_u64().unwrap());

    // A process ranks the route gallery: its first guess is within half a gallery step of the
    // frame, and its five guesses are kept in order.
    let ranker = write_policy(dir.path(), "ranker.py", &format!("FIRST = 'near'\n{RANKER}"));
    let ranked = dir.path().join("ranked");
    let model = format!("process:python3 {}", ranker.display());
    ok(bench(&dataset, &model, &ranked, &["--offline", "--candidates", "9", "--track", "full"]));
    let r = results(&ranked);
    assert!(r["frames"].as_array().unwrap().iter().all(|f| f["predictions"].as_array().unwrap().len() == 5));
    assert_eq!(r["gallery_step_m"].as_f64(), Some(30.0));
    let clean = set(&r, "clean");
    assert_eq!(rate(clean, "recall1_25"), 1.0, "{clean}");
    assert!(clean["distance_mean_m"].as_f64().unwrap() <= 15.0 + 1e-6);
    let fifth = write_policy(dir.path(), "fifth.py", &format!("FIRST = 'far'\n{RANKER}"));
    let late = dir.path().join("late");
    let model = format!("process:python3 {}", fifth.display());
    ok(bench(&dataset, &model, &late, &["--offline", "--candidates", "9", "--track", "full"]));
    let r = results(&late);
    let clean = set(&r, "clean");
    assert_eq!(rate(clean, "recall1_25"), 0.0, "{clean}");
    assert_eq!(rate(clean, "recall5_25"), 1.0, "{clean}");
    assert!(rate(clean, "sdm5") < rate(set(&results(&ranked), "clean"), "sdm5"));

    // The same answers at one thread as at two.
    let one = dir.path().join("oracle1");
    ok(bench(&dataset, "oracle", &one, &["--offline", "--threads", "1"]));
    assert_eq!(identity(results(&one)), identity(results(&oracle)));

    // `report` puts offline runs beside a flown one, in the table and on the page.
    let flown = dir.path().join("flown");
    ok(bench(&dataset, "oracle", &flown, &[]));
    let site = dir.path().join("site");
    let output =
        uavnav().arg("report").arg(&flown).arg(&oracle).arg(&ranked).arg("--html").arg(&site).output().unwrap();
    let printed = ok(output);
    assert!(printed.contains("and 2 offline run(s)"), "{printed}");
    let page = std::fs::read_to_string(site.join("index.html")).unwrap();
    assert!(page.contains("id=\"leaderboard\"") && page.contains("id=\"offline-table\""));
    assert!(page.contains("oracle (offline)"));
    assert!(site.join("oracle__offline_/localisation_error.svg").exists() || page.contains("localisation_error.svg"));
    let table = std::fs::read_to_string(site.join("table.md")).unwrap();
    assert!(table.contains("Offline localisation") && table.contains("SR@25"), "{table}");
    // The same offline run twice is refused.
    let output =
        uavnav().arg("report").arg(&oracle).arg(&one).arg("--out").arg(dir.path().join("twice")).output().unwrap();
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("two offline runs"));
    assert!(!dir.path().join("twice").exists());

    // A truncated offline results file is refused by name.
    let broken = dir.path().join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    let text = std::fs::read_to_string(oracle.join("results.json")).unwrap();
    std::fs::write(broken.join("results.json"), &text[..text.len() / 2]).unwrap();
    let output = uavnav().arg("report").arg(&broken).output().unwrap();
    assert_ne!(output.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&output.stderr).contains("results.json"));
}
