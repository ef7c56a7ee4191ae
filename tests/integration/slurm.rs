//! A real one-node Slurm, started by the tests themselves: Debian's `slurm-wlm` and `munge`
//! (setup installs them), with `munged`, `slurmctld` and `slurmd` run from a temporary folder on
//! ports of their own, and stopped when the test ends, pass or fail. benchmark/cluster/'s
//! scripts are then submitted to it as a user would submit them.
//!
//! Where the daemons cannot start (no binaries, not root), the tests say so by name on standard
//! error and return; with `UAVNAV_REQUIRE_CLUSTER=1` (CI sets it) they fail instead, so that CI
//! never passes them without a Slurm. The same holds for the Kubernetes schema check's tool
//! ([`required_or_skip`]).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use tempfile::TempDir;

/// A one-node cluster on this machine; dropping it stops its daemons.
pub struct Slurm {
    dir: TempDir,
    conf: PathBuf,
}

/// Why the cluster cannot start here, or starts and then fails.
pub type Reason = String;

fn run(command: &mut Command) -> Result<Output, Reason> {
    command.output().map_err(|e| format!("{command:?}: {e}"))
}

fn free_port() -> Result<u16, Reason> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| format!("no free port: {e}"))?;
    listener.local_addr().map(|a| a.port()).map_err(|e| format!("no free port: {e}"))
}

/// This machine's memory in MB, as /proc/meminfo gives it.
fn memory_mb() -> Result<u64, Reason> {
    let text = std::fs::read_to_string("/proc/meminfo").map_err(|e| format!("/proc/meminfo: {e}"))?;
    text.lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kb| kb / 1024)
        .ok_or_else(|| "/proc/meminfo: no MemTotal".to_string())
}

impl Slurm {
    /// Starts munged, slurmctld and slurmd, and waits until the node is idle.
    ///
    /// # Errors
    /// Why they could not start, naming the daemon and its log.
    pub fn start() -> Result<Slurm, Reason> {
        for program in ["munged", "slurmctld", "slurmd", "sbatch", "scontrol", "squeue", "sinfo"] {
            let found = std::env::var_os("PATH")
                .map(|paths| std::env::split_paths(&paths).any(|p| p.join(program).is_file()))
                .unwrap_or(false)
                || Path::new("/usr/sbin").join(program).is_file();
            if !found {
                return Err(format!("`{program}` is not installed (scripts/setup.sh installs slurm-wlm and munge)"));
            }
        }
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            return Err("the daemons run as root here (SlurmUser=root), and this is not root".into());
        }
        let dir = tempfile::Builder::new().prefix("uavnav-slurm").tempdir().map_err(|e| e.to_string())?;
        let root = dir.path().to_path_buf();
        let root = root.as_path();
        let mkdir = |name: &str, mode: u32| -> Result<PathBuf, Reason> {
            use std::os::unix::fs::PermissionsExt;
            let path = root.join(name);
            std::fs::create_dir_all(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode))
                .map_err(|e| format!("{}: {e}", path.display()))?;
            Ok(path)
        };
        // munged refuses folders and a key open to others; its socket's folder must be
        // searchable by all.
        let munge = mkdir("munge", 0o700)?;
        let socket_dir = mkdir("socket", 0o755)?;
        for name in ["state", "spool", "log"] {
            mkdir(name, 0o755)?;
        }
        let key = munge.join("key");
        {
            use std::io::Read as _;
            use std::os::unix::fs::PermissionsExt;
            let mut random = vec![0u8; 1024];
            std::fs::File::open("/dev/urandom")
                .and_then(|mut f| f.read_exact(&mut random))
                .map_err(|e| format!("/dev/urandom: {e}"))?;
            std::fs::write(&key, &random).map_err(|e| format!("{}: {e}", key.display()))?;
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o400))
                .map_err(|e| format!("{}: {e}", key.display()))?;
        }
        let socket = socket_dir.join("munge.socket");
        let started = run(Command::new("munged")
            .arg(format!("--key-file={}", key.display()))
            .arg(format!("--socket={}", socket.display()))
            .arg(format!("--pid-file={}", munge.join("munged.pid").display()))
            .arg(format!("--log-file={}", munge.join("munged.log").display()))
            .arg(format!("--seed-file={}", munge.join("munged.seed").display())))?;
        // From here on, dropping the half-started cluster stops what did start.
        let host = String::from_utf8_lossy(&run(Command::new("hostname").arg("-s"))?.stdout).trim().to_string();
        let conf = root.join("slurm.conf");
        let slurm = Slurm { dir, conf };
        if !started.status.success() {
            return Err(format!("munged did not start: {}", String::from_utf8_lossy(&started.stderr).trim()));
        }
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        // Below the machine's memory, so that the node is not drained for having less.
        let memory = memory_mb()?.saturating_sub(1024).max(1024);
        let (controller_port, node_port) = (free_port()?, free_port()?);
        let r = |name: &str| root.join(name).display().to_string();
        let text = format!(
            "ClusterName=uavnav-test\n\
             SlurmctldHost={host}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             SlurmctldPort={controller_port}\n\
             SlurmdPort={node_port}\n\
             AuthType=auth/munge\n\
             CredType=cred/munge\n\
             AuthInfo=socket={socket}\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             ReturnToService=2\n\
             MpiDefault=none\n\
             DependencyParameters=kill_invalid_depend\n\
             StateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={ctld_pid}\n\
             SlurmdPidFile={slurmd_pid}\n\
             SlurmctldLogFile={ctld_log}\n\
             SlurmdLogFile={slurmd_log}\n\
             NodeName={host} CPUs={cpus} RealMemory={memory} State=UNKNOWN\n\
             PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
            socket = socket.display(),
            state = r("state"),
            spool = r("spool"),
            ctld_pid = r("slurmctld.pid"),
            slurmd_pid = r("slurmd.pid"),
            ctld_log = r("log/slurmctld.log"),
            slurmd_log = r("log/slurmd.log"),
        );
        std::fs::write(&slurm.conf, text).map_err(|e| format!("{}: {e}", slurm.conf.display()))?;
        for daemon in ["slurmctld", "slurmd"] {
            let out = run(Command::new(daemon).arg("-f").arg(&slurm.conf))?;
            if !out.status.success() {
                return Err(format!(
                    "{daemon} did not start: {}; its log: {}",
                    String::from_utf8_lossy(&out.stderr).trim(),
                    slurm.log(&format!("{daemon}.log"))
                ));
            }
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let state = slurm.output(&["sinfo", "-h", "-o", "%T"]).unwrap_or_default();
            if state.trim() == "idle" {
                return Ok(slurm);
            }
            if Instant::now() > deadline {
                return Err(format!(
                    "the node is not idle after 30 s (sinfo: {:?}); slurmctld's log: {}; slurmd's log: {}",
                    state.trim(),
                    slurm.log("slurmctld.log"),
                    slurm.log("slurmd.log")
                ));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// A daemon's log, its last lines.
    pub fn log(&self, name: &str) -> String {
        let text = std::fs::read_to_string(self.dir.path().join("log").join(name)).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    }

    /// The cluster's slurm.conf: `SLURM_CONF` of the clients that use it.
    pub fn conf(&self) -> &Path {
        &self.conf
    }

    /// A Slurm client command (sbatch, squeue, scontrol) of this cluster.
    pub fn command(&self, program: &str) -> Command {
        let mut command = Command::new(program);
        command.env("SLURM_CONF", &self.conf).stdin(Stdio::null());
        command
    }

    /// The standard output of a client command that must succeed.
    ///
    /// # Errors
    /// Its standard error.
    pub fn output(&self, argv: &[&str]) -> Result<String, Reason> {
        let out = run(self.command(argv[0]).args(&argv[1..]))?;
        if !out.status.success() {
            return Err(format!("{argv:?}: {}", String::from_utf8_lossy(&out.stderr).trim()));
        }
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    }

    /// Whether job `id` (or an array task `ID_I`) is still queued or running.
    pub fn queued(&self, id: &str) -> bool {
        self.output(&["squeue", "-h", "-j", id, "-o", "%i"]).map(|t| !t.trim().is_empty()).unwrap_or(false)
    }

    /// Waits until job `id` has left the queue.
    ///
    /// # Errors
    /// It is still there after `limit`.
    pub fn wait_gone(&self, id: &str, limit: Duration) -> Result<(), Reason> {
        let deadline = Instant::now() + limit;
        while self.queued(id) {
            if Instant::now() > deadline {
                let queue = self.output(&["squeue", "-h"]).unwrap_or_default();
                return Err(format!("job {id} still queued after {limit:?}:\n{queue}"));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
        Ok(())
    }

    /// A field of `scontrol show job ID` (its first occurrence), e.g. `JobState`, `Restarts`.
    pub fn job_field(&self, id: &str, field: &str) -> Option<String> {
        let text = self.output(&["scontrol", "show", "job", id]).ok()?;
        text.split_whitespace().find_map(|kv| kv.strip_prefix(&format!("{field}=")).map(str::to_string))
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        // slurmd, slurmctld, then munged, by their pid files; wait until each is gone, so that
        // the temporary folder can go too.
        for pid_file in ["slurmd.pid", "slurmctld.pid", "munge/munged.pid"] {
            let Some(pid) = std::fs::read_to_string(self.dir.path().join(pid_file))
                .ok()
                .and_then(|t| t.trim().parse::<libc::pid_t>().ok())
            else {
                continue;
            };
            // SAFETY: kill has no memory preconditions; the pid is the daemon's own.
            unsafe { libc::kill(pid, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(10);
            // SAFETY: signal 0 only checks that the process exists.
            while unsafe { libc::kill(pid, 0) } == 0 && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(50));
            }
            // SAFETY: as above.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
    }
}

/// `Some` of what a cluster test needs, or `None` after saying on standard error why the test
/// is skipped; with `UAVNAV_REQUIRE_CLUSTER=1`, what is missing fails the test instead.
pub fn required_or_skip<T>(test: &str, what: &str, found: Result<T, Reason>) -> Option<T> {
    match found {
        Ok(found) => Some(found),
        Err(reason) if std::env::var_os("UAVNAV_REQUIRE_CLUSTER").is_some_and(|v| v == "1") => {
            panic!("{test}: {what} is required here (UAVNAV_REQUIRE_CLUSTER=1) and is missing: {reason}")
        }
        Err(reason) => {
            eprintln!("SKIPPED {test}: no {what} here: {reason}");
            None
        }
    }
}

/// The cluster, or `None` after saying why the test is skipped (see [`required_or_skip`]).
pub fn slurm_or_skip(test: &str) -> Option<Slurm> {
    let started = Instant::now();
    let slurm = required_or_skip(test, "one-node Slurm", Slurm::start())?;
    eprintln!("{test}: munged, slurmctld and slurmd started, node idle in {:.1} s", started.elapsed().as_secs_f64());
    Some(slurm)
}
