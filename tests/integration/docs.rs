//! The README and `docs/` quote measured figures only from `docs/results/`, the files that
//! the benchmark scripts write (`benchmark/publish.sh`). A quote is a block
//!
//! ```text
//! <!-- results docs/results/NAME.md table 2 -->
//! ...the second Markdown table of that file, verbatim...
//! <!-- /results -->
//! ```
//!
//! (`code N` quotes the Nth fenced block instead). This test fails when a quote differs from
//! its file, so a rerun of a benchmark cannot leave stale figures behind. Run it with
//! `UAVNAV_BLESS=1` to rewrite the quotes from the files.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The `n`th (1-based) Markdown table or fenced code block of `text`.
fn nth_part(text: &str, kind: &str, n: usize) -> Option<String> {
    let mut parts: Vec<Vec<&str>> = Vec::new();
    let mut current: Option<Vec<&str>> = None;
    let mut in_fence = false;
    for line in text.lines() {
        match kind {
            "table" => {
                if line.starts_with("```") {
                    in_fence = !in_fence;
                }
                if !in_fence && line.starts_with('|') {
                    current.get_or_insert_with(Vec::new).push(line);
                } else if let Some(part) = current.take() {
                    parts.push(part);
                }
            }
            "code" => {
                if line.starts_with("```") {
                    match current.take() {
                        Some(mut part) => {
                            part.push(line);
                            parts.push(part);
                        }
                        None => current = Some(vec![line]),
                    }
                } else if let Some(part) = current.as_mut() {
                    part.push(line);
                }
            }
            _ => return None,
        }
    }
    if kind == "table" {
        if let Some(part) = current.take() {
            parts.push(part);
        }
    }
    parts.get(n.checked_sub(1)?).map(|p| p.join("\n"))
}

/// A quote: the line range of its body in the quoting file, and what it names.
struct Quote {
    body_start: usize,
    body_end: usize,
    source: String,
    kind: String,
    n: usize,
}

fn quotes(text: &str) -> Result<Vec<Quote>, String> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        if let Some(spec) = lines[i].trim().strip_prefix("<!-- results ").and_then(|s| s.strip_suffix("-->")) {
            let words: Vec<&str> = spec.split_whitespace().collect();
            let [source, kind, n] = words[..] else {
                return Err(format!("line {}: expected `<!-- results FILE table|code N -->`", i + 1));
            };
            let n: usize = n.parse().map_err(|_| format!("line {}: {n:?} is not a number", i + 1))?;
            let end = (i + 1..lines.len())
                .find(|&j| lines[j].trim() == "<!-- /results -->")
                .ok_or(format!("line {}: the quote of {source} has no `<!-- /results -->`", i + 1))?;
            out.push(Quote { body_start: i + 1, body_end: end, source: source.into(), kind: kind.into(), n });
            i = end;
        }
        i += 1;
    }
    Ok(out)
}

fn markdown_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md"), root().join("ARCHITECTURE.md")];
    if let Ok(entries) = std::fs::read_dir(root().join("docs")) {
        let mut pages: Vec<PathBuf> =
            entries.map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "md")).collect();
        pages.sort();
        files.extend(pages);
    }
    files
}

fn relative(path: &Path) -> String {
    path.strip_prefix(root()).unwrap_or(path).display().to_string()
}

#[test]
fn quoted_results_equal_their_files() {
    let bless = std::env::var_os("UAVNAV_BLESS").is_some();
    let mut problems = Vec::new();
    let mut quoted = 0;
    for file in markdown_files() {
        let text = std::fs::read_to_string(&file).unwrap();
        let found = match quotes(&text) {
            Ok(found) => found,
            Err(e) => {
                problems.push(format!("{}: {e}", relative(&file)));
                continue;
            }
        };
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        // From the last quote up, so earlier line numbers stay valid while rewriting.
        for quote in found.iter().rev() {
            quoted += 1;
            let source = root().join(&quote.source);
            let Ok(source_text) = std::fs::read_to_string(&source) else {
                problems.push(format!("{}: quotes {}, which does not exist", relative(&file), quote.source));
                continue;
            };
            let Some(expected) = nth_part(&source_text, &quote.kind, quote.n) else {
                problems.push(format!("{}: {} has no {} {}", relative(&file), quote.source, quote.kind, quote.n));
                continue;
            };
            let actual = lines[quote.body_start..quote.body_end].join("\n");
            if actual.trim() != expected.trim() {
                if bless {
                    lines.splice(quote.body_start..quote.body_end, expected.lines().map(String::from));
                } else {
                    problems.push(format!(
                        "{}: line {}: the quote of {} {} {} differs from the file (rerun with UAVNAV_BLESS=1)",
                        relative(&file),
                        quote.body_start,
                        quote.source,
                        quote.kind,
                        quote.n
                    ));
                }
            }
        }
        if bless {
            std::fs::write(&file, lines.join("\n") + "\n").unwrap();
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(quoted > 0, "no results quoted anywhere");
}

#[test]
fn every_published_result_says_where_it_came_from() {
    let dir = root().join("docs/results");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.retain(|p| p.extension().is_some_and(|e| e == "md") && !p.ends_with("README.md"));
    assert!(!files.is_empty());
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        for field in ["- command: `", "- commit: `", "- machine: ", "- date: "] {
            assert!(text.contains(field), "{}: no `{field}` line", relative(&file));
        }
        assert!(text.starts_with("<!-- Generated by "), "{}: not generated by a benchmark script", relative(&file));
    }
}

#[test]
fn the_front_page_stays_short() {
    let lines = std::fs::read_to_string(root().join("README.md")).unwrap().lines().count();
    assert!(lines <= 220, "README.md has {lines} lines; move the detail to docs/");
}

#[test]
fn a_stale_quote_is_caught() {
    let source = "intro\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\ntext\n\n| c |\n|---|\n| 3 |\n";
    assert_eq!(nth_part(source, "table", 2).as_deref(), Some("| c |\n|---|\n| 3 |"));
    assert_eq!(nth_part(source, "table", 3), None);
    let code = "x\n```\nline\n```\n";
    assert_eq!(nth_part(code, "code", 1).as_deref(), Some("```\nline\n```"));
    let page = "a\n<!-- results docs/results/x.md table 2 -->\n| c |\n<!-- /results -->\n";
    let found = quotes(page).unwrap();
    assert_eq!((found[0].body_start, found[0].body_end, found[0].n), (2, 3, 2));
    assert!(quotes("<!-- results x.md table 1 -->\n| a |\n").is_err());
}

/// A page's body: what follows the header `publish` writes (up to its `- wall time` line).
fn body(page: &str) -> Option<&str> {
    let start = page.find("\n- wall time: ")?;
    let end = page[start + 1..].find("\n\n")? + start + 3;
    Some(&page[end..])
}

/// The DAgger summaries are computed from the per-seed pages beside them
/// (`benchmark/dagger_seeds.py`); a seed's page republished without its summary would leave the
/// README quoting stale means, so the summary must be what the script prints from those pages now.
#[test]
fn each_dagger_summary_is_computed_from_the_seed_pages_beside_it() {
    let dir = root().join("docs/results");
    let mut summaries: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.extension().is_some_and(|e| e == "md")
                && std::fs::read_to_string(p).unwrap().contains("- command: `SUMMARY_ONLY=1 ")
        })
        .collect();
    summaries.sort();
    assert!(!summaries.is_empty(), "no DAgger summary in docs/results");
    for summary in summaries {
        let prefix = summary.with_extension("");
        let page = std::fs::read_to_string(&summary).unwrap();
        // A summary of a named commit's pages (`COMMIT=...` in its command) is recomputed from those.
        let commit = page.split(" COMMIT=").nth(1).and_then(|rest| rest.split_whitespace().next());
        let output = std::process::Command::new("python3")
            .arg(root().join("benchmark/dagger_seeds.py"))
            .arg(&prefix)
            .args(commit.map(|c| ["--commit", c]).into_iter().flatten())
            .output()
            .unwrap();
        assert!(output.status.success(), "{}: {}", relative(&summary), String::from_utf8_lossy(&output.stderr));
        let printed = String::from_utf8(output.stdout).unwrap();
        assert_eq!(
            body(&page),
            Some(format!("{}\n", printed.trim_end()).as_str()),
            "{}: differs from what benchmark/dagger_seeds.py computes from its seed pages; rerun \
             SUMMARY_ONLY=1 bash benchmark/dagger.sh with its PRESET and SCENARIO",
            relative(&summary)
        );
    }
}
