//! Headless Chromium driven over the Chrome DevTools Protocol, for tests that use a page as a
//! reader does: fill a form, choose a file, press a button, follow where it leads. The
//! protocol runs over `--remote-debugging-pipe` (Chromium reads commands on fd 3 and writes
//! answers and events on fd 4, each message a JSON text ended by a NUL byte), so no websocket
//! client is needed.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::{FromRawFd, RawFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tempfile::TempDir;

/// The Chromium that scripts/setup.sh installs (Debian's `chromium`), found on PATH.
pub fn chromium() -> PathBuf {
    for name in ["chromium", "chromium-browser", "google-chrome"] {
        for dir in std::env::var("PATH").unwrap_or_default().split(':') {
            let path = Path::new(dir).join(name);
            if path.is_file() {
                return path;
            }
        }
    }
    panic!("no chromium on PATH: scripts/setup.sh installs the Debian package `chromium`");
}

/// A pipe's (read, write) ends, both close-on-exec.
fn pipe() -> (RawFd, RawFd) {
    let mut fds = [0; 2];
    // SAFETY: pipe2 writes two descriptors into the array it is given.
    let rc = unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) };
    assert_eq!(rc, 0, "pipe2: {}", std::io::Error::last_os_error());
    (fds[0], fds[1])
}

/// One page of a headless Chromium with a fresh profile, killed when dropped.
pub struct Page {
    child: Child,
    commands: File,
    messages: Receiver<Value>,
    session: String,
    next: u64,
    _profile: TempDir,
}

const TIMEOUT: Duration = Duration::from_secs(60);

impl Page {
    pub fn open() -> Page {
        let profile = tempfile::tempdir().unwrap();
        let (their_commands, our_commands) = pipe();
        let (our_messages, their_messages) = pipe();
        let mut command = Command::new(chromium());
        command
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--remote-debugging-pipe"])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        // SAFETY: only async-signal-safe calls between fork and exec. The ends are first moved
        // above fd 10 so that placing one on 3 or 4 cannot close the other; dup2 leaves the
        // copies on 3 and 4 open across exec.
        unsafe {
            command.pre_exec(move || {
                let read = libc::fcntl(their_commands, libc::F_DUPFD, 10);
                let write = libc::fcntl(their_messages, libc::F_DUPFD, 10);
                if read < 0 || write < 0 || libc::dup2(read, 3) < 0 || libc::dup2(write, 4) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = command.spawn().unwrap();
        // SAFETY: each descriptor came from pipe2 above and is owned by exactly one File.
        let (commands, messages, theirs) = unsafe {
            (File::from_raw_fd(our_commands), File::from_raw_fd(our_messages), [their_commands, their_messages])
        };
        for fd in theirs {
            // SAFETY: our copies of the child's ends, closed once so that its exit ends our reads.
            unsafe { libc::close(fd) };
        }
        let (sender, receiver) = channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::new(messages);
            loop {
                let mut message = Vec::new();
                match reader.read_until(0, &mut message) {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {
                        message.pop();
                        let Ok(value) = serde_json::from_slice::<Value>(&message) else { continue };
                        if sender.send(value).is_err() {
                            return;
                        }
                    }
                }
            }
        });
        let mut page = Page { child, commands, messages: receiver, session: String::new(), next: 0, _profile: profile };
        let target = page.call("Target.createTarget", json!({"url": "about:blank"}));
        let attached = page.call("Target.attachToTarget", json!({"targetId": target["targetId"], "flatten": true}));
        page.session = attached["sessionId"].as_str().unwrap().to_string();
        page
    }

    /// Sends one command (to the page once attached) and returns its result; panics on a
    /// protocol error or when Chromium does not answer within a minute.
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let mut message = json!({"id": id, "method": method, "params": params});
        if !self.session.is_empty() {
            message["sessionId"] = json!(self.session);
        }
        let mut bytes = serde_json::to_vec(&message).unwrap();
        bytes.push(0);
        self.commands.write_all(&bytes).unwrap();
        let deadline = Instant::now() + TIMEOUT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let answer =
                self.messages.recv_timeout(left).unwrap_or_else(|_| panic!("Chromium did not answer {method}"));
            if answer["id"].as_u64() == Some(id) {
                assert!(answer.get("error").is_none(), "{method}: {}", answer["error"]);
                return answer["result"].clone();
            }
        }
    }

    /// The value of a JavaScript expression evaluated in the page.
    pub fn eval(&mut self, expression: &str) -> Value {
        let result = self.call("Runtime.evaluate", json!({"expression": expression, "returnByValue": true}));
        assert!(result.get("exceptionDetails").is_none(), "{expression}: {}", result["exceptionDetails"]);
        result["result"]["value"].clone()
    }

    /// Waits until the page at a path starting with `path` has loaded; returns its path.
    pub fn wait_for(&mut self, path: &str) -> String {
        let deadline = Instant::now() + TIMEOUT;
        loop {
            let state = self.eval("[location.pathname, document.readyState]");
            let (at, ready) = (state[0].as_str().unwrap_or(""), state[1].as_str().unwrap_or(""));
            if at.starts_with(path) && ready == "complete" {
                return at.to_string();
            }
            assert!(Instant::now() < deadline, "the page stayed at {at} ({ready}), not {path}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Loads `url` and waits for it.
    pub fn goto(&mut self, url: &str) {
        self.call("Page.navigate", json!({"url": url}));
        let path = url.split_once("://").map_or(url, |(_, rest)| rest.find('/').map_or("/", |i| &rest[i..]));
        self.wait_for(path);
    }

    /// The page's visible text.
    pub fn text(&mut self) -> String {
        self.eval("document.body.innerText").as_str().unwrap_or_default().to_string()
    }

    /// Puts `file` in the file input that `selector` finds, as a reader choosing it would.
    pub fn choose_file(&mut self, selector: &str, file: &Path) {
        let root = self.call("DOM.getDocument", json!({}))["root"]["nodeId"].clone();
        let node = self.call("DOM.querySelector", json!({"nodeId": root, "selector": selector}))["nodeId"].clone();
        assert_ne!(node, json!(0), "no element {selector}");
        self.call("DOM.setFileInputFiles", json!({"nodeId": node, "files": [file.display().to_string()]}));
    }
}

impl Drop for Page {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
