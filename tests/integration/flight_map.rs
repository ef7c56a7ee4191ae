//! `bench --flight-map`: flights over another year's imagery of the dataset's ground. A dataset
//! built on the 2010 North Dakota map (`../shared/maps/nd/`) flown over the 2015 one: the views
//! change and nothing else; a map in another CRS, one that does not cover the test routes, or a
//! missing one is refused with the reason, and nothing is written.

use std::path::{Path, PathBuf};
use std::process::Command;

use indicatif::ProgressBar;
use serde_json::Value;
use tempfile::tempdir;
use uavnav::dataset::build_dataset;

use crate::bench::{bench, identity, ok, results, write_policy};
use crate::{fixture, tiny_options};

pub(crate) fn nd_map(year: &str) -> PathBuf {
    let shared = std::env::var("SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    let name = if year == "2010" { "naip_nd_2010-06-29.tif" } else { "naip_nd_2015-09-26.tif" };
    let path = shared.join("maps/nd").join(name);
    assert!(path.exists(), "{} is missing (set SHARED to the shared folder)", path.display());
    path
}

/// A policy that walks where the sha256 of its current view's PNG points: any change of a
/// pixel changes its flight.
const PIXEL_WALK: &str = r#"import hashlib, json, sys
for line in sys.stdin:
    message = json.loads(line)
    if message["type"] == "reset":
        reply = {"type": "ready"}
    elif message["type"] == "step":
        with open(message["frames"][-1]["path"], "rb") as f:
            digest = hashlib.sha256(f.read(1 << 22)).digest()
        reply = {"heading_deg": digest[0] * 360 / 256 - 180}
    else:
        break
    print(json.dumps(reply), flush=True)
"#;

/// The tiny dataset built on the 2010 map, in `dir/nd`.
fn nd_dataset(dir: &Path) -> PathBuf {
    let dataset = dir.join("nd");
    let options = uavnav::dataset::BuildOptions { map: nd_map("2010"), ..tiny_options(&dataset) };
    build_dataset(&options, &ProgressBar::hidden()).unwrap();
    dataset
}

fn flights(out: &Path) -> Value {
    identity(results(out))["flights"].clone()
}

#[test]
fn the_other_years_views_are_flown_and_nothing_else_changes() {
    let dir = tempdir().unwrap();
    let dataset = nd_dataset(dir.path());
    let other = nd_map("2015");
    let flight_map = ["--flight-map", other.to_str().unwrap()];

    // The oracle ignores the views: its flights are the same over either year.
    ok(bench(&dataset, "oracle", &dir.path().join("o10"), &[]));
    ok(bench(&dataset, "oracle", &dir.path().join("o15"), &flight_map));
    assert_eq!(flights(&dir.path().join("o10")), flights(&dir.path().join("o15")));
    let recorded = results(&dir.path().join("o15"))["dataset"].clone();
    assert_eq!(recorded["flight_map_path"], other.to_str().unwrap());
    let sha = uavnav::dataset::manifest::sha256_file(&other).unwrap().0;
    assert_eq!(recorded["flight_map_sha256"], sha.as_str());
    assert!(results(&dir.path().join("o10"))["dataset"].get("flight_map_path").is_none());

    // A policy steered by its views flies other flights over 2015, the same ones each time.
    let policy = write_policy(dir.path(), "pixel_walk.py", PIXEL_WALK);
    let model = format!("process:python3 {}", policy.display());
    ok(bench(&dataset, &model, &dir.path().join("p10"), &[]));
    ok(bench(&dataset, &model, &dir.path().join("p15"), &flight_map));
    ok(bench(&dataset, &model, &dir.path().join("p15b"), &flight_map));
    assert_ne!(flights(&dir.path().join("p10")), flights(&dir.path().join("p15")));
    assert_eq!(flights(&dir.path().join("p15")), flights(&dir.path().join("p15b")));

    // Side by side in a report, the two runs of one model are two rows, the other year's named
    // by its map, and paired flight for flight (not merged as shards of one run).
    let merged = dir.path().join("report");
    let run = Command::new(env!("CARGO_BIN_EXE_uavnav"))
        .arg("report")
        .args([dir.path().join("p10"), dir.path().join("p15")])
        .arg("--out")
        .arg(&merged)
        .output()
        .unwrap();
    let printed = ok(run);
    let name = results(&dir.path().join("p10"))["model"].as_str().unwrap().to_string();
    let over = format!("{name} over naip_nd_2015-09-26.tif");
    let table = std::fs::read_to_string(merged.join("table.md")).unwrap();
    assert!(table.lines().any(|l| l.starts_with(&format!("| {over} |"))), "{table}");
    assert!(table.lines().any(|l| l.starts_with(&format!("| {name} |"))), "{table}");
    assert!(printed.contains(&over), "{printed}");
    let comparisons = std::fs::read_to_string(merged.join("comparisons.csv")).unwrap();
    assert!(comparisons.lines().skip(1).any(|l| l.contains(&over)), "{comparisons}");
    // Each run's tracks are drawn over the year it flew over.
    let embedded_map = |label: &str| {
        // The report's folder of a run: its label and scenario, other characters as `_`.
        let folder: String = format!("{label}__tiny")
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
            .collect();
        let svg = std::fs::read_to_string(merged.join(folder).join("tracks_ideal.svg")).unwrap();
        let start = svg.find("data:image/png;base64,").expect("a map under the tracks");
        svg[start..].split('"').next().unwrap().to_string()
    };
    assert_ne!(embedded_map(&over), embedded_map(&name));
}

#[test]
fn a_flight_map_of_another_crs_or_ground_is_refused_with_the_reason() {
    let dir = tempdir().unwrap();
    let dataset = nd_dataset(dir.path());
    // The 2015 map's north-west corner only, 1 x 1 km.
    let corner = dir.path().join("corner.tif");
    let status = Command::new("gdal_translate")
        .args(["-q", "-srcwin", "0", "0", "200", "200"])
        .arg(nd_map("2015"))
        .arg(&corner)
        .status()
        .unwrap();
    assert!(status.success());
    let missing = dir.path().join("nowhere.tif");
    let cases = [
        (fixture("dc_crop_320.tif"), "its CRS is EPSG:26918, the dataset's map's is EPSG:26914"),
        (corner.clone(), "it does not cover test route"),
        (missing.clone(), "file not found"),
    ];
    for (map, reason) in cases {
        let out = dir.path().join("refused");
        let output = bench(&dataset, "oracle", &out, &["--flight-map", map.to_str().unwrap()]);
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        let named = format!("{}: cannot fly over it (--flight-map): ", map.display());
        assert!(stderr.contains(&named) && stderr.contains(reason), "{stderr}");
        assert!(!out.exists(), "nothing is written for a refused run");
    }
}
