//! The leaderboard page (`report --html`), opened in headless Chromium as a reader would: it
//! must render its tables, with intervals, and every plot it shows.

use std::path::{Path, PathBuf};
use std::process::Command;

use tempfile::tempdir;

use crate::bench::{bench, ok, uavnav};
use crate::build_tiny;

fn chromium() -> PathBuf {
    for name in ["chromium", "chromium-browser", "google-chrome"] {
        for dir in std::env::var("PATH").unwrap_or_default().split(':') {
            let path = Path::new(dir).join(name);
            if path.is_file() {
                return path;
            }
        }
    }
    panic!("no chromium on PATH: scripts/setup.sh installs the Debian package `chromium`");
}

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
