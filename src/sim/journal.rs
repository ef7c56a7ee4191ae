//! The run journal: every finished flight appended, one JSON line each, and synced to disk
//! before the next is taken, so that a run killed at any point (a crash, `kill -9`, power loss)
//! resumes with only the missing flights. The first line is the run's identity; a journal
//! resumes only a run of the same identity, and a refusal names what differs.
//!
//! A line cut short by the crash is the flight that was being written: it is dropped and that
//! flight flown again. Any other unreadable line is corruption, and refused.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::flight::{FlightRecord, StepTiming};
use super::runner::Shard;
use super::scenario::Scenario;
use crate::adapter::sandbox::Containment;
use crate::adapter::Needs;
use crate::dataset::Split;

/// The journal's format; a journal of another format is refused.
pub const JOURNAL_FORMAT: &str = "uavnav-journal/1";

/// Why a journal cannot be written or resumed.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: line {line}: {reason}")]
    Corrupt { path: PathBuf, line: usize, reason: String },
    #[error("{path}: the journal is of another run, not resumable as this one: {differences}")]
    Mismatch { path: PathBuf, differences: String },
}

/// Everything a run's results are a function of, besides the code: what must match to resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunIdentity {
    pub format: String,
    /// `uavnav X.Y.Z`.
    pub tool: String,
    pub model: String,
    /// The sha256 of each file the model was read from: a journal of other bytes under the
    /// same name does not resume.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub model_files: BTreeMap<String, String>,
    pub needs: Needs,
    #[serde(default)]
    pub runtime: Option<String>,
    #[serde(default)]
    pub containment: Option<Containment>,
    pub scenario: Scenario,
    pub dataset_manifest_sha256: String,
    pub map_sha256: String,
    /// The map flown over instead of the dataset's (`--flight-map`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flight_map_sha256: Option<String>,
    /// The split whose routes are flown (`bench --routes`); absent for the test split.
    #[serde(default = "Split::test", skip_serializing_if = "Split::is_test")]
    pub routes: Split,
    pub shard: Shard,
}

impl RunIdentity {
    /// What differs between a journal's identity (`self`) and this run's, field by field
    /// (one level into objects, so a scenario's seed is named as `scenario.seed`).
    pub fn differences(&self, run: &RunIdentity) -> Vec<String> {
        let (Ok(old @ Value::Object(_)), Ok(new @ Value::Object(_))) =
            (serde_json::to_value(self), serde_json::to_value(run))
        else {
            return vec!["unserialisable identity".into()];
        };
        let show = |v: Option<&Value>| {
            let text = v.map_or("nothing".to_string(), Value::to_string);
            if text.len() > 80 {
                format!("{}...", &text[..text.char_indices().nth(77).map_or(text.len(), |(i, _)| i)])
            } else {
                text
            }
        };
        json_differences(&old, &new, 2)
            .into_iter()
            .map(|d| format!("{}: journal {}, this run {}", d.path, show(d.old), show(d.new)))
            .collect()
    }
}

/// One place where two JSON values differ: a dotted path of keys, and each side's value there
/// (`None` where that side lacks the key).
pub struct JsonDifference<'a> {
    pub path: String,
    pub old: Option<&'a Value>,
    pub new: Option<&'a Value>,
}

/// Where `old` and `new` differ, descending into objects present on both sides at most
/// `depth` levels.
pub fn json_differences<'a>(old: &'a Value, new: &'a Value, depth: usize) -> Vec<JsonDifference<'a>> {
    fn walk<'a>(
        path: &str,
        old: Option<&'a Value>,
        new: Option<&'a Value>,
        depth: usize,
        out: &mut Vec<JsonDifference<'a>>,
    ) {
        if old == new {
            return;
        }
        match (old, new) {
            (Some(Value::Object(a)), Some(Value::Object(b))) if depth > 0 => {
                let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
                for key in keys {
                    let inner = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
                    walk(&inner, a.get(key), b.get(key), depth - 1, out);
                }
            }
            _ => out.push(JsonDifference { path: path.to_string(), old, new }),
        }
    }
    let mut out = Vec::new();
    walk("", Some(old), Some(new), depth, &mut out);
    out
}

/// One journaled flight.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    record: FlightRecord,
    timing: StepTiming,
}

/// An open journal, appended to by the run.
pub struct Journal {
    file: File,
    path: PathBuf,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io { path: path.to_path_buf(), source }
}

/// Syncs a folder, so that a file just created in it survives power loss.
fn sync_folder(path: &Path) -> Result<(), JournalError> {
    let folder = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    File::open(folder).and_then(|f| f.sync_all()).map_err(io(folder))
}

impl Journal {
    /// Starts a journal (replacing any file at `path`) with the run's identity.
    ///
    /// # Errors
    /// The file cannot be written or synced.
    pub fn create(path: &Path, identity: &RunIdentity) -> Result<Journal, JournalError> {
        let mut file = File::create(path).map_err(io(path))?;
        let mut line = serde_json::to_string(identity).map_err(|e| JournalError::Corrupt {
            path: path.to_path_buf(),
            line: 1,
            reason: e.to_string(),
        })?;
        line.push('\n');
        file.write_all(line.as_bytes()).and_then(|_| file.sync_all()).map_err(io(path))?;
        sync_folder(path)?;
        Ok(Journal { file, path: path.to_path_buf() })
    }

    /// Opens a journal to resume it: checks its identity against `identity`, reads its
    /// flights, and cuts off a last line the crash left unfinished.
    ///
    /// # Errors
    /// No journal, one of another run (naming the differences), or a corrupt line.
    pub fn resume(
        path: &Path,
        identity: &RunIdentity,
    ) -> Result<(Journal, Vec<(FlightRecord, StepTiming)>), JournalError> {
        let mut file = OpenOptions::new().read(true).write(true).open(path).map_err(io(path))?;
        let mut reader = BufReader::new(&mut file);
        let mut kept_bytes = 0u64;
        let mut flights = Vec::new();
        let mut number = 0usize;
        let mut text = String::new();
        loop {
            text.clear();
            let read = reader.read_line(&mut text).map_err(io(path))?;
            if read == 0 {
                break;
            }
            number += 1;
            let complete = text.ends_with('\n');
            let corrupt = |reason: String| JournalError::Corrupt { path: path.to_path_buf(), line: number, reason };
            if number == 1 {
                let found: RunIdentity = serde_json::from_str(text.trim_end())
                    .map_err(|e| corrupt(format!("not a run identity ({JOURNAL_FORMAT}): {e}")))?;
                if !complete {
                    return Err(corrupt("the run identity is cut short".into()));
                }
                let differences = found.differences(identity);
                if !differences.is_empty() {
                    return Err(JournalError::Mismatch {
                        path: path.to_path_buf(),
                        differences: differences.join("; "),
                    });
                }
            } else {
                if !complete {
                    // The line being written when the run died: that flight is flown again.
                    break;
                }
                let entry: Entry = serde_json::from_str(text.trim_end())
                    .map_err(|e| corrupt(format!("not a journaled flight: {e}")))?;
                flights.push((entry.record, entry.timing));
            }
            kept_bytes += read as u64;
        }
        drop(reader);
        file.set_len(kept_bytes).map_err(io(path))?;
        file.seek(SeekFrom::End(0)).map_err(io(path))?;
        file.sync_all().map_err(io(path))?;
        Ok((Journal { file, path: path.to_path_buf() }, flights))
    }

    /// Appends one finished flight and syncs it to disk.
    ///
    /// # Errors
    /// The write or the sync failed (a full disk, a failing device).
    pub fn append(&mut self, record: &FlightRecord, timing: &StepTiming) -> Result<(), JournalError> {
        let entry = Entry { record: record.clone(), timing: *timing };
        let mut line = serde_json::to_string(&entry).map_err(|e| JournalError::Corrupt {
            path: self.path.clone(),
            line: 0,
            reason: e.to_string(),
        })?;
        line.push('\n');
        self.file.write_all(line.as_bytes()).and_then(|_| self.file.sync_data()).map_err(io(&self.path))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The flights a journal holds, for a message about it.
///
/// # Errors
/// The file cannot be read.
pub fn count_flights(path: &Path) -> Result<usize, JournalError> {
    let file = File::open(path).map_err(io(path))?;
    let lines = BufReader::new(file).split(b'\n').filter(|l| l.as_ref().is_ok_and(|l| !l.is_empty())).count();
    Ok(lines.saturating_sub(1))
}
