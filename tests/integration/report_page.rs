//! The leaderboard page (`report --html`), opened in headless Chromium as a reader would: it
//! must render its tables, with intervals, and every plot it shows.

use std::path::Path;
use std::process::Command;

use tempfile::tempdir;

use crate::bench::{bench, ok, uavnav};
use crate::browser::chromium;
use crate::build_tiny;

/// Runs headless Chromium on a page with a fresh profile; returns its stdout.
fn headless(page: &Path, profile: &Path, extra: &[&str]) -> String {
    let output = Command::new(chromium())
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=20000"])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    String::from_utf8_lossy(&output.stdout).into_owned()
}

#[test]
fn the_leaderboard_page_renders_its_tables_and_every_plot_in_headless_chromium() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let (oracle, dr) = (dir.path().join("oracle"), dir.path().join("dr"));
    ok(bench(&dataset, "oracle", &oracle, &[]));
    ok(bench(&dataset, "dead-reckoning", &dr, &[]));
    let site = dir.path().join("site");
    let text = ok(uavnav().arg("report").arg(&oracle).arg(&dr).arg("--html").arg(&site).output().unwrap());
    assert!(text.contains("index.html"), "{text}");
    let page = site.join("index.html");

    let dom = headless(&page, &dir.path().join("profile1"), &["--dump-dom"]);
    // 2 runs x (1 route-error plot + 4 sets of tracks), every one decoded by the browser.
    assert!(dom.contains("data-images-loaded=\"10/10\""), "{}", &dom[dom.find("<body").unwrap_or(0)..][..300]);
    let board = &dom[dom.find("id=\"leaderboard\"").unwrap()..];
    let board = &board[..board.find("</table>").unwrap()];
    assert_eq!(board.matches("<tr>").count(), 3, "{board}");
    assert!(board.contains(">oracle<") && board.contains(">dead-reckoning<"), "{board}");
    assert!(board.contains("class=\"ci\">["), "{board}");
    assert!(dom.contains("id=\"differences\""));
    for plot in ["route_error.svg", "tracks_ideal.svg", "tracks_combined.svg"] {
        assert!(dom.contains(plot), "{plot}");
    }

    // The screenshot is the page drawn, not a blank window.
    let shot = dir.path().join("page.png");
    headless(
        &page,
        &dir.path().join("profile2"),
        &["--window-size=1400,2400", &format!("--screenshot={}", shot.display())],
    );
    let image = image::open(&shot).unwrap().to_rgb8();
    assert_eq!((image.width(), image.height()), (1400, 2400));
    let colours: std::collections::BTreeSet<[u8; 3]> = image.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 50, "{} colours", colours.len());
}

/// A copy of the run in `from` named `label`, in `dir`.
fn relabelled(from: &Path, label: &str, dir: &Path) -> std::path::PathBuf {
    let mut value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(from.join("results.json")).unwrap()).unwrap();
    value["model"] = serde_json::Value::String(label.into());
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("results.json"), serde_json::to_vec(&value).unwrap()).unwrap();
    dir.to_path_buf()
}

/// The (A, B) names of each row of the page's paired-differences table.
fn pairs_of(page: &str) -> Vec<(String, String)> {
    let table = &page[page.find("id=\"differences\"").unwrap()..];
    let table = &table[..table.find("</table>").unwrap()];
    table
        .split("<tr><td>")
        .skip(1)
        .map(|row| {
            let a = &row[..row.find("</td>").unwrap()];
            let rest = &row[row.find("class=\"name\">").unwrap() + "class=\"name\">".len()..];
            (a.to_string(), rest[..rest.find("</td>").unwrap()].to_string())
        })
        .collect()
}

#[test]
fn a_boards_pairs_are_each_entry_against_the_one_above_and_the_baselines_with_every_pair_linked() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let (oracle, weak) = (dir.path().join("oracle"), dir.path().join("weak"));
    ok(bench(&dataset, "oracle", &oracle, &[]));
    // An untrained angle model: it arrives less often than the oracle.
    let untrained = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/onnx/angle_tiny.onnx");
    ok(bench(&dataset, &format!("onnx:{}", untrained.display()), &weak, &[]));
    // Three entries (two oracles tie: the order given breaks it) and one baseline.
    let a = relabelled(&oracle, "A", &dir.path().join("a"));
    let b = relabelled(&weak, "B", &dir.path().join("b"));
    let c = relabelled(&oracle, "C", &dir.path().join("c"));
    let base = relabelled(&weak, "BASE", &dir.path().join("base"));
    let site = dir.path().join("site");
    ok(uavnav()
        .arg("report")
        .args([&a, &b, &c])
        .arg("--baseline")
        .arg(&base)
        .args(["--pairs", "board", "--html"])
        .arg(&site)
        .output()
        .unwrap());
    let page = std::fs::read_to_string(site.join("index.html")).unwrap();
    // Ranked A, C, B: each against the one above, then each against the baseline; 4 rates each.
    let expected: Vec<(&str, &str)> = [("A", "C"), ("C", "B"), ("A", "BASE"), ("C", "BASE"), ("B", "BASE")]
        .iter()
        .flat_map(|&p| std::iter::repeat_n(p, 4))
        .collect();
    let shown = pairs_of(&page);
    assert_eq!(shown.iter().map(|(x, y)| (x.as_str(), y.as_str())).collect::<Vec<_>>(), expected);
    assert!(page.contains("class=\"baseline\"><td>-</td>") && page.contains("BASE</a> (baseline)"), "{page}");
    assert!(page.contains("every pair (24 rows) is on <a href=\"differences.html\">"), "{page}");
    let every = std::fs::read_to_string(site.join("differences.html")).unwrap();
    assert_eq!(pairs_of(&every).len(), 6 * 4);
    let csv = std::fs::read_to_string(site.join("comparisons.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 6 * 4, "{csv}");
    // Without --pairs board: every pair on the page, and no page of its own.
    let all = dir.path().join("all");
    ok(uavnav()
        .arg("report")
        .args([&a, &b, &c])
        .arg("--baseline")
        .arg(&base)
        .arg("--html")
        .arg(&all)
        .output()
        .unwrap());
    assert_eq!(pairs_of(&std::fs::read_to_string(all.join("index.html")).unwrap()).len(), 6 * 4);
    assert!(!all.join("differences.html").exists());
}
