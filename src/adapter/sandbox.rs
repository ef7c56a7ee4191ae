//! The bubblewrap sandbox of `process:` policies. A submitted program is untrusted: under
//! `bwrap` it runs with no network (its own network namespace), its own process and IPC
//! namespaces, a read-only view of the system (`/usr`, `/etc`, `/opt`) and of its own folders,
//! the folder of the frames it is shown (read-only), a private size-limited `/tmp`, and
//! nothing else of the host: no dataset, no map, no results. Inside, `prlimit` caps the
//! address space of each process (`--policy-memory`), the processes of the sandbox and the CPU
//! time of each process. The sandbox lives for one flight; killing `bwrap` at the end of it
//! kills everything the policy started (its pid namespace dies with it).
//!
//! Run by root, the policy inside runs as a user of its own (a uid no host file belongs to),
//! so that what root may read on the host (`/etc/shadow`, private folders) stays closed, and
//! because the kernel does not apply process limits to root. Run by anyone else, bwrap works
//! in a user namespace and the policy has that user's rights on what it can see.

use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::{Component, Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

/// Why a sandbox cannot be set up.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SandboxError {
    #[error("bubblewrap (bwrap) is not installed (Debian: apt-get install bubblewrap, as scripts/setup.sh does); pass --no-sandbox to run policies unconfined")]
    NotInstalled,
    #[error("prlimit (util-linux) is not installed; it sets the sandbox's limits")]
    NoPrlimit,
    #[error("setpriv (util-linux) is not installed; a root runner's sandbox drops to a user of its own with it")]
    NoSetpriv,
    #[error(
        "{bwrap}: cannot create a sandbox on this machine: {reason}; pass --no-sandbox to run policies unconfined"
    )]
    Unusable { bwrap: String, reason: String },
    #[error("{path}: {reason}")]
    Folder { path: String, reason: String },
}

/// What a sandboxed policy may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Address space of each process, bytes.
    pub memory_bytes: u64,
    /// Processes (and threads) of the sandbox at once.
    pub processes: u64,
    /// CPU time of each process, seconds (a process lives one flight).
    pub cpu_seconds: u64,
    /// Size of the private `/tmp`, bytes.
    pub tmp_bytes: u64,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits { memory_bytes: 4 << 30, processes: 64, cpu_seconds: 600, tmp_bytes: 256 << 20 }
    }
}

/// How a run contained its external policy; recorded in the results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Containment {
    /// `bubblewrap X.Y.Z`, or `none` (`--no-sandbox`, or bwrap not installed).
    pub sandbox: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limits: Option<Limits>,
    /// Host folders the policy could read besides the system's and its frames'.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub read_only: Vec<String>,
}

impl Containment {
    pub fn none() -> Containment {
        Containment { sandbox: "none".into(), limits: None, read_only: Vec::new() }
    }
}

/// A working bubblewrap and the limits and folders of its sandboxes.
#[derive(Debug, Clone)]
pub struct Sandbox {
    bwrap: PathBuf,
    prlimit: PathBuf,
    version: String,
    limits: Limits,
    read_only: Vec<PathBuf>,
    /// The runner is root: bwrap runs privileged and the policy as a user of its own
    /// (`setpriv`), since the kernel does not apply process limits to root and root could
    /// read what the host keeps from others.
    as_root: bool,
    setpriv: Option<PathBuf>,
}

/// The system folders every sandbox sees, read-only, where the host has them.
const SYSTEM: [&str; 9] = ["/usr", "/etc", "/opt", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32"];
/// Far above the users of a host and the subordinate ranges of its containers.
const SANDBOX_UID_BASE: u32 = 2_000_000_000;

/// The first `name` on `PATH`.
pub fn find_program(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|dir| dir.join(name)).find(|p| p.is_file())
}

/// `path` made absolute and free of `.` and `..` (symlinks resolved when it exists).
fn absolute(path: &Path) -> PathBuf {
    if let Ok(real) = path.canonicalize() {
        return real;
    }
    let joined = std::env::current_dir().map(|cwd| cwd.join(path)).unwrap_or_else(|_| path.to_path_buf());
    let mut clean = PathBuf::new();
    for part in joined.components() {
        match part {
            Component::ParentDir => {
                clean.pop();
            }
            Component::CurDir => {}
            other => clean.push(other),
        }
    }
    clean
}

fn is_system(path: &Path) -> bool {
    SYSTEM.iter().any(|s| path.starts_with(s))
}

impl Sandbox {
    /// Checks that `bwrap` can create a sandbox here (by running `true` in one), and that the
    /// read-only folders hold none of `forbidden` (the dataset, the map, the results).
    ///
    /// # Errors
    /// No `bwrap` or `prlimit`, a `bwrap` the kernel does not let work, or a read-only folder
    /// that is missing or holds a forbidden path.
    pub fn new(
        bwrap: Option<PathBuf>,
        limits: Limits,
        read_only: &[PathBuf],
        forbidden: &[PathBuf],
    ) -> Result<Sandbox, SandboxError> {
        let bwrap = bwrap.or_else(|| find_program("bwrap")).ok_or(SandboxError::NotInstalled)?;
        let prlimit = find_program("prlimit").ok_or(SandboxError::NoPrlimit)?;
        let forbidden: Vec<PathBuf> = forbidden.iter().map(|p| absolute(p)).collect();
        let mut folders = Vec::new();
        for folder in read_only {
            let real = folder.canonicalize().map_err(|e| SandboxError::Folder {
                path: folder.display().to_string(),
                reason: format!("cannot open: {e}"),
            })?;
            if let Some(hidden) = forbidden.iter().find(|f| f.starts_with(&real)) {
                return Err(SandboxError::Folder {
                    path: real.display().to_string(),
                    reason: format!(
                        "the policy would see {} in it; give the submission a folder of its own",
                        hidden.display()
                    ),
                });
            }
            if !is_system(&real) && !folders.contains(&real) {
                folders.push(real);
            }
        }
        let version = Command::new(&bwrap)
            .arg("--version")
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .filter(|v| !v.is_empty())
            .unwrap_or_else(|| "bubblewrap".into());
        // SAFETY: geteuid has no preconditions and cannot fail.
        let as_root = unsafe { libc::geteuid() } == 0;
        let setpriv = find_program("setpriv");
        if as_root && setpriv.is_none() {
            return Err(SandboxError::NoSetpriv);
        }
        let sandbox = Sandbox { bwrap, prlimit, version, limits, read_only: folders, as_root, setpriv };
        let probe = sandbox
            .command(&["true".to_string()], &[], sandbox_uid(0))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .output()
            .map_err(|e| SandboxError::Unusable {
                bwrap: sandbox.bwrap.display().to_string(),
                reason: e.to_string(),
            })?;
        if !probe.status.success() {
            let stderr = String::from_utf8_lossy(&probe.stderr).trim().to_string();
            return Err(SandboxError::Unusable {
                bwrap: sandbox.bwrap.display().to_string(),
                reason: if stderr.is_empty() { probe.status.to_string() } else { stderr },
            });
        }
        Ok(sandbox)
    }

    /// What the results record of this sandbox.
    pub fn containment(&self) -> Containment {
        Containment {
            sandbox: self.version.clone(),
            limits: Some(self.limits),
            read_only: self.read_only.iter().map(|p| p.display().to_string()).collect(),
        }
    }

    /// The command that runs `program` in a fresh sandbox, with `visible` (folders of frame
    /// files) readable at their host paths, as user `uid` when the runner is root. The command
    /// leads its own process group.
    pub fn command(&self, program: &[String], visible: &[&Path], uid: u32) -> Command {
        let push = |args: &mut Vec<OsString>, items: &[&str]| args.extend(items.iter().map(OsString::from));
        let mut args: Vec<OsString> = Vec::new();
        push(&mut args, &["--unshare-ipc", "--unshare-pid", "--unshare-net", "--unshare-uts", "--unshare-cgroup-try"]);
        if !self.as_root {
            // Unprivileged bwrap needs a user namespace; root's sandbox drops to `uid` instead.
            push(&mut args, &["--unshare-user"]);
        }
        push(&mut args, &["--die-with-parent", "--new-session", "--clearenv"]);
        let path = std::env::var("PATH").unwrap_or_else(|_| "/usr/local/bin:/usr/bin:/bin".into());
        for (name, value) in [("PATH", path.as_str()), ("HOME", "/tmp"), ("TMPDIR", "/tmp"), ("LANG", "C.UTF-8")] {
            push(&mut args, &["--setenv", name, value]);
        }
        for dir in SYSTEM {
            let host = Path::new(dir);
            match host.read_link() {
                Ok(target) => args.extend(["--symlink".into(), target.into_os_string(), dir.into()]),
                Err(_) if host.is_dir() => push(&mut args, &["--ro-bind", dir, dir]),
                Err(_) => {}
            }
        }
        push(&mut args, &["--proc", "/proc", "--dev", "/dev", "--perms", "1777"]);
        args.extend(["--size".into(), self.limits.tmp_bytes.to_string().into(), "--tmpfs".into(), "/tmp".into()]);
        let folders: Vec<&Path> = self.read_only.iter().map(PathBuf::as_path).chain(visible.iter().copied()).collect();
        for folder in &folders {
            args.extend(["--ro-bind".into(), folder.as_os_str().to_owned(), folder.as_os_str().to_owned()]);
        }
        // bwrap makes the folders above a bound one with the host's modes; a private 0700
        // ancestor (a home, a temporary folder) would bar the policy's user from its own
        // files. Those made folders exist only in the sandbox: open them.
        let mut opened: Vec<&Path> = Vec::new();
        for folder in &folders {
            for ancestor in folder.ancestors().skip(1) {
                let made = ancestor != Path::new("/")
                    && ancestor != Path::new("/tmp")
                    && !is_system(ancestor)
                    && !folders.iter().any(|f| ancestor.starts_with(f));
                if made && !opened.contains(&ancestor) {
                    opened.push(ancestor);
                }
            }
        }
        for dir in opened {
            args.extend(["--chmod".into(), "0755".into(), dir.as_os_str().to_owned()]);
        }
        if self.as_root {
            push(&mut args, &["--cap-add", "CAP_SETUID", "--cap-add", "CAP_SETGID"]);
        }
        push(&mut args, &["--chdir", "/tmp", "--"]);
        if let (true, Some(setpriv)) = (self.as_root, &self.setpriv) {
            args.push(setpriv.clone().into_os_string());
            args.extend(
                [format!("--reuid={uid}"), format!("--regid={uid}"), "--clear-groups".into(), "--".into()]
                    .map(OsString::from),
            );
        }
        args.push(self.prlimit.clone().into_os_string());
        let l = &self.limits;
        for limit in [
            format!("--as={}", l.memory_bytes),
            format!("--nproc={}", l.processes),
            format!("--cpu={}:{}", l.cpu_seconds, l.cpu_seconds + 1),
            "--core=0".to_string(),
        ] {
            args.push(limit.into());
        }
        args.push("--".into());
        args.extend(program.iter().map(OsString::from));
        let mut command = Command::new(&self.bwrap);
        command.args(args).process_group(0);
        command
    }
}

/// The user a root runner's sandbox `index` runs as: one of its own, so that the process
/// limit counts that sandbox alone, and one no file on the host belongs to.
pub fn sandbox_uid(index: u32) -> u32 {
    SANDBOX_UID_BASE + index % 1_000_000
}

/// The folders of a command's words that name files or folders outside the system's: the
/// submission's own folders (a script's folder, a folder given as an argument). Relative
/// words are made absolute, since the sandbox starts in its private `/tmp`.
pub fn submission_folders(command: &mut [String]) -> Vec<PathBuf> {
    let mut folders = Vec::new();
    for word in command.iter_mut() {
        let path = Path::new(word.as_str());
        let looks_like_path = word.contains('/') || path.exists();
        if !looks_like_path || !path.exists() {
            continue;
        }
        let real = absolute(path);
        let folder = if real.is_dir() { real.clone() } else { real.parent().map_or(real.clone(), Path::to_path_buf) };
        *word = real.display().to_string();
        if !is_system(&folder) && !folders.contains(&folder) {
            folders.push(folder);
        }
    }
    folders
}

/// The installation a program outside the system's folders comes from, for a program run as
/// `PREFIX/bin/NAME` (or a version manager's `PREFIX/shims/NAME`): `PREFIX`, as named and
/// with symlinks resolved. An interpreter needs it: Python's standard library and installed
/// packages (a virtual environment's included) live under its prefix, not beside the program.
pub fn program_installation(program: &str) -> Vec<PathBuf> {
    let found = if program.contains('/') { Some(PathBuf::from(program)) } else { find_program(program) };
    let Some(found) = found.filter(|p| p.is_file()) else { return Vec::new() };
    let mut prefixes = Vec::new();
    let as_named = if found.is_absolute() {
        found.clone()
    } else {
        std::env::current_dir().map(|cwd| cwd.join(&found)).unwrap_or_else(|_| found.clone())
    };
    for path in [as_named, absolute(&found)] {
        let Some(folder) = path.parent() else { continue };
        let named = folder.file_name().and_then(|n| n.to_str());
        if !matches!(named, Some("bin" | "shims")) {
            continue;
        }
        if let Some(prefix) = folder.parent().filter(|p| p.parent().is_some()) {
            let prefix = absolute(prefix);
            if !is_system(&prefix) && !prefixes.contains(&prefix) {
                prefixes.push(prefix);
            }
        }
    }
    prefixes
}

/// Kills a process group (the sandbox's `bwrap` and everything it started, or an unconfined
/// policy and its children).
pub fn kill_group(leader: u32) {
    if let Ok(pid) = i32::try_from(leader) {
        // SAFETY: killpg on a group id; a stale id at worst hits nothing (ESRCH).
        unsafe {
            libc::killpg(pid, libc::SIGKILL);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn submission_folders_are_the_scripts_folders_made_absolute() {
        let dir = tempfile::tempdir().unwrap();
        let script = dir.path().join("policy.py");
        std::fs::write(&script, "").unwrap();
        let mut command = vec!["python3".to_string(), script.display().to_string(), "--fast".to_string()];
        let folders = submission_folders(&mut command);
        assert_eq!(folders, vec![dir.path().canonicalize().unwrap()]);
        assert_eq!(command[0], "python3");
        assert_eq!(command[2], "--fast");
        // A system program named by path is bound anyway and not counted as the submission's.
        let mut system = vec!["/usr/bin/env".to_string()];
        assert!(submission_folders(&mut system).is_empty());
    }

    #[test]
    fn a_program_outside_the_system_brings_its_installation() {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("venv/bin");
        std::fs::create_dir_all(&bin).unwrap();
        std::fs::write(bin.join("python3"), "").unwrap();
        let program = bin.join("python3").display().to_string();
        assert_eq!(program_installation(&program), vec![dir.path().join("venv").canonicalize().unwrap()]);
        // A program not in a bin folder, or a system one, brings nothing more.
        std::fs::write(dir.path().join("tool"), "").unwrap();
        assert!(program_installation(&dir.path().join("tool").display().to_string()).is_empty());
        assert!(program_installation("/usr/bin/env").is_empty());
        assert!(program_installation("no-such-program-here").is_empty());
    }
}
