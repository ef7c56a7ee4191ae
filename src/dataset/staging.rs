//! The staging of a dataset's files: every command that writes a dataset (build, its shards'
//! merge, split, release, ingest) writes into a directory beside the output and renames it
//! into place only when complete, so an error or an interruption never leaves a partial
//! dataset under the output name; and the manifest entries of the files written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::manifest::{sha256_file, FileEntry};
use super::tables;
use super::{DatasetError, CARD_FILE, MANIFEST_FILE};

/// A directory beside the target that becomes the target when complete, and is removed if
/// dropped before that.
pub(crate) struct Staging {
    path: PathBuf,
    committed: bool,
}

fn sibling(target: &Path, tag: &str) -> Result<PathBuf, DatasetError> {
    let name = target.file_name().ok_or_else(|| DatasetError::Invalid {
        path: target.to_path_buf(),
        reason: "output path has no directory name".into(),
    })?;
    let parent = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    Ok(parent.join(format!(".{}.{tag}-{}", name.to_string_lossy(), std::process::id())))
}

impl Staging {
    /// Creates the staging directory of `target`, removing stale ones of builds that died.
    pub(crate) fn create(target: &Path) -> Result<Staging, DatasetError> {
        let path = sibling(target, "partial")?;
        let parent = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        std::fs::create_dir_all(&parent).map_err(DatasetError::io(&parent))?;
        remove_stale_siblings(target, &parent);
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(DatasetError::io(&path))?;
        }
        std::fs::create_dir(&path).map_err(DatasetError::io(&path))?;
        Ok(Staging { path, committed: false })
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Moves the staging directory to `target`; an existing target is replaced only with
    /// `overwrite`, and is kept until the new one is in place.
    pub(crate) fn commit(mut self, target: &Path, overwrite: bool) -> Result<(), DatasetError> {
        if target.exists() {
            if !overwrite {
                return Err(DatasetError::OutputExists { path: target.to_path_buf() });
            }
            let old = sibling(target, "old")?;
            std::fs::rename(target, &old).map_err(DatasetError::io(target))?;
            if let Err(e) = std::fs::rename(&self.path, target) {
                // Put the old dataset back before reporting.
                let _ = std::fs::rename(&old, target);
                return Err(DatasetError::Io { path: target.to_path_buf(), source: e });
            }
            std::fs::remove_dir_all(&old).map_err(DatasetError::io(&old))?;
        } else {
            std::fs::rename(&self.path, target).map_err(DatasetError::io(target))?;
        }
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Removes `.NAME.partial-PID` / `.NAME.old-PID` siblings whose process is gone.
fn remove_stale_siblings(target: &Path, parent: &Path) {
    let Some(name) = target.file_name().map(|n| n.to_string_lossy().to_string()) else { return };
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().to_string();
        for tag in ["partial", "old"] {
            let prefix = format!(".{name}.{tag}-");
            if let Some(pid) = file_name.strip_prefix(&prefix).and_then(|p| p.parse::<u32>().ok()) {
                let alive = Path::new(&format!("/proc/{pid}")).exists();
                if !alive || pid == std::process::id() {
                    let _ = std::fs::remove_dir_all(entry.path());
                }
            }
        }
    }
}

/// Manifest entries (sha256, size, rows) of every file in a dataset directory but the
/// manifest; `known` entries are taken as given instead of re-reading the file.
pub(crate) fn file_entries_with(
    dir: &Path,
    known: &BTreeMap<String, FileEntry>,
) -> Result<BTreeMap<String, FileEntry>, DatasetError> {
    let mut entries = BTreeMap::new();
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(DatasetError::io(dir))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n != MANIFEST_FILE && n != CARD_FILE)
        .collect();
    names.sort();
    for name in names {
        if let Some(entry) = known.get(&name) {
            entries.insert(name, entry.clone());
            continue;
        }
        let path = dir.join(&name);
        let (sha256, bytes) = sha256_file(&path)?;
        let rows = if name.ends_with(".parquet") { Some(tables::row_count(&path)?) } else { None };
        entries.insert(name, FileEntry { sha256, bytes, rows });
    }
    Ok(entries)
}
