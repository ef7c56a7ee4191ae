//! The dataset card: `README.md` beside the tables, a Hugging Face card whose YAML header maps
//! each split to its frames file, so `datasets.load_dataset(FOLDER)` loads the folder as it is
//! and a hub takes it unchanged. The header is derived from the manifest alone, every time the
//! manifest is written, and `validate` (V012) regenerates it and compares line by line. The
//! prose under the header is the maintainer's to edit.

use std::path::Path;

use super::manifest::Manifest;
use super::split::SplitRule;
use super::{frames_file, tables, DatasetError, Split, CARD_FILE, CLASSES_FILE, PREVIEW_FILE, ROUTES_FILE};

/// Name of the split of the routes and classes configs: those tables cover both splits
/// (their `split` column says which route is which) and are loaded whole.
pub const WHOLE_TABLE_SPLIT: &str = "full";

/// Licences of maps known by sha256, for datasets built without `--map-licence`.
const KNOWN_MAPS: &[(&str, &str)] = &[
    // data/maps/DC_rgb.tif: USDA NAIP, College Park MD (../shared/spec/DATA.md).
    ("5885f2b6e849f6108a9ea295452aa615a08ea769e8e88fa3e9dd96c2ef58f637", "public-domain"),
];

/// Licence identifiers the Hugging Face hub knows, of those a map may carry; any other is
/// written as `license: other` with its name.
const HUB_LICENCES: &[&str] =
    &["cc0-1.0", "cc-by-4.0", "cc-by-sa-4.0", "cc-by-nc-4.0", "odbl", "odc-by", "pddl", "etalab-2.0", "ogl-uk-3.0"];

/// The licence recorded for a map of this sha256 when none is given.
pub fn known_licence(sha256: &str) -> Option<String> {
    KNOWN_MAPS.iter().find(|(sha, _)| *sha == sha256).map(|(_, licence)| (*licence).to_string())
}

/// Checks a licence name given on the command line: a lower-case identifier.
///
/// # Errors
/// Empty, or characters other than `a-z 0-9 . - _`.
pub fn check_licence(licence: &str) -> Result<(), DatasetError> {
    let fine = !licence.is_empty()
        && licence.len() <= 64
        && licence.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || ".-_".contains(c));
    if fine {
        Ok(())
    } else {
        Err(DatasetError::Invalid {
            path: "--map-licence".into(),
            reason: format!("`{licence}`: use a lower-case identifier such as cc-by-4.0, odbl or public-domain"),
        })
    }
}

fn size_category(frames: u64) -> &'static str {
    match frames {
        0..1_000 => "n<1K",
        1_000..10_000 => "1K<n<10K",
        10_000..100_000 => "10K<n<100K",
        100_000..1_000_000 => "100K<n<1M",
        _ => "1M<n<10M",
    }
}

/// The splits of the frames table the manifest lists a file for, with their row counts.
fn frame_splits(manifest: &Manifest) -> Vec<(Split, u64)> {
    Split::ALL.iter().filter_map(|s| manifest.files.get(&frames_file(*s)).map(|f| (*s, f.rows.unwrap_or(0)))).collect()
}

/// `train 3968, test 902`: the frames rows per split the card declares.
pub fn split_summary(manifest: &Manifest) -> String {
    let parts: Vec<String> = frame_splits(manifest).iter().map(|(s, n)| format!("{} {n}", s.as_str())).collect();
    parts.join(", ")
}

/// The Hugging Face `dtype` of a frames column.
fn hub_dtype(data_type: &arrow_schema::DataType) -> &'static str {
    use arrow_schema::DataType;
    match data_type {
        DataType::Struct(_) => "image",
        DataType::Int32 => "int32",
        DataType::Int64 => "int64",
        DataType::Float64 => "float64",
        DataType::Boolean => "bool",
        _ => "string",
    }
}

/// The YAML header (between and including the `---` lines) the manifest implies.
pub fn header(manifest: &Manifest) -> String {
    let mut y = String::from("---\n");
    y += &format!("pretty_name: {}\n", yaml_string(&pretty_name(manifest)));
    match manifest.source_map.licence.as_deref() {
        None => y += "license: unknown\n",
        Some(l) if HUB_LICENCES.contains(&l) => y += &format!("license: {l}\n"),
        Some(l) => y += &format!("license: other\nlicense_name: {l}\n"),
    }
    y += "task_categories:\n- image-classification\n";
    y += "tags:\n- uav\n- gnss-denied\n- visual-navigation\n- aerial-imagery\n";
    y += &format!("size_categories:\n- {}\n", size_category(manifest.counts.frames));
    y += "configs:\n- config_name: frames\n  default: true\n  data_files:\n";
    let splits = frame_splits(manifest);
    for (split, _) in &splits {
        y += &format!("  - split: {}\n    path: {}\n", split.as_str(), frames_file(*split));
    }
    for (config, file) in [("routes", ROUTES_FILE), ("classes", CLASSES_FILE)] {
        y += &format!("- config_name: {config}\n  data_files:\n  - split: {WHOLE_TABLE_SPLIT}\n    path: {file}\n");
    }
    y += "dataset_info:\n- config_name: frames\n  features:\n";
    for field in tables::frames_schema().fields() {
        y += &format!("  - name: {}\n    dtype: {}\n", field.name(), hub_dtype(field.data_type()));
    }
    y += "---\n";
    y
}

/// The source map's file name (the card shows no machine's folders).
fn map_file_name(manifest: &Manifest) -> String {
    let path = &manifest.source_map.path;
    Path::new(path).file_name().map_or_else(|| path.clone(), |n| n.to_string_lossy().into_owned())
}

fn pretty_name(manifest: &Manifest) -> String {
    let map = map_file_name(manifest);
    let release = if manifest.release_of.is_some() { ", participants' release" } else { "" };
    format!("UAV navigation routes over {map} (preset {}{release})", manifest.preset.name)
}

/// A YAML scalar in double quotes.
fn yaml_string(text: &str) -> String {
    serde_json::Value::String(text.to_string()).to_string()
}

fn split_rule(rule: &SplitRule) -> String {
    match rule {
        SplitRule::Paper => "the paper's: every fifth base route (base route id % 5 == 0) is test".into(),
        SplitRule::Random { test_fraction, seed } => {
            format!("random: a share {test_fraction} of the base routes is test (seed {seed})")
        }
        SplitRule::Spatial { test_fraction, seed } => format!(
            "spatial hold-out: the share {test_fraction} of base routes furthest along a seeded direction is test \
             (seed {seed})"
        ),
    }
}

/// The whole card: the header, then a description of the dataset from its manifest.
pub fn render(manifest: &Manifest) -> String {
    let m = manifest;
    let map = &m.source_map;
    let mut t = header(m);
    t += &format!("\n# {}\n\n", pretty_name(m));
    t += "Frames a downward camera sees along planned routes over one orthophoto, each labelled with its \
          position, its position class and the heading towards the route's next class: the layout of the \
          UAV_AR368 dataset of \"Angle Robustness UAV Navigation in GNSS-Denied Scenarios\" (AAAI 2024).\n\n";
    t += &format!(
        "Built by {} {} with preset `{}`, seed {}; `manifest.json` records the sha256, size and rows of every \
         file, and `uavnav validate` checks them.\n\n",
        m.tool.name, m.tool.version, m.preset.name, m.seed
    );
    if let Some(release) = &m.release_of {
        t += &format!(
            "This is a participants' release: it holds the {} split only; {} test routes ({} frames) are \
             withheld.\n\n",
            release.splits.join(", "),
            release.withheld_routes,
            release.withheld_frames
        );
    }
    t += "| | |\n|---|---|\n";
    t += &format!("| routes | {} |\n", m.counts.routes);
    t +=
        &format!("| frames | {} (train {}, test {}) |\n", m.counts.frames, m.counts.train_frames, m.counts.test_frames);
    t += &format!("| position classes | {} |\n", m.counts.classes);
    t += &format!("| images | {} x {} {} |\n", m.image.width_px, m.image.height_px, m.image.format.to_uppercase());
    t += &format!("| augmentations | {} |\n", m.augmentations.join(", "));
    t += &format!("| split | {} |\n\n", split_rule(&m.split));
    t += &format!(
        "## Source map\n\n`{}`, sha256 `{}`, {} x {} px at {:.2} m/px, CRS {}. Licence: {}.\n\n",
        map_file_name(m),
        map.sha256,
        map.width_px,
        map.height_px,
        map.metres_per_pixel,
        map.crs_code.as_deref().unwrap_or(&map.crs_name),
        map.licence.as_deref().unwrap_or("unknown (not recorded at build time)")
    );
    t += "## Loading\n\n```python\nfrom datasets import load_dataset\n\n";
    t += "frames = load_dataset(\"path/to/this/folder\")  # the frames config: train and test, PIL images\n";
    t += &format!("routes = load_dataset(\"path/to/this/folder\", \"routes\")[\"{WHOLE_TABLE_SPLIT}\"]\n");
    t += &format!("classes = load_dataset(\"path/to/this/folder\", \"classes\")[\"{WHOLE_TABLE_SPLIT}\"]\n```\n\n");
    t += "The routes and classes tables cover both splits; a route's `split` column says which it is in. The \
          column meanings are the published schemas (`schemas/v1/` of uavnav).\n\n";
    if m.files.contains_key(PREVIEW_FILE) {
        t += &format!("![The routes over the map]({PREVIEW_FILE})\n");
    }
    t
}

/// Writes the card of `manifest` into a dataset directory.
///
/// # Errors
/// I/O failure.
pub fn write(dir: &Path, manifest: &Manifest) -> Result<(), DatasetError> {
    let path = dir.join(CARD_FILE);
    std::fs::write(&path, render(manifest)).map_err(DatasetError::io(&path))
}

/// How the card in `dir` departs from what `manifest` implies: empty when its header is the
/// one the manifest gives.
pub fn differences(dir: &Path, manifest: &Manifest) -> Vec<String> {
    let path = dir.join(CARD_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) => return vec![format!("{CARD_FILE}: {e}")],
    };
    let expected = header(manifest);
    let expected: Vec<&str> = expected.lines().collect();
    let found: Vec<&str> = text.lines().take(expected.len()).collect();
    for (i, want) in expected.iter().enumerate() {
        let got = found.get(i).copied();
        if got != Some(*want) {
            return vec![format!(
                "{CARD_FILE} line {}: {}, the manifest gives `{want}`",
                i + 1,
                got.map_or("the header ends early".to_string(), |g| format!("`{g}`"))
            )];
        }
    }
    Vec::new()
}
