//! V001: the manifest names every file with its sha256, size and row count, and the files match.

use crate::dataset::manifest::sha256_file;
use crate::dataset::schema::{Table, SCHEMA_VERSION};
use crate::dataset::{tables, MANIFEST_FILE};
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
        for table in Table::ALL {
            if !manifest.files.contains_key(table.file_name()) {
                offenders.push(format!("{MANIFEST_FILE}: does not list {}", table.file_name()));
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
                .filter(|n| n != MANIFEST_FILE && !manifest.files.contains_key(n))
                .collect();
            extra.sort();
            offenders.extend(extra.into_iter().map(|n| format!("{n}: not listed in {MANIFEST_FILE}")));
        }
        let frame_rows = manifest.files.get(Table::Frames.file_name()).and_then(|f| f.rows);
        if frame_rows.is_some_and(|rows| rows != manifest.counts.frames) {
            offenders.push(format!(
                "{MANIFEST_FILE}: counts.frames {} disagrees with the frames table entry",
                manifest.counts.frames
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
