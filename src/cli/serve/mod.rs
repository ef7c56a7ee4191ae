//! `uavnav serve`: a challenge on one machine. Teams submit ONNX models over HTTP; a queue in
//! SQLite hands them to workers that score each with a `uavnav bench` child process; each
//! phase's leaderboard is made again after every scored submission.
//!
//! ```text
//! uavnav serve init --config challenge.toml        # the state folder and its database
//! uavnav serve team add "Team A" --config challenge.toml   # prints the team's token once
//! uavnav serve --config challenge.toml             # the server and its workers
//! uavnav submit --server http://127.0.0.1:8080 --token T --phase dev model.onnx
//! ```

mod archive;
mod board;
pub mod config;
mod http;
mod pages;
mod slurm;
pub mod store;
mod worker;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use config::Config;
use store::Store;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = false)]
pub struct ServeArgs {
    /// The challenge's config (TOML: dataset, state folder, address, phases, quotas)
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    action: Option<ServeAction>,
}

#[derive(Subcommand)]
enum ServeAction {
    /// Make the state folder and its database (refuses an existing database)
    Init,
    /// The queue (submissions per status) and the database's integrity check; exits 1 if it fails
    Status,
    /// The challenge's teams
    Team {
        #[command(subcommand)]
        action: TeamAction,
    },
}

#[derive(Subcommand)]
enum TeamAction {
    /// Add a team and print its token, once (only a salted hash of it is stored)
    Add { name: String },
    /// List the teams
    List,
}

fn read_config(args: &ServeArgs) -> Result<Config> {
    let path = args.config.as_deref().context("--config FILE is needed (the challenge's TOML)")?;
    Config::read(path)
}

pub fn run_serve(args: ServeArgs) -> Result<ExitCode> {
    let config = read_config(&args)?;
    match &args.action {
        Some(ServeAction::Init) => {
            for dir in [config.state.clone(), config.blobs(), config.runs(), config.boards()] {
                std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot make it", dir.display()))?;
            }
            Store::create(&config.database())?;
            println!("made {} (phases: {})", config.database().display(), phase_names(&config));
            Ok(ExitCode::SUCCESS)
        }
        Some(ServeAction::Team { action: TeamAction::Add { name } }) => {
            let token = Store::open(&config.database())?.add_team(name)?;
            eprintln!("team {name:?} added; its token (shown once, give it to the team):");
            println!("{token}");
            Ok(ExitCode::SUCCESS)
        }
        Some(ServeAction::Team { action: TeamAction::List }) => {
            for team in Store::open(&config.database())?.teams()? {
                println!("{}\t{}", team.id, team.name);
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(ServeAction::Status) => {
            let store = Store::open(&config.database())?;
            for (status, count) in store.counts()? {
                println!("{status}\t{count}");
            }
            let integrity = store.integrity()?;
            println!("integrity_check\t{integrity}");
            Ok(if integrity == "ok" { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        None => serve(config),
    }
}

fn phase_names(config: &Config) -> String {
    config.phases.iter().map(|p| p.name.as_str()).collect::<Vec<_>>().join(", ")
}

/// Bytes a `process:` archive may unpack to: four times the upload limit, at most 1 GiB.
fn archive_limit(config: &Config) -> u64 {
    (config.max_upload_bytes * 4).min(1 << 30)
}

fn serve(config: Config) -> Result<ExitCode> {
    if config.process_archives {
        // Archives run in bench's sandbox or not at all: refuse to take them without one.
        uavnav::adapter::sandbox::Sandbox::new(None, uavnav::adapter::sandbox::Limits::default(), &[], &[])
            .with_context(|| format!("{}: process_archives = true needs the sandbox", config.path.display()))?;
    }
    let store = Store::open(&config.database())?;
    let requeued = store.requeue_running()?;
    for dir in [config.blobs(), config.runs(), config.boards()] {
        std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot make it", dir.display()))?;
    }
    // Uploads refused or cut off by a crash leave temporary files; none is a submission.
    if let Ok(entries) = std::fs::read_dir(config.blobs()) {
        for entry in entries.flatten() {
            if entry.file_name().to_string_lossy().starts_with(".incoming-") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    let exe = std::env::current_exe().context("cannot find the uavnav binary to run evaluations with")?;
    let shared = Arc::new(worker::Shared {
        config: config.clone(),
        store: Mutex::new(store),
        exe,
        stop: AtomicBool::new(false),
        boards: Mutex::new(()),
        baselines_taken: Mutex::new(std::collections::BTreeSet::new()),
        baseline_scores: Mutex::new(std::collections::BTreeMap::new()),
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(config.address))
        .with_context(|| format!("cannot listen on {}", config.address))?;
    let address = listener.local_addr()?;
    let workers = worker::start(&shared, config.workers);
    eprintln!(
        "serving {} on http://{address}/ (phases: {}; {} worker(s){})",
        config.path.display(),
        phase_names(&config),
        config.workers,
        if requeued > 0 { format!("; {requeued} interrupted evaluation(s) queued again") } else { String::new() }
    );
    let app = http::router(Arc::clone(&shared));
    let served = runtime.block_on(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async {
                let interrupt = tokio::signal::ctrl_c();
                let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
                tokio::select! {
                    _ = interrupt => {}
                    () = async { if let Some(t) = terminate.as_mut() { t.recv().await; } else { std::future::pending::<()>().await } } => {}
                }
            })
            .await
    });
    shared.stop.store(true, Ordering::Relaxed);
    for handle in workers {
        let _ = handle.join();
    }
    served.context("the HTTP server")?;
    eprintln!("stopped; running evaluations resume at the next start");
    Ok(ExitCode::SUCCESS)
}
