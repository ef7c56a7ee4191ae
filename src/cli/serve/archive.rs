//! `process:` submissions: a gzipped tar of a program and its `policy.toml`, which names the
//! command that runs it (`command = "python3 policy.py"`). The archive is untrusted: every
//! member must be a plain file or folder at a relative path inside it, and the count and the
//! unpacked size are bounded, before anything of it is stored; it is unpacked once, into a
//! folder of its own, when it is first evaluated. Its command's words that name one of its files
//! become that file's path there, so the sandbox shows the policy its own folder and nothing
//! else of the host.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

/// The file of an archive that names its command.
pub const POLICY_FILE: &str = "policy.toml";
/// Members an archive may hold.
const MAX_MEMBERS: usize = 10_000;

/// What `policy.toml` says.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PolicyToml {
    /// The command, words separated by spaces, run from the archive's folder.
    command: String,
}

/// A checked archive: its command, as written, and its members' paths.
#[derive(Debug, Clone, PartialEq)]
pub struct Program {
    pub command: Vec<String>,
    pub files: Vec<String>,
}

/// Whether the first bytes of a file are gzip's.
pub fn is_gzip(path: &Path) -> bool {
    let mut magic = [0u8; 2];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut magic)).is_ok() && magic == [0x1f, 0x8b]
}

/// A member's path, if it is a plain relative one.
fn member_path(raw: &Path) -> Option<String> {
    let mut parts = Vec::new();
    for part in raw.components() {
        match part {
            Component::Normal(p) => parts.push(p.to_str()?.to_string()),
            Component::CurDir => {}
            _ => return None,
        }
    }
    let joined = parts.join("/");
    (!joined.is_empty() && joined.len() <= 240).then_some(joined)
}

/// Reads the archive at `path` through, checking every member, and writes the files under
/// `into` when it is given. At most `max_bytes` unpacked.
fn walk(path: &Path, max_bytes: u64, into: Option<&Path>) -> Result<Program> {
    let file = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let mut archive = tar::Archive::new(flate2::read::GzDecoder::new(file));
    let (mut files, mut total, mut policy) = (Vec::new(), 0u64, None);
    let entries = archive.entries().context("not a gzipped tar archive")?;
    for (index, entry) in entries.enumerate() {
        let mut entry = entry.context("a broken tar archive")?;
        if index >= MAX_MEMBERS {
            bail!("more than {MAX_MEMBERS} members");
        }
        let raw = entry.path().context("a member with an unreadable path")?.into_owned();
        let name = member_path(&raw).with_context(|| {
            format!("member {:?}: a relative path inside the archive is expected (no /, .. or links)", raw.display())
        })?;
        let kind = entry.header().entry_type();
        if kind.is_dir() {
            if let Some(root) = into {
                std::fs::create_dir_all(root.join(&name))?;
            }
            continue;
        }
        if !kind.is_file() {
            bail!("member {name:?}: only plain files and folders are taken ({kind:?})");
        }
        let size = entry.size();
        total += size;
        if total > max_bytes {
            bail!("more than {} MiB unpacked", max_bytes / (1024 * 1024));
        }
        let executable = entry.header().mode().unwrap_or(0o644) & 0o111 != 0;
        let mut bytes = Vec::new();
        // Bounded by the size checked above; a member that says less and holds more is cut off.
        (&mut entry).take(size).read_to_end(&mut bytes).with_context(|| format!("member {name:?}"))?;
        if name == POLICY_FILE {
            let text = std::str::from_utf8(&bytes).context("policy.toml is not UTF-8")?;
            let parsed: PolicyToml = toml::from_str(text).context("policy.toml: expected command = \"...\"")?;
            policy = Some(parsed.command);
        }
        if let Some(root) = into {
            let out = root.join(&name);
            if let Some(parent) = out.parent() {
                std::fs::create_dir_all(parent)?;
            }
            std::fs::write(&out, &bytes).with_context(|| format!("{}", out.display()))?;
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&out, std::fs::Permissions::from_mode(if executable { 0o755 } else { 0o644 }))?;
        }
        files.push(name);
    }
    let command: Vec<String> = policy
        .with_context(|| format!("no {POLICY_FILE} at the archive's top (command = \"python3 policy.py\")"))?
        .split_whitespace()
        .map(str::to_string)
        .collect();
    if command.is_empty() || command.len() > 64 {
        bail!("{POLICY_FILE}: command must have 1 to 64 words");
    }
    Ok(Program { command, files })
}

/// Checks an uploaded archive without unpacking it.
///
/// # Errors
/// Why it cannot be scored, in words a participant can act on.
pub fn check(path: &Path, max_bytes: u64) -> Result<Program> {
    walk(path, max_bytes, None)
}

/// Unpacks the archive into `folder` (once: a folder already there is the same archive's) and
/// returns its command with the words that name its files made their paths there.
///
/// # Errors
/// An archive that fails [`check`], or a folder that cannot be written.
pub fn unpack(path: &Path, folder: &Path, max_bytes: u64) -> Result<Vec<String>> {
    // One read of the archive: unpacking it reads its command too; an archive unpacked before
    // is only read again for its command.
    let program = if folder.is_dir() {
        walk(path, max_bytes, None)?
    } else {
        let parent = folder.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent)?;
        let staging: PathBuf = parent.join(format!(
            ".{}.partial-{}",
            folder.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&staging);
        std::fs::create_dir_all(&staging)?;
        let program = match walk(path, max_bytes, Some(&staging)) {
            Ok(program) => program,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&staging);
                return Err(e);
            }
        };
        std::fs::rename(&staging, folder).with_context(|| format!("{}", folder.display()))?;
        program
    };
    Ok(program
        .command
        .iter()
        .map(|word| {
            if program.files.iter().any(|f| f == word.trim_start_matches("./")) {
                folder.join(word.trim_start_matches("./")).display().to_string()
            } else {
                word.clone()
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_relative_paths_are_members() {
        assert_eq!(member_path(Path::new("policy.py")).as_deref(), Some("policy.py"));
        assert_eq!(member_path(Path::new("./lib/a.py")).as_deref(), Some("lib/a.py"));
        assert_eq!(member_path(Path::new("../a.py")), None);
        assert_eq!(member_path(Path::new("/etc/passwd")), None);
        assert_eq!(member_path(Path::new("lib/../../a")), None);
        assert_eq!(member_path(Path::new(".")), None);
    }
}
