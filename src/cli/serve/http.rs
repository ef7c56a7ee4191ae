//! The HTTP API and pages. Every submission route wants a team's token (`Authorization:
//! Bearer T`, or the cookie the submission form sets); a team sees only its own submissions,
//! and another team's id answers 404 as a missing one does.

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Multipart, Path as UrlPath, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::board;
use super::pages;
use super::store::{now_s, NewSubmission, Status, Store, Submission, Team};
use super::worker::{blob_path, progress, Shared, PROCESS_FAMILY};

pub const TOKEN_COOKIE: &str = "uavnav_token";

/// A refusal: its status and what it says.
pub struct Refusal(pub StatusCode, pub String);

impl IntoResponse for Refusal {
    fn into_response(self) -> Response {
        (self.0, Json(serde_json::json!({ "error": self.1 }))).into_response()
    }
}

fn internal(e: impl std::fmt::Display) -> Refusal {
    Refusal(StatusCode::INTERNAL_SERVER_ERROR, format!("server error: {e}"))
}

pub fn router(shared: Arc<Shared>) -> Router {
    // The body may exceed the file's limit by the multipart framing and the small fields.
    let body_limit = usize::try_from(shared.config.max_upload_bytes).unwrap_or(usize::MAX).saturating_add(64 * 1024);
    Router::new()
        .route("/", get(index))
        .route("/api/submissions", post(submit).get(list))
        .route("/api/submissions/{id}", get(status_json))
        .route("/submissions/{id}", get(status_page))
        .route("/api/submissions/{id}/log", get(run_log))
        .route("/api/submissions/{id}/results", get(run_results))
        .route("/leaderboard/{phase}", get(board_page))
        .route("/api/leaderboard/{phase}", get(board_json))
        .route("/leaderboard/{phase}/report/{*file}", get(report_file))
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(shared)
}

fn token_of(headers: &HeaderMap) -> Option<String> {
    if let Some(value) = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()) {
        return value.strip_prefix("Bearer ").map(|t| t.trim().to_string());
    }
    let cookies = headers.get(header::COOKIE).and_then(|v| v.to_str().ok())?;
    cookies.split(';').find_map(|c| c.trim().strip_prefix(&format!("{TOKEN_COOKIE}=")).map(str::to_string))
}

fn team(shared: &Shared, token: Option<&str>) -> Result<Team, Refusal> {
    let unauthorised =
        || Refusal(StatusCode::UNAUTHORIZED, "a team token is needed (Authorization: Bearer TOKEN)".into());
    let token = token.ok_or_else(unauthorised)?;
    shared.store().team_of_token(token).map_err(internal)?.ok_or_else(unauthorised)
}

/// A team's own submission, or 404 (another team's looks missing).
fn own(shared: &Shared, team: &Team, id: i64) -> Result<Submission, Refusal> {
    match shared.store().submission(id).map_err(internal)? {
        Some(s) if s.team_id == team.id => Ok(s),
        _ => Err(Refusal(StatusCode::NOT_FOUND, format!("no submission {id} of team {}", team.name))),
    }
}

/// The submission `id` of the team whose token the request carries.
fn owned(shared: &Shared, headers: &HeaderMap, id: i64) -> Result<Submission, Refusal> {
    let team = team(shared, token_of(headers).as_deref())?;
    own(shared, &team, id)
}

async fn index(State(shared): State<Arc<Shared>>) -> Html<String> {
    Html(pages::index(&shared.config))
}

/// What the form or the client sent, the file already on disk under a temporary name.
struct Upload {
    token: Option<String>,
    phase: Option<String>,
    file: Option<(String, std::path::PathBuf, u64, String)>,
}

/// Removes the temporary file of a refused upload.
struct Incoming(Option<std::path::PathBuf>);

impl Drop for Incoming {
    fn drop(&mut self) {
        if let Some(path) = self.0.take() {
            let _ = std::fs::remove_file(path);
        }
    }
}

fn check_file_name(name: &str) -> Result<(), Refusal> {
    let bad = name.is_empty()
        || name.len() > 200
        || name.contains(['/', '\\', '\0'])
        || name.split('.').all(str::is_empty)
        || name.contains("..");
    if bad {
        return Err(Refusal(
            StatusCode::BAD_REQUEST,
            format!(
                "file name {name:?}: a plain file name is expected, not a path (it is stored by its sha256 anyway)"
            ),
        ));
    }
    Ok(())
}

/// Reads a refused request's body to its end (or to the body limit, or a broken part) without
/// keeping any of it.
async fn discard(mut multipart: Multipart) {
    while let Ok(Some(mut field)) = multipart.next_field().await {
        while let Ok(Some(_)) = field.chunk().await {}
    }
}

async fn read_upload(shared: &Shared, mut multipart: Multipart, incoming: &mut Incoming) -> Result<Upload, Refusal> {
    let limit = shared.config.max_upload_bytes;
    let broken = |e: axum::extract::multipart::MultipartError| {
        let status = e.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            Refusal(status, format!("the upload is larger than max_upload_mb ({} MiB)", limit / (1024 * 1024)))
        } else {
            Refusal(StatusCode::BAD_REQUEST, format!("a broken multipart body: {}", e.body_text()))
        }
    };
    let mut upload = Upload { token: None, phase: None, file: None };
    while let Some(mut field) = multipart.next_field().await.map_err(broken)? {
        let name = field.name().unwrap_or_default().to_string();
        match name.as_str() {
            "token" | "phase" => {
                let text = field.text().await.map_err(broken)?;
                if text.len() > 256 {
                    return Err(Refusal(StatusCode::BAD_REQUEST, format!("field {name:?} is too long")));
                }
                if name == "token" {
                    upload.token = Some(text.trim().to_string());
                } else {
                    upload.phase = Some(text.trim().to_string());
                }
            }
            "file" => {
                if upload.file.is_some() {
                    return Err(Refusal(StatusCode::BAD_REQUEST, "one file per submission".into()));
                }
                let file_name = field.file_name().unwrap_or_default().to_string();
                check_file_name(&file_name)?;
                let mut random = [0u8; 8];
                getrandom::fill(&mut random).map_err(internal)?;
                let temp = shared.config.blobs().join(format!(".incoming-{}", super::store::hex(&random)));
                incoming.0 = Some(temp.clone());
                let mut out = tokio::fs::File::create(&temp).await.map_err(internal)?;
                let (mut bytes, mut hasher) = (0u64, Sha256::new());
                while let Some(chunk) = field.chunk().await.map_err(broken)? {
                    bytes += chunk.len() as u64;
                    if bytes > limit {
                        return Err(Refusal(
                            StatusCode::PAYLOAD_TOO_LARGE,
                            format!("the file is larger than max_upload_mb ({} MiB)", limit / (1024 * 1024)),
                        ));
                    }
                    hasher.update(&chunk);
                    out.write_all(&chunk).await.map_err(internal)?;
                }
                out.flush().await.map_err(internal)?;
                out.sync_all().await.map_err(internal)?;
                upload.file = Some((file_name, temp, bytes, super::store::hex(&hasher.finalize())));
            }
            other => {
                return Err(Refusal(StatusCode::BAD_REQUEST, format!("unknown field {other:?} (token, phase, file)")))
            }
        }
    }
    Ok(upload)
}

/// The ONNX contract's verdict on the uploaded file: its family.
fn contract_family(shared: &Shared, path: &std::path::Path, file_name: &str) -> Result<String, Refusal> {
    use uavnav::adapter::onnx::contract;
    let refuse = |e: contract::ContractError| {
        let text = e.to_string().replace(&path.display().to_string(), file_name);
        Refusal(StatusCode::UNPROCESSABLE_ENTITY, format!("not scored: {text}"))
    };
    let bytes = contract::read_model_bytes(path).map_err(refuse)?;
    let model = contract::decode(path, &bytes).map_err(refuse)?;
    let found = contract::inspect(path, &model, shared.config.classes, shared.config.frame).map_err(refuse)?;
    Ok(found.output.family().to_string())
}

fn quota(store: &Store, team: &Team, phase: &super::config::Phase) -> Result<(), Refusal> {
    let now = now_s();
    let (recent, total) = store.quota_use(team.id, &phase.name, now - 86_400).map_err(internal)?;
    if let Some(limit) = phase.total {
        if total >= limit {
            return Err(Refusal(
                StatusCode::TOO_MANY_REQUESTS,
                format!("team {} has used all {limit} submissions of phase {}", team.name, phase.name),
            ));
        }
    }
    if let Some(limit) = phase.per_day {
        if recent.len() >= limit as usize {
            let oldest = recent.len() - limit as usize;
            let next = recent[oldest] + 86_400;
            return Err(Refusal(
                StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "team {} has made {limit} submissions to phase {} in the last 24 hours; the next is allowed at {} ({} min from now)",
                    team.name,
                    phase.name,
                    pages::utc(next),
                    (next - now + 59) / 60
                ),
            ));
        }
    }
    Ok(())
}

async fn submit(State(shared): State<Arc<Shared>>, headers: HeaderMap, multipart: Multipart) -> Response {
    match accept(&shared, &headers, multipart).await {
        Ok((id, via_form, token)) => {
            if via_form {
                let cookie = format!("{TOKEN_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict");
                let mut response = Redirect::to(&format!("/submissions/{id}")).into_response();
                if let Ok(value) = HeaderValue::from_str(&cookie) {
                    response.headers_mut().insert(header::SET_COOKIE, value);
                }
                response
            } else {
                let body =
                    serde_json::json!({ "id": id, "status": "queued", "status_url": format!("/api/submissions/{id}") });
                (StatusCode::ACCEPTED, Json(body)).into_response()
            }
        }
        Err(refusal) => refusal.into_response(),
    }
}

async fn accept(shared: &Shared, headers: &HeaderMap, multipart: Multipart) -> Result<(i64, bool, String), Refusal> {
    // A token in the Authorization header is checked before the body is stored; the body is
    // still read to its end (within the body limit, discarded), because a client that is
    // still sending when the connection closes sees a broken pipe instead of the refusal.
    if headers.contains_key(header::AUTHORIZATION) {
        if let Err(refusal) = team(shared, token_of(headers).as_deref()) {
            discard(multipart).await;
            return Err(refusal);
        }
    }
    let mut incoming = Incoming(None);
    let upload = read_upload(shared, multipart, &mut incoming).await?;
    let via_form = upload.token.is_some();
    let token = upload.token.clone().or_else(|| token_of(headers));
    let team = team(shared, token.as_deref())?;
    let phase_name = upload.phase.ok_or_else(|| Refusal(StatusCode::BAD_REQUEST, "no phase field".into()))?;
    let phase = shared.config.phase(&phase_name).cloned().ok_or_else(|| {
        let names: Vec<&str> = shared.config.phases.iter().map(|p| p.name.as_str()).collect();
        Refusal(StatusCode::BAD_REQUEST, format!("no phase {phase_name:?} (phases: {})", names.join(", ")))
    })?;
    let (file_name, temp, bytes, sha256) =
        upload.file.ok_or_else(|| Refusal(StatusCode::BAD_REQUEST, "no file field".into()))?;
    // Refused early when the quota is used up, and checked again as the submission is added.
    quota(&shared.store(), &team, &phase)?;
    let family = if super::archive::is_gzip(&temp) {
        if !shared.config.process_archives {
            return Err(Refusal(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("{file_name}: a gzipped archive, and this challenge takes ONNX files only (process_archives is off)"),
            ));
        }
        super::archive::check(&temp, super::archive_limit(&shared.config))
            .map_err(|e| Refusal(StatusCode::UNPROCESSABLE_ENTITY, format!("not scored: {file_name}: {e:#}")))?;
        PROCESS_FAMILY.to_string()
    } else {
        contract_family(shared, &temp, &file_name)?
    };
    let blob = blob_path(&shared.config, &sha256, &family);
    // One request at a time from here: the quota and the insert see the same submissions.
    let store = shared.store();
    quota(&store, &team, &phase)?;
    if blob.is_file() {
        // The same bytes were sent before: stored once.
        let _ = std::fs::remove_file(&temp);
    } else {
        std::fs::rename(&temp, &blob).map_err(internal)?;
    }
    incoming.0 = None;
    let new = NewSubmission {
        team_id: team.id,
        phase: &phase.name,
        sha256: &sha256,
        file_name: &file_name,
        bytes,
        family: &family,
    };
    let id = store.add_submission(&new).map_err(internal)?;
    Ok((id, via_form, token.unwrap_or_default()))
}

/// A submission as its team sees it: scores hidden while the phase's are closed, progress while
/// it runs.
fn view(shared: &Shared, submission: &Submission) -> serde_json::Value {
    let mut value = serde_json::to_value(submission).unwrap_or_default();
    let open = shared.config.phase(&submission.phase).is_none_or(|p| p.scores_open);
    if !open {
        value["sr25_ideal"] = serde_json::Value::Null;
        value["sr25_disturbed"] = serde_json::Value::Null;
        value["scores_hidden"] = serde_json::Value::Bool(true);
    }
    if submission.status == Status::Running {
        if let Some((done, total)) = progress(&shared.config, submission) {
            value["progress"] = serde_json::json!({ "flights_done": done, "flights": total });
        }
    }
    value
}

async fn list(State(shared): State<Arc<Shared>>, headers: HeaderMap) -> Result<Json<serde_json::Value>, Refusal> {
    let team = team(&shared, token_of(&headers).as_deref())?;
    let all = shared.store().team_submissions(team.id).map_err(internal)?;
    Ok(Json(serde_json::Value::Array(all.iter().map(|s| view(&shared, s)).collect())))
}

async fn status_json(
    State(shared): State<Arc<Shared>>,
    headers: HeaderMap,
    UrlPath(id): UrlPath<i64>,
) -> Result<Json<serde_json::Value>, Refusal> {
    let submission = owned(&shared, &headers, id)?;
    Ok(Json(view(&shared, &submission)))
}

async fn status_page(
    State(shared): State<Arc<Shared>>,
    headers: HeaderMap,
    UrlPath(id): UrlPath<i64>,
) -> Result<Html<String>, Refusal> {
    let submission = owned(&shared, &headers, id)?;
    Ok(Html(pages::status(&view(&shared, &submission))))
}

/// What of a run's log a team is shown: its last 64 KiB.
const LOG_TAIL: u64 = 64 * 1024;

/// The last `LOG_TAIL` bytes of a file, as text.
fn tail_of(path: &std::path::Path) -> Option<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = std::fs::File::open(path).ok()?;
    let len = file.metadata().ok()?.len();
    file.seek(SeekFrom::Start(len.saturating_sub(LOG_TAIL))).ok()?;
    let mut bytes = Vec::new();
    file.take(LOG_TAIL).read_to_end(&mut bytes).ok()?;
    Some(String::from_utf8_lossy(&bytes).into_owned())
}

/// A run's log, its team's only: bench's (or, on Slurm, the merge's and each task's), the last
/// 64 KiB of each. A hidden phase's logs are not shown: they would tell its routes and rates.
async fn run_log(
    State(shared): State<Arc<Shared>>,
    headers: HeaderMap,
    UrlPath(id): UrlPath<i64>,
) -> Result<Response, Refusal> {
    let submission = owned(&shared, &headers, id)?;
    if shared.config.phase(&submission.phase).is_none_or(|p| p.hidden) {
        return Err(Refusal(
            StatusCode::NOT_FOUND,
            format!("phase {} is hidden: its logs are not shown", submission.phase),
        ));
    }
    let runs = shared.config.runs();
    let mut parts: Vec<std::path::PathBuf> = vec![runs.join(format!("{id}.log"))];
    if let Ok(entries) = std::fs::read_dir(runs.join(format!("{id}.slurm"))) {
        let mut logs: Vec<_> =
            entries.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "out")).collect();
        logs.sort();
        parts.extend(logs);
    }
    let text: Vec<String> = parts
        .iter()
        .filter_map(|p| tail_of(p).map(|t| format!("== {}\n{t}", p.file_name().unwrap_or_default().to_string_lossy())))
        .collect();
    if text.is_empty() {
        return Err(Refusal(
            StatusCode::NOT_FOUND,
            format!("submission {id} has no log yet ({})", submission.status.as_str()),
        ));
    }
    Ok(([(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text.join("\n")).into_response())
}

/// A scored run's results, its team's only: bench's results.json for an open phase; for a
/// hidden one its rates and metrics per set only (no flight, so no track of a hidden route),
/// and nothing while the phase's scores are closed.
async fn run_results(
    State(shared): State<Arc<Shared>>,
    headers: HeaderMap,
    UrlPath(id): UrlPath<i64>,
) -> Result<Response, Refusal> {
    let submission = owned(&shared, &headers, id)?;
    let phase = phase_of(&shared, &submission.phase)?;
    let run = super::worker::run_dir(&shared.config, id);
    let missing =
        || Refusal(StatusCode::NOT_FOUND, format!("submission {id} has no results ({})", submission.status.as_str()));
    if !run.join("results.json").is_file() {
        return Err(missing());
    }
    if !phase.scores_open {
        return Err(Refusal(
            StatusCode::NOT_FOUND,
            format!("phase {}'s scores are hidden until the host opens them", phase.name),
        ));
    }
    if phase.hidden {
        let results = uavnav::report::RunResults::read(&run).map_err(internal)?;
        return Ok(Json(serde_json::to_value(results.summary()).map_err(internal)?).into_response());
    }
    let bytes = tokio::fs::read(run.join("results.json")).await.map_err(internal)?;
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

fn phase_of(shared: &Shared, name: &str) -> Result<super::config::Phase, Refusal> {
    shared.config.phase(name).cloned().ok_or_else(|| Refusal(StatusCode::NOT_FOUND, format!("no phase {name:?}")))
}

async fn board_page(
    State(shared): State<Arc<Shared>>,
    UrlPath(phase): UrlPath<String>,
) -> Result<Html<String>, Refusal> {
    let phase = phase_of(&shared, &phase)?;
    let entries = board::entries(&shared, &phase.name).map_err(internal)?;
    let baselines = board::baselines(&shared, &phase.name);
    let report = !phase.hidden && board::report_file(&shared, &phase.name, "index.html").is_some();
    Ok(Html(pages::board(&phase, &entries, &baselines, report)))
}

async fn board_json(
    State(shared): State<Arc<Shared>>,
    UrlPath(phase): UrlPath<String>,
) -> Result<Json<serde_json::Value>, Refusal> {
    let phase = phase_of(&shared, &phase)?;
    if !phase.scores_open {
        return Ok(Json(serde_json::json!({ "phase": phase.name, "scores_hidden": true, "entries": [] })));
    }
    let entries = board::entries(&shared, &phase.name).map_err(internal)?;
    let rows: Vec<_> = entries
        .iter()
        .enumerate()
        .map(|(i, (s, scores))| serde_json::json!({ "rank": i + 1, "team": s.team, "submission": s.id, "scores": scores }))
        .collect();
    let baselines: Vec<_> = board::baselines(&shared, &phase.name)
        .iter()
        .map(|(b, scores)| serde_json::json!({ "baseline": b.name, "scores": scores }))
        .collect();
    Ok(Json(serde_json::json!({ "phase": phase.name, "entries": rows, "baselines": baselines })))
}

async fn report_file(
    State(shared): State<Arc<Shared>>,
    UrlPath((phase, file)): UrlPath<(String, String)>,
) -> Result<Response, Refusal> {
    let phase = phase_of(&shared, &phase)?;
    let missing = || Refusal(StatusCode::NOT_FOUND, format!("no {file} in the {} report", phase.name));
    if phase.hidden || !phase.scores_open {
        return Err(missing());
    }
    let path = board::report_file(&shared, &phase.name, &file).ok_or_else(missing)?;
    let bytes = tokio::fs::read(&path).await.map_err(internal)?;
    let kind = match path.extension().and_then(|e| e.to_str()) {
        Some("html") => "text/html; charset=utf-8",
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("csv") => "text/csv; charset=utf-8",
        Some("json") => "application/json",
        _ => "text/plain; charset=utf-8",
    };
    Ok(([(header::CONTENT_TYPE, kind)], bytes).into_response())
}
