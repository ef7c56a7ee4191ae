//! `uavnav submit`: sends an ONNX model to a challenge server (`uavnav serve`) and, with
//! `--wait`, follows it until it is scored or fails.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;

#[derive(Args)]
pub struct SubmitArgs {
    /// The server, e.g. http://127.0.0.1:8080
    #[arg(long)]
    server: String,
    /// The team's token (as `uavnav serve team add` printed it) [or $UAVNAV_TOKEN]
    #[arg(long)]
    token: Option<String>,
    /// The phase to submit to
    #[arg(long)]
    phase: String,
    /// Follow the submission until it is scored or fails, printing its progress
    #[arg(long)]
    wait: bool,
    /// The ONNX model
    file: PathBuf,
}

/// Largest file this client sends, as the server's default limit is far below.
const MAX_FILE: u64 = 2 * 1024 * 1024 * 1024;

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(600)))
        .build()
        .into()
}

/// A response's JSON and status, or the server's refusal as an error.
fn answer(response: Result<ureq::http::Response<ureq::Body>, ureq::Error>, server: &str) -> Result<serde_json::Value> {
    let mut response = response.with_context(|| format!("{server}: no answer"))?;
    let status = response.status();
    let text = response.body_mut().with_config().limit(16 * 1024 * 1024).read_to_string().unwrap_or_default();
    let value: serde_json::Value = serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text));
    if !status.is_success() {
        let reason = value.get("error").and_then(|e| e.as_str()).map_or_else(|| value.to_string(), str::to_string);
        bail!("{server}: refused ({status}): {reason}");
    }
    Ok(value)
}

pub fn run_submit(args: SubmitArgs) -> Result<ExitCode> {
    let server = args.server.trim_end_matches('/').to_string();
    let token = match args.token.clone().or_else(|| std::env::var("UAVNAV_TOKEN").ok()) {
        Some(token) => token,
        None => bail!("--token TOKEN (or $UAVNAV_TOKEN) is needed: the team's token from the host"),
    };
    let size = std::fs::metadata(&args.file).with_context(|| format!("{}: cannot read it", args.file.display()))?.len();
    if size > MAX_FILE {
        bail!("{}: {size} bytes, more than any server takes", args.file.display());
    }
    let bytes = std::fs::read(&args.file).with_context(|| format!("{}: cannot read it", args.file.display()))?;
    let name = args.file.file_name().map(|n| n.to_string_lossy().replace(['"', '\r', '\n'], "_")).unwrap_or_default();
    let mut random = [0u8; 12];
    getrandom::fill(&mut random).map_err(|e| anyhow::anyhow!("no randomness from the system: {e}"))?;
    let boundary = format!("uavnav-{}", super::serve::store::hex(&random));
    let mut body = Vec::with_capacity(bytes.len() + 512);
    body.extend_from_slice(
        format!("--{boundary}\r\nContent-Disposition: form-data; name=\"phase\"\r\n\r\n{}\r\n", args.phase).as_bytes(),
    );
    body.extend_from_slice(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n\
             Content-Type: application/octet-stream\r\n\r\n"
        )
        .as_bytes(),
    );
    body.extend_from_slice(&bytes);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    let agent = agent();
    let sent = agent
        .post(format!("{server}/api/submissions"))
        .header("Authorization", format!("Bearer {token}"))
        .header("Content-Type", format!("multipart/form-data; boundary={boundary}"))
        .send(&body[..]);
    let queued = answer(sent, &server)?;
    let id = queued["id"].as_i64().with_context(|| format!("{server}: an answer without an id: {queued}"))?;
    println!("submission {id} queued ({server}/submissions/{id})");
    if !args.wait {
        return Ok(ExitCode::SUCCESS);
    }
    let mut last = String::new();
    loop {
        let got = agent
            .get(format!("{server}/api/submissions/{id}"))
            .header("Authorization", format!("Bearer {token}"))
            .call();
        let status = answer(got, &server)?;
        let state = status["status"].as_str().unwrap_or("?").to_string();
        let line = match status.get("progress") {
            Some(p) => format!("{state}: {} of {} flights", p["flights_done"], p["flights"]),
            None => state.clone(),
        };
        if line != last {
            eprintln!("submission {id}: {line}");
            last = line;
        }
        match state.as_str() {
            "scored" => {
                match (status["sr25_ideal"].as_f64(), status["sr25_disturbed"].as_f64()) {
                    (Some(i), Some(d)) => println!("scored: SR@25 {:.1} % w/o, {:.1} % w/", 100.0 * i, 100.0 * d),
                    _ => println!("scored (the phase's scores are hidden until the host opens them)"),
                }
                return Ok(ExitCode::SUCCESS);
            }
            "failed" => {
                println!("failed: {}", status["reason"].as_str().unwrap_or("no reason given"));
                return Ok(ExitCode::from(1));
            }
            _ => std::thread::sleep(Duration::from_secs(2)),
        }
    }
}
