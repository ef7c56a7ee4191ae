//! The challenge's state in SQLite (WAL): teams with salted token hashes, and submissions
//! with their status. The schema is migrated by the server itself (`PRAGMA user_version`); a
//! missing, corrupt or newer database is refused, never made again over the old one.

use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use rusqlite::{params, Connection, OpenFlags, OptionalExtension};
use sha2::{Digest, Sha256};

/// The schema, one migration per version: version N is the first N applied.
const MIGRATIONS: &[&str] = &["CREATE TABLE teams (
        id INTEGER PRIMARY KEY,
        name TEXT NOT NULL UNIQUE,
        salt BLOB NOT NULL,
        token_hash BLOB NOT NULL,
        created_s INTEGER NOT NULL
    );
    CREATE TABLE submissions (
        id INTEGER PRIMARY KEY,
        team_id INTEGER NOT NULL REFERENCES teams(id),
        phase TEXT NOT NULL,
        sha256 TEXT NOT NULL,
        file_name TEXT NOT NULL,
        bytes INTEGER NOT NULL,
        family TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'scored', 'failed')),
        reason TEXT,
        created_s INTEGER NOT NULL,
        started_s INTEGER,
        finished_s INTEGER,
        attempts INTEGER NOT NULL DEFAULT 0,
        sr25_ideal REAL,
        sr25_disturbed REAL,
        scores TEXT
    );
    CREATE INDEX submissions_by_status ON submissions (status, id);
    CREATE INDEX submissions_by_team ON submissions (team_id, phase, created_s);"];

pub fn now_s() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_secs()).unwrap_or(i64::MAX))
}

/// A team, as a token names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Team {
    pub id: i64,
    pub name: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Queued,
    Running,
    Scored,
    Failed,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Scored => "scored",
            Status::Failed => "failed",
        }
    }

    fn parse(text: &str) -> Status {
        match text {
            "queued" => Status::Queued,
            "running" => Status::Running,
            "scored" => Status::Scored,
            _ => Status::Failed,
        }
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Submission {
    pub id: i64,
    #[serde(skip)]
    pub team_id: i64,
    pub team: String,
    pub phase: String,
    pub sha256: String,
    pub file_name: String,
    pub bytes: i64,
    pub family: String,
    pub status: Status,
    pub reason: Option<String>,
    pub created_s: i64,
    pub started_s: Option<i64>,
    pub finished_s: Option<i64>,
    pub attempts: i64,
    pub sr25_ideal: Option<f64>,
    pub sr25_disturbed: Option<f64>,
    /// The scored run's rates with their intervals, JSON ([`super::worker::Scores`]).
    #[serde(skip)]
    pub scores: Option<String>,
}

/// What a new submission records.
pub struct NewSubmission<'a> {
    pub team_id: i64,
    pub phase: &'a str,
    pub sha256: &'a str,
    pub file_name: &'a str,
    pub bytes: u64,
    pub family: &'a str,
}

#[derive(Debug)]
pub struct Store {
    conn: Connection,
}

fn configure(conn: &Connection, path: &Path) -> Result<()> {
    conn.busy_timeout(std::time::Duration::from_secs(10))?;
    let mode: String = conn
        .query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))
        .with_context(|| format!("{}: not a SQLite database", path.display()))?;
    if mode != "wal" {
        bail!("{}: the database would not switch to WAL (journal mode {mode})", path.display());
    }
    conn.execute_batch("PRAGMA foreign_keys = ON; PRAGMA synchronous = NORMAL;")?;
    Ok(())
}

fn migrate(conn: &mut Connection, path: &Path) -> Result<()> {
    let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    let known = i64::try_from(MIGRATIONS.len()).unwrap_or(i64::MAX);
    if version > known {
        bail!(
            "{}: schema version {version} is newer than this uavnav's ({known}); run the uavnav that made it",
            path.display()
        );
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(usize::try_from(version).unwrap_or(0)) {
        let tx = conn.transaction()?;
        tx.execute_batch(sql)
            .with_context(|| format!("{}: migrating the schema to version {}", path.display(), i + 1))?;
        tx.pragma_update(None, "user_version", i + 1)?;
        tx.commit()?;
    }
    Ok(())
}

impl Store {
    /// Makes a new database at `path`; refuses one that exists.
    ///
    /// # Errors
    /// An existing file, or one SQLite cannot make.
    pub fn create(path: &Path) -> Result<Store> {
        if path.exists() {
            bail!("{}: a database is already there; it is kept (remove it yourself to start over)", path.display());
        }
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_CREATE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let mut conn = Connection::open_with_flags(path, flags)
            .with_context(|| format!("{}: cannot make the database", path.display()))?;
        configure(&conn, path)?;
        migrate(&mut conn, path)?;
        Ok(Store { conn })
    }

    /// Opens an existing database: checks it, migrates its schema.
    ///
    /// # Errors
    /// A missing file (it is not made), a file that is not a SQLite database or fails its
    /// integrity check, or a newer schema.
    pub fn open(path: &Path) -> Result<Store> {
        if !path.is_file() {
            bail!("{}: no database (a new challenge starts with `uavnav serve init --config FILE`)", path.display());
        }
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let mut conn = Connection::open_with_flags(path, flags)
            .with_context(|| format!("{}: cannot open the database", path.display()))?;
        let check: std::result::Result<String, _> = conn.query_row("PRAGMA quick_check", [], |r| r.get(0));
        match check {
            Ok(ok) if ok == "ok" => {}
            Ok(problem) => bail!("{}: the database is corrupt ({problem}); it is left as it is", path.display()),
            Err(e) => bail!("{}: not a readable SQLite database ({e}); it is left as it is", path.display()),
        }
        configure(&conn, path)?;
        migrate(&mut conn, path)?;
        Ok(Store { conn })
    }

    /// Submissions per status.
    pub fn counts(&self) -> Result<Vec<(String, i64)>> {
        let mut statement =
            self.conn.prepare("SELECT status, COUNT(*) FROM submissions GROUP BY status ORDER BY status")?;
        let rows = statement.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<std::result::Result<_, _>>()?)
    }

    /// `PRAGMA integrity_check`'s answer.
    pub fn integrity(&self) -> Result<String> {
        Ok(self.conn.query_row("PRAGMA integrity_check", [], |r| r.get(0))?)
    }

    /// Adds a team: its token, shown once (only its salted hash is stored).
    ///
    /// # Errors
    /// A name taken or not of letters, digits, `-`, `_` and spaces (1 to 64).
    pub fn add_team(&self, name: &str) -> Result<String> {
        let valid = !name.trim().is_empty()
            && name.len() <= 64
            && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | ' '));
        if !valid {
            bail!("team name {name:?}: expected 1 to 64 letters, digits, spaces, - or _");
        }
        let taken: Option<i64> =
            self.conn.query_row("SELECT id FROM teams WHERE name = ?1", [name], |r| r.get(0)).optional()?;
        if taken.is_some() {
            bail!("team {name:?} exists already");
        }
        let mut salt = [0u8; 16];
        let mut secret = [0u8; 32];
        getrandom::fill(&mut salt).map_err(|e| anyhow::anyhow!("no randomness from the system: {e}"))?;
        getrandom::fill(&mut secret).map_err(|e| anyhow::anyhow!("no randomness from the system: {e}"))?;
        let secret_hex = hex(&secret);
        self.conn.execute(
            "INSERT INTO teams (name, salt, token_hash, created_s) VALUES (?1, ?2, ?3, ?4)",
            params![name, salt.to_vec(), token_hash(&salt, &secret_hex), now_s()],
        )?;
        let id = self.conn.last_insert_rowid();
        Ok(format!("{id}.{secret_hex}"))
    }

    /// The team a token belongs to, if any.
    pub fn team_of_token(&self, token: &str) -> Result<Option<Team>> {
        let Some((id, secret)) = token.trim().split_once('.') else { return Ok(None) };
        let Ok(id) = id.parse::<i64>() else { return Ok(None) };
        if secret.len() != 64 || !secret.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Ok(None);
        }
        let row: Option<(String, Vec<u8>, Vec<u8>)> = self
            .conn
            .query_row("SELECT name, salt, token_hash FROM teams WHERE id = ?1", [id], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .optional()?;
        Ok(row.and_then(|(name, salt, stored)| {
            constant_time_eq(&token_hash(&salt, secret), &stored).then_some(Team { id, name })
        }))
    }

    pub fn teams(&self) -> Result<Vec<Team>> {
        let mut statement = self.conn.prepare("SELECT id, name FROM teams ORDER BY id")?;
        let rows = statement.query_map([], |r| Ok(Team { id: r.get(0)?, name: r.get(1)? }))?;
        Ok(rows.collect::<std::result::Result<_, _>>()?)
    }

    /// The times (seconds) of a team's submissions to a phase since `since_s`, oldest first,
    /// and the count of all of them.
    pub fn quota_use(&self, team_id: i64, phase: &str, since_s: i64) -> Result<(Vec<i64>, u32)> {
        let mut statement = self.conn.prepare(
            "SELECT created_s FROM submissions WHERE team_id = ?1 AND phase = ?2 AND created_s > ?3 ORDER BY created_s",
        )?;
        let recent = statement
            .query_map(params![team_id, phase, since_s], |r| r.get(0))?
            .collect::<std::result::Result<Vec<i64>, _>>()?;
        let total: u32 = self.conn.query_row(
            "SELECT COUNT(*) FROM submissions WHERE team_id = ?1 AND phase = ?2",
            params![team_id, phase],
            |r| r.get(0),
        )?;
        Ok((recent, total))
    }

    /// Queues a submission: its id.
    pub fn add_submission(&self, new: &NewSubmission<'_>) -> Result<i64> {
        self.conn.execute(
            "INSERT INTO submissions (team_id, phase, sha256, file_name, bytes, family, status, created_s)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'queued', ?7)",
            params![
                new.team_id,
                new.phase,
                new.sha256,
                new.file_name,
                i64::try_from(new.bytes).unwrap_or(i64::MAX),
                new.family,
                now_s()
            ],
        )?;
        Ok(self.conn.last_insert_rowid())
    }

    fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Submission> {
        Ok(Submission {
            id: r.get(0)?,
            team_id: r.get(1)?,
            team: r.get(2)?,
            phase: r.get(3)?,
            sha256: r.get(4)?,
            file_name: r.get(5)?,
            bytes: r.get(6)?,
            family: r.get(7)?,
            status: Status::parse(&r.get::<_, String>(8)?),
            reason: r.get(9)?,
            created_s: r.get(10)?,
            started_s: r.get(11)?,
            finished_s: r.get(12)?,
            attempts: r.get(13)?,
            sr25_ideal: r.get(14)?,
            sr25_disturbed: r.get(15)?,
            scores: r.get(16)?,
        })
    }

    const COLUMNS: &'static str =
        "s.id, s.team_id, t.name, s.phase, s.sha256, s.file_name, s.bytes, s.family, s.status,
        s.reason, s.created_s, s.started_s, s.finished_s, s.attempts, s.sr25_ideal, s.sr25_disturbed, s.scores";

    pub fn submission(&self, id: i64) -> Result<Option<Submission>> {
        let sql =
            format!("SELECT {} FROM submissions s JOIN teams t ON t.id = s.team_id WHERE s.id = ?1", Store::COLUMNS);
        Ok(self.conn.query_row(&sql, [id], Store::row).optional()?)
    }

    /// The submissions that meet `condition` (SQL over `s`, the submissions), newest first.
    fn select(&self, condition: &str, values: impl rusqlite::Params) -> Result<Vec<Submission>> {
        let sql = format!(
            "SELECT {} FROM submissions s JOIN teams t ON t.id = s.team_id WHERE {condition} ORDER BY s.id DESC",
            Store::COLUMNS
        );
        let mut statement = self.conn.prepare(&sql)?;
        let rows = statement.query_map(values, Store::row)?;
        Ok(rows.collect::<std::result::Result<_, _>>()?)
    }

    /// A team's submissions, newest first.
    pub fn team_submissions(&self, team_id: i64) -> Result<Vec<Submission>> {
        self.select("s.team_id = ?1", [team_id])
    }

    /// A phase's scored submissions, newest first.
    pub fn scored(&self, phase: &str) -> Result<Vec<Submission>> {
        self.select("s.phase = ?1 AND s.status = 'scored'", [phase])
    }

    /// Takes the oldest queued submission for a worker: it is running from now.
    pub fn claim(&self) -> Result<Option<Submission>> {
        let id: Option<i64> = self
            .conn
            .query_row(
                "UPDATE submissions SET status = 'running', started_s = ?1, attempts = attempts + 1
                 WHERE id = (SELECT id FROM submissions WHERE status = 'queued' ORDER BY id LIMIT 1)
                 RETURNING id",
                [now_s()],
                |r| r.get(0),
            )
            .optional()?;
        match id {
            Some(id) => self.submission(id),
            None => Ok(None),
        }
    }

    /// Puts back in the queue what was running when the server stopped: their runs resume
    /// from their journals. The count.
    pub fn requeue_running(&self) -> Result<usize> {
        Ok(self.conn.execute("UPDATE submissions SET status = 'queued' WHERE status = 'running'", [])?)
    }

    pub fn finish_scored(&self, id: i64, ideal: Option<f64>, disturbed: Option<f64>, scores: &str) -> Result<()> {
        self.conn.execute(
            "UPDATE submissions SET status = 'scored', finished_s = ?2, sr25_ideal = ?3, sr25_disturbed = ?4,
             scores = ?5, reason = NULL WHERE id = ?1",
            params![id, now_s(), ideal, disturbed, scores],
        )?;
        Ok(())
    }

    pub fn finish_failed(&self, id: i64, reason: &str) -> Result<()> {
        self.conn.execute(
            "UPDATE submissions SET status = 'failed', finished_s = ?2, reason = ?3 WHERE id = ?1",
            params![id, now_s(), reason],
        )?;
        Ok(())
    }
}

fn token_hash(salt: &[u8], secret_hex: &str) -> Vec<u8> {
    let mut hasher = Sha256::new();
    hasher.update(salt);
    hasher.update(secret_hex.as_bytes());
    hasher.finalize().to_vec()
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    bytes.iter().fold(String::with_capacity(bytes.len() * 2), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_names_its_team_and_nothing_else_does() {
        let dir = tempfile_dir("tokens");
        let store = Store::create(&dir.join("db.sqlite")).unwrap();
        let token = store.add_team("alpha").unwrap();
        let other = store.add_team("beta").unwrap();
        assert_eq!(store.team_of_token(&token).unwrap().unwrap().name, "alpha");
        assert_eq!(store.team_of_token(&other).unwrap().unwrap().name, "beta");
        let (id, secret) = token.split_once('.').unwrap();
        let mut flipped = secret.to_string();
        flipped.replace_range(0..1, if secret.starts_with('0') { "1" } else { "0" });
        for wrong in [format!("{id}.{flipped}"), id.to_string(), "x.y".into(), String::new(), format!("9{token}")] {
            assert!(store.team_of_token(&wrong).unwrap().is_none(), "{wrong}");
        }
        assert!(store.add_team("alpha").is_err(), "a name twice");
        assert!(store.add_team("../etc").is_err());
        // Only the salted hash is stored.
        let stored: Vec<u8> =
            store.conn.query_row("SELECT token_hash FROM teams WHERE name = 'alpha'", [], |r| r.get(0)).unwrap();
        assert!(!String::from_utf8_lossy(&stored).contains(secret));
    }

    #[test]
    fn a_missing_corrupt_or_newer_database_is_refused_and_left_alone() {
        let dir = tempfile_dir("refusals");
        let missing = dir.join("none.sqlite");
        assert!(Store::open(&missing).unwrap_err().to_string().contains("no database"));
        assert!(!missing.exists(), "a missing database is not made");
        let corrupt = dir.join("corrupt.sqlite");
        std::fs::write(&corrupt, b"this is not a database, but someone's file").unwrap();
        let err = Store::open(&corrupt).unwrap_err().to_string();
        assert!(err.contains("corrupt.sqlite"), "{err}");
        assert_eq!(std::fs::read(&corrupt).unwrap(), b"this is not a database, but someone's file");
        assert!(Store::create(&corrupt).is_err(), "create never writes over a file");
        let newer = dir.join("newer.sqlite");
        drop(Store::create(&newer).unwrap());
        Connection::open(&newer).unwrap().pragma_update(None, "user_version", 99).unwrap();
        assert!(Store::open(&newer).unwrap_err().to_string().contains("newer"));
    }

    #[test]
    fn the_queue_hands_each_submission_to_one_worker_and_requeues_the_running_on_restart() {
        let dir = tempfile_dir("queue");
        let path = dir.join("db.sqlite");
        let store = Store::create(&path).unwrap();
        let token = store.add_team("alpha").unwrap();
        let team = store.team_of_token(&token).unwrap().unwrap();
        let new = |sha| NewSubmission {
            team_id: team.id,
            phase: "dev",
            sha256: sha,
            file_name: "m.onnx",
            bytes: 3,
            family: "angle",
        };
        let a = store.add_submission(&new("a")).unwrap();
        let b = store.add_submission(&new("b")).unwrap();
        let other = Store::open(&path).unwrap();
        assert_eq!(store.claim().unwrap().unwrap().id, a);
        assert_eq!(other.claim().unwrap().unwrap().id, b);
        assert!(store.claim().unwrap().is_none());
        drop(other);
        drop(store);
        let store = Store::open(&path).unwrap();
        assert_eq!(store.requeue_running().unwrap(), 2);
        let again = store.claim().unwrap().unwrap();
        assert_eq!((again.id, again.attempts), (a, 2));
        assert_eq!(store.integrity().unwrap(), "ok");
    }

    fn tempfile_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("uavnav-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
