//! The `process` backend: any program, in any language, spoken to over stdin/stdout in JSON
//! lines. The protocol (also in docs/submissions.md):
//!
//! ```text
//! -> {"type":"reset","flight_id":3,"route_id":5,"seed":81723,"track":"full","start":[x,y],"end":[x,y],
//!     "route":[[x,y],...],"end_frame":"/abs/end.png","step_m":30.0,"history_frames":5,
//!     "nominal_altitude_m":400.0,"camera":{"hfov_deg":79.9,"width_px":320,"height_px":180},
//!     "crs":"EPSG:26918"}
//! <- {"type":"ready"}
//! -> {"type":"step","step":0,"frames":[{"path":"/abs/f00000.png","step":0,"position_dr":[x,y],
//!     "heading_deg":12.5}, ...],"candidates":[{"path":"...","position":[x,y],"heading_deg":h}, ...]}
//! <- {"heading_deg": 10.0}        or        {"position": [x, y]}
//! -> {"type":"shutdown"}
//! ```
//!
//! On the offline track a step also carries `"rank":5`, and a position answer may add
//! `"alternatives":[[x,y],...]`, its next guesses best first.
//!
//! Coordinates are map metres (x east, y north) in the dataset's map CRS; headings are degrees
//! counter-clockwise from east. On the `paper` track the reset carries no `start`, `end`,
//! `route` or `crs`, and `position_dr` is relative to the start (the moves alone). `frames` holds the last K frames, oldest first, the current one
//! last; `candidates` appears only when the run asks for candidate sets. Frames are PNG files
//! that stay readable until the next step. A freshly started process has the start timeout to
//! answer its first reset (an interpreter, its imports and its weights load in that time);
//! every later answer has the step timeout. A step that takes longer than the timeout, a process
//! that exits, a line that is not JSON or an answer of the wrong shape fails the flight with
//! that reason; the process is killed and a fresh one serves the next flight.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::time::Duration;

use image::RgbImage;
use serde_json::{json, Value};

use super::sandbox::{sandbox_uid, Containment, Sandbox};
use super::{file_digests, Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, Ranked};
use crate::geo::MapPoint;

/// How to run an external policy.
#[derive(Debug, Clone)]
pub struct ProcessConfig {
    /// Program and arguments.
    pub command: Vec<String>,
    /// Where frame files are written (one folder per process).
    pub work_dir: PathBuf,
    /// Longest wait for an answer.
    pub timeout: Duration,
    /// Longest wait for a freshly started process's first answer (the reset of its first
    /// flight), which includes the program's start-up.
    pub start_timeout: Duration,
    /// Candidate images per step, for matching policies.
    pub candidates: Option<usize>,
    /// The sandbox each flight's process runs in; `None` runs it unconfined, one process per
    /// worker for all its flights.
    pub sandbox: Option<Sandbox>,
}

/// Starts one process per worker, and a fresh one after a failure.
pub struct ProcessFactory {
    config: ProcessConfig,
    /// The sha256 of each command word that names a file, by the word.
    files: BTreeMap<String, String>,
    started: AtomicU32,
}

impl ProcessFactory {
    /// # Errors
    /// An empty command, or a work folder that cannot be created.
    pub fn new(config: ProcessConfig) -> Result<ProcessFactory, PolicyError> {
        let Some(program) = config.command.first() else {
            return Err(PolicyError::Start("empty command".into()));
        };
        // In a sandbox a missing program would only show as every flight failing.
        let found = if program.contains('/') {
            Path::new(program).is_file()
        } else {
            super::sandbox::find_program(program).is_some()
        };
        if !found {
            return Err(PolicyError::Start(format!("{program}: no such program")));
        }
        std::fs::create_dir_all(&config.work_dir)
            .map_err(|e| PolicyError::Start(format!("{}: {e}", config.work_dir.display())))?;
        // Frame paths go to the policy, which may run elsewhere (the sandbox starts in its
        // own /tmp): they must be absolute.
        let mut config = config;
        config.work_dir = config
            .work_dir
            .canonicalize()
            .map_err(|e| PolicyError::Start(format!("{}: {e}", config.work_dir.display())))?;
        // The command's words that name files (a script, its weights): what results can say
        // of the program's bytes. What the program reads besides them is not covered.
        let named = config.command.iter().filter(|w| Path::new(w.as_str()).is_file());
        let files = file_digests(named.map(|w| (w.clone(), PathBuf::from(w))))?;
        Ok(ProcessFactory { config, files, started: AtomicU32::new(0) })
    }

    /// Processes started so far.
    pub fn started(&self) -> u32 {
        self.started.load(Ordering::Relaxed)
    }
}

impl PolicyFactory for ProcessFactory {
    fn name(&self) -> String {
        let program = Path::new(&self.config.command[0]);
        let program = program.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        match self.config.command.get(1) {
            Some(first) if ["python", "python3", "node", "ruby", "perl", "bash", "sh"].contains(&program.as_str()) => {
                let script = Path::new(first).file_name().map(|n| n.to_string_lossy().into_owned());
                format!("process:{}", script.unwrap_or(program))
            }
            _ => format!("process:{program}"),
        }
    }

    fn needs(&self) -> Needs {
        Needs { candidates: self.config.candidates, ..Needs::default() }
    }

    fn model_files(&self) -> BTreeMap<String, String> {
        self.files.clone()
    }

    fn containment(&self) -> Option<Containment> {
        Some(self.config.sandbox.as_ref().map_or_else(Containment::none, Sandbox::containment))
    }

    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        let id = self.started.fetch_add(1, Ordering::Relaxed);
        Ok(Box::new(ProcessPolicy::start(&self.config, id)?))
    }
}

/// The longest answer line a policy may write, bytes. Longer fails the flight: an answer is a
/// heading or a position, and a policy that never ends its line must not make the runner
/// buffer all it prints.
pub const MAX_ANSWER_BYTES: usize = 1 << 20;

/// Answer lines read ahead of the runner at most. A policy that prints faster than it is asked
/// blocks on its full pipe instead of growing the runner's memory.
const READ_AHEAD_LINES: usize = 4;

enum Line {
    Text(String),
    /// A line grew past [`MAX_ANSWER_BYTES`]; nothing more is read from the process.
    TooLong,
    Closed,
}

/// What [`read_line_bounded`] found.
#[derive(Debug, PartialEq, Eq)]
enum Read {
    Line,
    TooLong,
    End,
}

/// Reads one `\n`-terminated line into `line` (without the newline), holding at most `limit`
/// bytes of it: a longer line is [`Read::TooLong`] as soon as it passes the limit, however
/// much more follows. A last line without a newline still counts as a line.
fn read_line_bounded(reader: &mut impl BufRead, limit: usize, line: &mut Vec<u8>) -> std::io::Result<Read> {
    line.clear();
    loop {
        let available = reader.fill_buf()?;
        if available.is_empty() {
            return Ok(if line.is_empty() { Read::End } else { Read::Line });
        }
        let (chunk, ends) = match available.iter().position(|&b| b == b'\n') {
            Some(at) => (&available[..at], Some(at + 1)),
            None => (available, None),
        };
        if line.len() + chunk.len() > limit {
            return Ok(Read::TooLong);
        }
        line.extend_from_slice(chunk);
        let used = ends.unwrap_or(chunk.len());
        reader.consume(used);
        if ends.is_some() {
            return Ok(Read::Line);
        }
    }
}

/// One running policy process.
pub struct ProcessPolicy {
    /// The policy's index among those the factory started (its sandbox's user).
    id: u32,
    command: Vec<String>,
    sandbox: Option<Sandbox>,
    /// The process serving the current flight; in the sandbox, none between flights.
    running: Option<Running>,
    timeout: Duration,
    start_timeout: Duration,
    dir: PathBuf,
    stderr_path: PathBuf,
    candidate_dir: PathBuf,
    /// Frame files written for the current flight, oldest first.
    written: Vec<(u32, PathBuf)>,
    history: usize,
}

/// A started process: the child, its stdin, and the lines its stdout thread reads.
struct Running {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<Line>,
    /// No answer read yet: the next wait is the start timeout's.
    starting: bool,
}

impl Running {
    /// Kills the process and everything it started (its process group; in the sandbox, the
    /// sandbox's pid namespace dies with `bwrap`) and reaps it.
    fn kill(&mut self) {
        super::sandbox::kill_group(self.child.id());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl ProcessPolicy {
    fn start(config: &ProcessConfig, id: u32) -> Result<ProcessPolicy, PolicyError> {
        let dir = config.work_dir.join(format!("p{id:04}"));
        let candidate_dir = config.work_dir.join("candidates");
        for d in [&dir, &candidate_dir] {
            std::fs::create_dir_all(d).map_err(|e| PolicyError::Start(format!("{}: {e}", d.display())))?;
        }
        let mut policy = ProcessPolicy {
            id,
            command: config.command.clone(),
            sandbox: config.sandbox.clone(),
            running: None,
            timeout: config.timeout,
            start_timeout: config.start_timeout,
            stderr_path: dir.join("stderr.log"),
            dir,
            candidate_dir,
            written: Vec::new(),
            history: 1,
        };
        policy.spawn()?;
        Ok(policy)
    }

    /// Starts the program (in a fresh sandbox, when there is one).
    fn spawn(&mut self) -> Result<(), PolicyError> {
        let stderr = std::fs::File::create(&self.stderr_path)
            .map_err(|e| PolicyError::Start(format!("{}: {e}", self.stderr_path.display())))?;
        let mut command = match &self.sandbox {
            Some(sandbox) => sandbox.command(
                &self.command,
                &[self.dir.as_path(), self.candidate_dir.as_path()],
                sandbox_uid(self.id),
            ),
            None => {
                let mut command = Command::new(&self.command[0]);
                command.args(&self.command[1..]).process_group(0);
                command
            }
        };
        let mut child = command
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .map_err(|e| PolicyError::Start(format!("{}: {e}", self.command.join(" "))))?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().ok_or_else(|| PolicyError::Start("no stdout pipe".into()))?;
        let (sender, lines) = sync_channel(READ_AHEAD_LINES);
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stdout);
            let mut line = Vec::new();
            loop {
                let message = match read_line_bounded(&mut reader, MAX_ANSWER_BYTES, &mut line) {
                    Ok(Read::Line) => Line::Text(String::from_utf8_lossy(&line).into_owned()),
                    Ok(Read::TooLong) => {
                        let _ = sender.send(Line::TooLong);
                        return;
                    }
                    Ok(Read::End) | Err(_) => break,
                };
                if sender.send(message).is_err() {
                    return;
                }
            }
            let _ = sender.send(Line::Closed);
        });
        self.running = Some(Running { child, stdin, lines, starting: true });
        Ok(())
    }

    /// Asks the process to shut down, then kills what is left of it.
    fn stop(&mut self) {
        let Some(mut running) = self.running.take() else {
            return;
        };
        if let Some(mut stdin) = running.stdin.take() {
            let _ = stdin.write_all(b"{\"type\":\"shutdown\"}\n");
            let _ = stdin.flush();
        }
        for _ in 0..20 {
            if let Ok(Some(_)) = running.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        running.kill();
    }

    fn exit_reason(&mut self) -> PolicyError {
        // Give a dying process a moment to be reaped, so its status can be reported.
        let mut status = None;
        if let Some(running) = self.running.as_mut() {
            for _ in 0..50 {
                if let Ok(Some(s)) = running.child.try_wait() {
                    status = Some(s);
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let tail = std::fs::read_to_string(&self.stderr_path)
            .ok()
            .and_then(|text| text.lines().rev().find(|l| !l.trim().is_empty()).map(|l| truncate(l.trim())));
        let status =
            status.map_or("still running, stdout closed".to_string(), |s| describe_exit(s, self.sandbox.is_some()));
        PolicyError::Exited(match tail {
            Some(line) => format!("{status}; last stderr line: {line}"),
            None => status,
        })
    }

    /// Sends one message and waits for one answer line.
    fn request(&mut self, message: &Value) -> Result<Value, PolicyError> {
        let mut text = message.to_string();
        text.push('\n');
        let Some(running) = self.running.as_mut() else {
            return Err(PolicyError::Exited("not running".into()));
        };
        let written = match running.stdin.as_mut() {
            Some(stdin) => stdin.write_all(text.as_bytes()).and_then(|_| stdin.flush()),
            None => Err(std::io::Error::other("stdin closed")),
        };
        if written.is_err() {
            return Err(self.exit_reason());
        }
        let starting = std::mem::take(&mut running.starting);
        let wait = if starting { self.start_timeout } else { self.timeout };
        match running.lines.recv_timeout(wait) {
            Ok(Line::Text(line)) => serde_json::from_str(&line)
                .map_err(|e| PolicyError::Garbage { line: truncate(&line), reason: e.to_string() }),
            Ok(Line::TooLong) => {
                running.kill();
                Err(PolicyError::AnswerTooLong { limit_bytes: MAX_ANSWER_BYTES })
            }
            Ok(Line::Closed) | Err(RecvTimeoutError::Disconnected) => Err(self.exit_reason()),
            Err(RecvTimeoutError::Timeout) => {
                running.kill();
                let seconds = wait.as_secs_f64();
                Err(if starting { PolicyError::StartTimeout { seconds } } else { PolicyError::Timeout { seconds } })
            }
        }
    }

    fn frame_path(&self, step: u32) -> PathBuf {
        self.dir.join(format!("f{step:05}.png"))
    }
}

fn truncate(line: &str) -> String {
    if line.chars().count() > 120 {
        let mut short: String = line.chars().take(120).collect();
        short.push_str("...");
        short
    } else {
        line.to_string()
    }
}

/// Writes a PNG through a temporary name, so a reader never sees half a file.
fn write_png(path: &Path, image: &RgbImage) -> Result<(), PolicyError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let mut bytes = Vec::with_capacity(image.as_raw().len() / 2);
    PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, FilterType::Sub)
        .write_image(image.as_raw(), image.width(), image.height(), image::ExtendedColorType::Rgb8)
        .map_err(|e| PolicyError::Io(format!("{}: {e}", path.display())))?;
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let unique = WRITES.fetch_add(1, Ordering::Relaxed);
    let partial = path.with_extension(format!("partial-{}-{unique}", std::process::id()));
    std::fs::write(&partial, &bytes)
        .and_then(|_| std::fs::rename(&partial, path))
        .map_err(|e| PolicyError::Io(format!("{}: {e}", path.display())))
}

fn point(p: MapPoint) -> Value {
    json!([p.x_m, p.y_m])
}

fn finite_number(value: &Value) -> Option<f64> {
    value.as_f64().filter(|v| v.is_finite())
}

/// Reads an answer object: `{"heading_deg": h}` or `{"position": [x, y]}`.
pub fn parse_answer(value: &Value) -> Result<Answer, String> {
    let Some(object) = value.as_object() else {
        return Err("expected a JSON object".into());
    };
    match (object.get("heading_deg"), object.get("position")) {
        (Some(h), None) => finite_number(h)
            .map(|heading_deg| Answer::Heading { heading_deg })
            .ok_or_else(|| "heading_deg must be a finite number".into()),
        (None, Some(p)) => match p.as_array().map(|a| a.iter().map(finite_number).collect::<Vec<_>>()).as_deref() {
            Some([Some(x), Some(y)]) => Ok(Answer::Position { position: MapPoint::new(*x, *y) }),
            _ => Err("position must be [x, y], two finite numbers".into()),
        },
        (Some(_), Some(_)) => Err("give heading_deg or position, not both".into()),
        (None, None) => Err("expected heading_deg or position".into()),
    }
}

/// Reads an answer with its `alternatives`, the further positions a policy may give after
/// `position` on the offline track, best first: `{"position": [x, y], "alternatives": [[x, y],
/// ...]}`. At most `k` positions are kept, `position` first.
pub fn parse_ranked(value: &Value, k: usize) -> Result<Ranked, String> {
    let answer = parse_answer(value)?;
    let mut ranked = Ranked::single(answer);
    let Some(more) = value.get("alternatives") else {
        return Ok(ranked);
    };
    if ranked.positions.is_empty() {
        return Err("alternatives go with a position answer, not a heading".into());
    }
    let Some(more) = more.as_array() else {
        return Err("alternatives must be a list of [x, y]".into());
    };
    for p in more {
        match p.as_array().map(|a| a.iter().map(finite_number).collect::<Vec<_>>()).as_deref() {
            Some([Some(x), Some(y)]) => ranked.positions.push(MapPoint::new(*x, *y)),
            _ => return Err("each alternative must be [x, y], two finite numbers".into()),
        }
    }
    ranked.positions.truncate(k.max(1));
    Ok(ranked)
}

impl Policy for ProcessPolicy {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        for (_, path) in self.written.drain(..) {
            let _ = std::fs::remove_file(path);
        }
        if self.running.is_none() {
            self.spawn()?;
        }
        self.history = briefing.history_frames;
        let end_path = self.dir.join("end.png");
        write_png(&end_path, &briefing.end_frame)?;
        let mut message = briefing_message(briefing);
        message["type"] = json!("reset");
        message["end_frame"] = json!(end_path.to_string_lossy());
        let answer = self.request(&message)?;
        if answer.get("type").and_then(Value::as_str) == Some("ready") {
            Ok(())
        } else {
            Err(PolicyError::WrongShape {
                line: truncate(&answer.to_string()),
                reason: "expected {\"type\":\"ready\"}".into(),
            })
        }
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let message = self.step_message(observation, 1)?;
        let answer = self.request(&message)?;
        parse_answer(&answer).map_err(|reason| PolicyError::WrongShape { line: truncate(&answer.to_string()), reason })
    }

    fn step_ranked(&mut self, observation: &Observation, k: usize) -> Result<Ranked, PolicyError> {
        let message = self.step_message(observation, k)?;
        let answer = self.request(&message)?;
        parse_ranked(&answer, k)
            .map_err(|reason| PolicyError::WrongShape { line: truncate(&answer.to_string()), reason })
    }

    fn end_flight(&mut self) {
        // A sandbox lives one flight: nothing a policy started outlives it, and no state
        // carries over to the next flight.
        if self.sandbox.is_some() {
            self.stop();
        }
    }
}

impl ProcessPolicy {
    /// The step's message, its frame (and candidates) written; with `rank` above 1 (the
    /// offline track) it asks for that many positions (`"rank"`).
    fn step_message(&mut self, observation: &Observation, rank: usize) -> Result<Value, PolicyError> {
        let Some(current) = observation.current() else {
            return Err(PolicyError::Io("no frame to observe".into()));
        };
        let path = self.frame_path(current.step);
        write_png(&path, &current.image)?;
        self.written.push((current.step, path));
        while self.written.len() > self.history {
            let (_, old) = self.written.remove(0);
            let _ = std::fs::remove_file(old);
        }
        let frames: Vec<Value> = observation
            .frames
            .iter()
            .map(|f| {
                json!({
                    "path": self.frame_path(f.step).to_string_lossy(),
                    "step": f.step,
                    "position_dr": point(f.position_dr),
                    "heading_deg": f.heading_deg,
                })
            })
            .collect();
        let mut message = json!({"type": "step", "step": observation.step, "frames": frames});
        if let Some(set) = observation.candidates {
            let mut candidates = Vec::with_capacity(set.candidates.len());
            for (i, candidate) in set.candidates.iter().enumerate() {
                let path = self.candidate_dir.join(format!("r{:05}_s{:04}_{i:02}.png", set.route_id, set.index));
                if !path.exists() {
                    write_png(&path, &candidate.image)?;
                }
                candidates.push(json!({
                    "path": path.to_string_lossy(),
                    "position": point(candidate.position),
                    "heading_deg": candidate.heading_deg,
                }));
            }
            message["candidates"] = Value::Array(candidates);
        }
        if rank > 1 {
            message["rank"] = json!(rank);
        }
        Ok(message)
    }
}

impl Drop for ProcessPolicy {
    fn drop(&mut self) {
        self.stop();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// An exit status in words. `bwrap` passes on its program's exit code, and a program killed
/// by signal N as code 128 + N; the limits' signals are named.
fn describe_exit(status: std::process::ExitStatus, sandboxed: bool) -> String {
    use std::os::unix::process::ExitStatusExt;
    let signal = status.signal().or_else(|| status.code().filter(|c| sandboxed && *c > 128).map(|c| c - 128));
    match signal {
        Some(libc::SIGXCPU) => "killed for exceeding its CPU time limit (SIGXCPU)".into(),
        Some(libc::SIGKILL) => "killed (SIGKILL)".into(),
        Some(libc::SIGSEGV) => "crashed (SIGSEGV)".into(),
        Some(libc::SIGABRT) => "aborted (SIGABRT)".into(),
        Some(n) => format!("killed by signal {n}"),
        None => status.to_string(),
    }
}

/// What the reset message tells of a flight, without its `type` and `end_frame` path (the
/// Python environment gives the same dictionary as its reset's `info["briefing"]`).
pub fn briefing_message(briefing: &Briefing) -> Value {
    let mut message = json!({
        "flight_id": briefing.flight_id,
        "route_id": briefing.route_id,
        "seed": briefing.seed,
        "track": briefing.track.name(),
        "step_m": briefing.step_m,
        "history_frames": briefing.history_frames,
        "nominal_altitude_m": briefing.nominal_altitude_m,
        "camera": briefing.camera,
    });
    if let Some(full) = &briefing.coordinates {
        message["start"] = point(full.start);
        message["end"] = point(full.end);
        message["route"] = full.route.vertices().iter().map(|p| point(*p)).collect();
        message["crs"] = Value::String(full.crs.clone());
    }
    message
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_longer_than_the_limit_is_refused_without_reading_it_all() {
        let mut line = Vec::new();
        let mut input = std::io::Cursor::new(b"{\"a\": 1}\nabc".to_vec());
        assert_eq!(read_line_bounded(&mut input, 16, &mut line).unwrap(), Read::Line);
        assert_eq!(line, b"{\"a\": 1}");
        assert_eq!(read_line_bounded(&mut input, 16, &mut line).unwrap(), Read::Line);
        assert_eq!(line, b"abc");
        assert_eq!(read_line_bounded(&mut input, 16, &mut line).unwrap(), Read::End);
        // A line exactly at the limit passes; one byte more does not, and the reader stops
        // within one buffer of the limit (here 4 bytes), not at the end of the flood.
        let mut exact = std::io::Cursor::new(b"0123456789abcdef\n".to_vec());
        assert_eq!(read_line_bounded(&mut exact, 16, &mut line).unwrap(), Read::Line);
        let mut reader = BufReader::with_capacity(4, std::io::Cursor::new(vec![b'x'; 1 << 20]));
        assert_eq!(read_line_bounded(&mut reader, 16, &mut line).unwrap(), Read::TooLong);
        assert!(line.len() <= 16);
        assert!(reader.get_ref().position() <= 16 + 4, "read {} bytes", reader.get_ref().position());
    }

    #[test]
    fn answers_are_parsed_strictly() {
        let parse = |text: &str| parse_answer(&serde_json::from_str(text).unwrap());
        assert_eq!(parse(r#"{"heading_deg": 12.5}"#), Ok(Answer::Heading { heading_deg: 12.5 }));
        assert_eq!(parse(r#"{"position": [1, 2.5]}"#), Ok(Answer::Position { position: MapPoint::new(1.0, 2.5) }));
        for bad in
            [r#"[1, 2]"#, r#"{"heading_deg": "north"}"#, r#"{"position": [1]}"#, r#"{"position": [1, null]}"#, r#"{}"#]
        {
            assert!(parse(bad).is_err(), "{bad}");
        }
        assert!(parse(r#"{"heading_deg": 1, "position": [0, 0]}"#).unwrap_err().contains("not both"));
        let ranked = |text: &str, k| parse_ranked(&serde_json::from_str(text).unwrap(), k);
        let r = ranked(r#"{"position": [1, 2], "alternatives": [[3, 4], [5, 6], [7, 8]]}"#, 3).unwrap();
        assert_eq!(r.positions, vec![MapPoint::new(1.0, 2.0), MapPoint::new(3.0, 4.0), MapPoint::new(5.0, 6.0)]);
        assert_eq!(r.answer, Answer::Position { position: MapPoint::new(1.0, 2.0) });
        assert_eq!(ranked(r#"{"position": [1, 2]}"#, 5).unwrap().positions.len(), 1);
        assert!(ranked(r#"{"heading_deg": 1, "alternatives": [[3, 4]]}"#, 5).unwrap_err().contains("position"));
        assert!(ranked(r#"{"position": [1, 2], "alternatives": [[3]]}"#, 5).is_err());
        assert!(ranked(r#"{"position": [1, 2], "alternatives": 3}"#, 5).is_err());
    }
}
