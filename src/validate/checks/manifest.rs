//! V001: the manifest names every file with its sha256, size and row count, and the files match.

use crate::dataset::manifest::sha256_file;
use crate::dataset::schema::SCHEMA_VERSION;
use crate::dataset::{frames_file, tables, Split, CARD_FILE, CLASSES_FILE, MANIFEST_FILE, ROUTES_FILE};
use crate::validate::{Check, Context, Outcome};

pub struct ManifestMatchesFiles;

impl Check for ManifestMatchesFiles {
    fn code(&self) -> &'static str {
        "V001"
    }
    fn name(&self) -> &'static str {
        "manifest"
    }
    fn run(&self, context: &Context) -> Outcome {
        let manifest = match &context.manifest {
            Ok(m) => m,
            Err(e) => return Outcome::Fail(format!("{MANIFEST_FILE}: {e}"), vec![format!("{MANIFEST_FILE}: {e}")]),
        };
        let mut offenders = Vec::new();
        if manifest.schema_version != SCHEMA_VERSION {
            offenders.push(format!(
                "{MANIFEST_FILE}: schema_version {} (this build reads {SCHEMA_VERSION})",
                manifest.schema_version
            ));
        }
        for name in [ROUTES_FILE, CLASSES_FILE] {
            if !manifest.files.contains_key(name) {
                offenders.push(format!("{MANIFEST_FILE}: does not list {name}"));
            }
        }
        // One frames file per split that has frames, with as many rows as the counts say.
        for (split, count) in [(Split::Train, manifest.counts.train_frames), (Split::Test, manifest.counts.test_frames)]
        {
            let name = frames_file(split);
            match manifest.files.get(&name) {
                None if count > 0 => offenders.push(format!(
                    "{MANIFEST_FILE}: counts.{}_frames is {count} but it does not list {name}",
                    split.as_str()
                )),
                Some(entry) if entry.rows != Some(count) => offenders.push(format!(
                    "{MANIFEST_FILE}: counts.{}_frames {count} disagrees with the {name} entry ({} rows)",
                    split.as_str(),
                    entry.rows.map_or("no".to_string(), |r| r.to_string())
                )),
                _ => {}
            }
        }
        for (name, entry) in &manifest.files {
            let path = context.dir.join(name);
            match sha256_file(&path) {
                Err(e) => offenders.push(format!("{name}: {e}")),
                Ok((sha256, bytes)) => {
                    if bytes != entry.bytes {
                        offenders.push(format!("{name}: {bytes} bytes, manifest says {}", entry.bytes));
                    }
                    if sha256 != entry.sha256 {
                        offenders.push(format!("{name}: sha256 {sha256}, manifest says {}", entry.sha256));
                    }
                    if let Some(rows) = entry.rows {
                        match tables::row_count(&path) {
                            Ok(n) if n != rows => offenders.push(format!("{name}: {n} rows, manifest says {rows}")),
                            Ok(_) => {}
                            Err(e) => offenders.push(format!("{name}: {e}")),
                        }
                    }
                }
            }
        }
        if let Ok(entries) = std::fs::read_dir(&context.dir) {
            let mut extra: Vec<String> = entries
                .flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n != MANIFEST_FILE && n != CARD_FILE && !manifest.files.contains_key(n))
                .collect();
            extra.sort();
            offenders.extend(extra.into_iter().map(|n| format!("{n}: not listed in {MANIFEST_FILE}")));
        }
        if manifest.counts.train_frames + manifest.counts.test_frames != manifest.counts.frames {
            offenders.push(format!(
                "{MANIFEST_FILE}: counts.frames {} is not train {} + test {}",
                manifest.counts.frames, manifest.counts.train_frames, manifest.counts.test_frames
            ));
        }
        let release = manifest.release_of.as_ref().map_or(String::new(), |r| {
            format!(
                "; a release of manifest {} ({} split, {} test routes withheld)",
                &r.manifest_sha256[..r.manifest_sha256.len().min(12)],
                r.splits.join(", "),
                r.withheld_routes
            )
        });
        if manifest.release_of.is_some() && manifest.counts.test_frames != 0 {
            offenders.push(format!(
                "{MANIFEST_FILE}: a release with {} test frames (a release holds the train split only)",
                manifest.counts.test_frames
            ));
        }
        crate::validate::conclude(
            offenders,
            format!(
                "{} files match sha256, size and rows; schema {}{release}",
                manifest.files.len(),
                manifest.schema_version
            ),
            "mismatch(es) between manifest and files",
        )
    }
}
