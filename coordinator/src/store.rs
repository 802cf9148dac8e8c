//! The job store: one SQLite file holding every job's spec, its state
//! machine (queued → running → succeeded / failed / cancelled), its event
//! history and its checkpoints' index. Writes are transactions, so a
//! crash loses at most the write in flight, never a job.

use std::path::Path;
use std::sync::Mutex;

use mqmt_proto::v1::{
    CheckpointInfo, Evaluation, Job, JobEvent, JobSpec, JobState, Notice, Progress, StateChange,
    job_event::Kind,
};
use prost::Message;
use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use crate::{Error, Result};

/// The longest job id accepted.
pub const MAX_JOB_ID: usize = 64;

/// Checks that `id` is a job id this store could have made: lower-case
/// letters, digits and dashes only, so no request can name a path.
pub fn valid_job_id(id: &str) -> Result<()> {
    let ok = !id.is_empty()
        && id.len() <= MAX_JOB_ID
        && id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(Error::Invalid(format!(
            "job id {:?}: expected up to {MAX_JOB_ID} lower-case letters, digits and dashes",
            id.chars().take(80).collect::<String>()
        )))
    }
}

/// Whether a job in `state` is over.
pub fn is_final(state: JobState) -> bool {
    matches!(
        state,
        JobState::Succeeded | JobState::Failed | JobState::Cancelled
    )
}

/// Whether the state machine allows `from` → `to`.
pub fn allowed(from: JobState, to: JobState) -> bool {
    use JobState::*;
    matches!(
        (from, to),
        (Queued, Running)
            | (Queued, Cancelled)
            | (Running, Succeeded)
            | (Running, Failed)
            | (Running, Cancelled)
            | (Running, Queued)
    )
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// The job store.
pub struct Store {
    /// The one connection that writes (each write is a transaction that
    /// waits for its fsync).
    db: Mutex<Connection>,
    /// Connections that only read: in WAL mode a reader sees every
    /// committed write and never waits for a writer's fsync, so `GetJob`
    /// and the `WatchJob` streams do not queue behind submissions.
    readers: Vec<Mutex<Connection>>,
    next_reader: std::sync::atomic::AtomicUsize,
}

/// Read connections per store.
const READERS: usize = 4;

const SCHEMA: &str = "
PRAGMA journal_mode = WAL;
PRAGMA synchronous = FULL;
PRAGMA wal_autocheckpoint = 64;
PRAGMA journal_size_limit = 262144;
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    spec BLOB NOT NULL,
    state INTEGER NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL,
    progress BLOB
);
CREATE TABLE IF NOT EXISTS events (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    seq INTEGER NOT NULL,
    unix_ms INTEGER NOT NULL,
    body BLOB NOT NULL,
    PRIMARY KEY (job_id, seq)
);
CREATE TABLE IF NOT EXISTS checkpoints (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    version INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    size INTEGER NOT NULL,
    phase TEXT NOT NULL,
    env_steps INTEGER NOT NULL,
    PRIMARY KEY (job_id, version)
);
CREATE TABLE IF NOT EXISTS evaluations (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    phase TEXT NOT NULL,
    body BLOB NOT NULL,
    PRIMARY KEY (job_id, phase)
);
";

impl Store {
    /// Opens (creating when new) the store at `path`.
    pub fn open(path: &Path) -> Result<Store> {
        let db = Connection::open(path)
            .map_err(|e| Error::Other(format!("{}: cannot open: {e}", path.display())))?;
        db.execute_batch(SCHEMA)
            .map_err(|e| Error::Other(format!("{}: {e}", path.display())))?;
        let readers = (0..READERS)
            .map(|_| {
                Connection::open_with_flags(
                    path,
                    OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
                )
                .map(Mutex::new)
                .map_err(|e| Error::Other(format!("{}: cannot open: {e}", path.display())))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Store {
            db: Mutex::new(db),
            readers,
            next_reader: Default::default(),
        })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock leaves SQLite consistent (every
        // write is a transaction), so a poisoned lock is still usable.
        self.db.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A read-only connection: a free one if there is one.
    fn reader(&self) -> std::sync::MutexGuard<'_, Connection> {
        let start = self
            .next_reader
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        for i in 0..self.readers.len() {
            if let Ok(c) = self.readers[(start + i) % self.readers.len()].try_lock() {
                return c;
            }
        }
        self.readers[start % self.readers.len()]
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `write`, and once more after [`Store::reclaim`] when it found
    /// the disk full.
    fn reclaiming<T>(&self, write: impl Fn() -> Result<T>) -> Result<T> {
        match write() {
            Err(Error::Full(_)) if self.reclaim() => write(),
            r => r,
        }
    }

    /// Moves the write-ahead log into the database and truncates it,
    /// giving its room back to the disk; returns whether it did. The log
    /// holds every write since the last checkpoint (the job's progress,
    /// its events), and on a nearly full disk it can take the room a new
    /// job needs (on a 2 MB data directory a 600-step job's log grew to
    /// 960 KB before `wal_autocheckpoint` and `journal_size_limit` bound
    /// it).
    pub fn reclaim(&self) -> bool {
        self.db()
            .query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |r| {
                r.get::<_, i64>(0)
            })
            .is_ok_and(|busy| busy == 0)
    }

    /// Stores a new queued job and its first event; returns it.
    pub fn create(&self, spec: &JobSpec) -> Result<Job> {
        self.reclaiming(|| self.create_once(spec))
    }

    fn create_once(&self, spec: &JobSpec) -> Result<Job> {
        let id = format!("j-{:016x}", rand::random::<u64>());
        let now = now_ms();
        let mut db = self.db();
        let tx = db.transaction()?;
        tx.execute(
            "INSERT INTO jobs (id, spec, state, created_ms, updated_ms) VALUES (?1, ?2, ?3, ?4, ?4)",
            params![id, spec.encode_to_vec(), JobState::Queued as i32, now],
        )?;
        append(
            &tx,
            &id,
            now,
            Kind::State(StateChange {
                state: JobState::Queued as i32,
                reason: String::new(),
            }),
        )?;
        tx.commit()?;
        drop(db);
        self.get(&id)
    }

    /// The job `id`, or `NotFound`.
    pub fn get(&self, id: &str) -> Result<Job> {
        valid_job_id(id)?;
        let db = self.reader();
        let row = db
            .query_row(
                "SELECT spec, state, reason, created_ms, updated_ms, progress FROM jobs WHERE id = ?1",
                params![id],
                |r| {
                    Ok((
                        r.get::<_, Vec<u8>>(0)?,
                        r.get::<_, i32>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, i64>(4)?,
                        r.get::<_, Option<Vec<u8>>>(5)?,
                    ))
                },
            )
            .optional()?;
        let Some((spec, state, reason, created, updated, progress)) = row else {
            return Err(Error::NotFound(format!("no job {id}")));
        };
        let mut job = Job {
            id: id.to_string(),
            spec: Some(JobSpec::decode(&spec[..])?),
            state,
            reason,
            created_unix_ms: created,
            updated_unix_ms: updated,
            progress: progress.map(|p| Progress::decode(&p[..])).transpose()?,
            ..Job::default()
        };
        let mut stmt = db.prepare_cached(
            "SELECT version, sha256, size, phase, env_steps FROM checkpoints WHERE job_id = ?1 ORDER BY version",
        )?;
        job.checkpoints = stmt
            .query_map(params![id], |r| {
                Ok(CheckpointInfo {
                    version: r.get(0)?,
                    sha256: r.get(1)?,
                    size: r.get::<_, i64>(2)? as u64,
                    phase: r.get(3)?,
                    env_steps: r.get::<_, i64>(4)? as u64,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        let mut stmt = db
            .prepare_cached("SELECT body FROM evaluations WHERE job_id = ?1 ORDER BY phase DESC")?;
        job.evaluations = stmt
            .query_map(params![id], |r| r.get::<_, Vec<u8>>(0))?
            .map(|b| Ok(Evaluation::decode(&b?[..])?))
            .collect::<Result<_>>()?;
        Ok(job)
    }

    /// The newest `limit` jobs, newest first.
    pub fn list(&self, limit: usize) -> Result<Vec<Job>> {
        let ids: Vec<String> = {
            let db = self.reader();
            let mut stmt =
                db.prepare_cached("SELECT id FROM jobs ORDER BY created_ms DESC, id LIMIT ?1")?;
            stmt.query_map(params![limit as i64], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?
        };
        ids.iter().map(|id| self.get(id)).collect()
    }

    /// The jobs in `state`, oldest first.
    pub fn in_state(&self, state: JobState) -> Result<Vec<String>> {
        let db = self.reader();
        let mut stmt =
            db.prepare_cached("SELECT id FROM jobs WHERE state = ?1 ORDER BY created_ms, id")?;
        let ids = stmt
            .query_map(params![state as i32], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        Ok(ids)
    }

    /// How many jobs are in each state that has any.
    pub fn counts(&self) -> Result<Vec<(JobState, u64)>> {
        let db = self.reader();
        let mut stmt = db.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state")?;
        let rows = stmt
            .query_map([], |r| Ok((r.get::<_, i32>(0)?, r.get::<_, i64>(1)?)))?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        Ok(rows
            .into_iter()
            .map(|(s, n)| {
                (
                    JobState::try_from(s).unwrap_or(JobState::Unspecified),
                    n as u64,
                )
            })
            .collect())
    }

    /// The oldest queued job, if any.
    pub fn next_queued(&self) -> Result<Option<String>> {
        let db = self.reader();
        Ok(db
            .query_row(
                "SELECT id FROM jobs WHERE state = ?1 ORDER BY created_ms, id LIMIT 1",
                params![JobState::Queued as i32],
                |r| r.get(0),
            )
            .optional()?)
    }

    /// Moves job `id` to `to` (with `reason`) if the state machine allows
    /// it, recording the event; returns the job's state afterwards and
    /// whether it moved.
    pub fn transition(&self, id: &str, to: JobState, reason: &str) -> Result<(JobState, bool)> {
        self.reclaiming(|| self.transition_once(id, to, reason))
    }

    fn transition_once(&self, id: &str, to: JobState, reason: &str) -> Result<(JobState, bool)> {
        valid_job_id(id)?;
        let mut db = self.db();
        let tx = db.transaction()?;
        let from: Option<i32> = tx
            .query_row("SELECT state FROM jobs WHERE id = ?1", params![id], |r| {
                r.get(0)
            })
            .optional()?;
        let Some(from) = from else {
            return Err(Error::NotFound(format!("no job {id}")));
        };
        let from = JobState::try_from(from).unwrap_or(JobState::Unspecified);
        if !allowed(from, to) {
            return Ok((from, false));
        }
        let now = now_ms();
        tx.execute(
            "UPDATE jobs SET state = ?2, reason = ?3, updated_ms = ?4 WHERE id = ?1",
            params![id, to as i32, reason, now],
        )?;
        append(
            &tx,
            id,
            now,
            Kind::State(StateChange {
                state: to as i32,
                reason: reason.to_string(),
            }),
        )?;
        tx.commit()?;
        Ok((to, true))
    }

    /// Records progress (kept as the job's latest, and as an event).
    pub fn progress(&self, id: &str, p: &Progress) -> Result<()> {
        valid_job_id(id)?;
        let mut db = self.db();
        let tx = db.transaction()?;
        let now = now_ms();
        let n = tx.execute(
            "UPDATE jobs SET progress = ?2, updated_ms = ?3 WHERE id = ?1",
            params![id, p.encode_to_vec(), now],
        )?;
        if n == 0 {
            return Err(Error::NotFound(format!("no job {id}")));
        }
        append(&tx, id, now, Kind::Progress(p.clone()))?;
        tx.commit()?;
        Ok(())
    }

    /// Records a greedy test (kept as the phase's latest, and as an event).
    pub fn evaluation(&self, id: &str, e: &Evaluation) -> Result<()> {
        valid_job_id(id)?;
        let mut db = self.db();
        let tx = db.transaction()?;
        exists(&tx, id)?;
        tx.execute(
            "INSERT OR REPLACE INTO evaluations (job_id, phase, body) VALUES (?1, ?2, ?3)",
            params![id, e.phase, e.encode_to_vec()],
        )?;
        append(&tx, id, now_ms(), Kind::Evaluation(e.clone()))?;
        tx.commit()?;
        Ok(())
    }

    /// Records a notice: something that happened to the job's processes.
    pub fn notice(&self, id: &str, n: &Notice) -> Result<()> {
        valid_job_id(id)?;
        let mut db = self.db();
        let tx = db.transaction()?;
        exists(&tx, id)?;
        append(&tx, id, now_ms(), Kind::Notice(n.clone()))?;
        tx.commit()?;
        Ok(())
    }

    /// Records a stored checkpoint as the job's next version; returns it.
    pub fn checkpoint(
        &self,
        id: &str,
        sha256: &str,
        size: u64,
        phase: &str,
        env_steps: u64,
    ) -> Result<CheckpointInfo> {
        valid_job_id(id)?;
        let mut db = self.db();
        let tx = db.transaction()?;
        exists(&tx, id)?;
        let version: u32 = tx.query_row(
            "SELECT COALESCE(MAX(version), 0) + 1 FROM checkpoints WHERE job_id = ?1",
            params![id],
            |r| r.get(0),
        )?;
        let info = CheckpointInfo {
            version,
            sha256: sha256.to_string(),
            size,
            phase: phase.to_string(),
            env_steps,
        };
        tx.execute(
            "INSERT INTO checkpoints (job_id, version, sha256, size, phase, env_steps) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![id, version, sha256, size as i64, phase, env_steps as i64],
        )?;
        append(&tx, id, now_ms(), Kind::Checkpoint(info.clone()))?;
        tx.commit()?;
        Ok(info)
    }

    /// Job `id`'s events numbered after `after`, oldest first (at most
    /// `limit`).
    pub fn events_after(&self, id: &str, after: u64, limit: usize) -> Result<Vec<JobEvent>> {
        valid_job_id(id)?;
        let db = self.reader();
        let mut stmt = db.prepare_cached(
            "SELECT body FROM events WHERE job_id = ?1 AND seq > ?2 ORDER BY seq LIMIT ?3",
        )?;
        stmt.query_map(params![id, after as i64, limit as i64], |r| {
            r.get::<_, Vec<u8>>(0)
        })?
        .map(|b| Ok(JobEvent::decode(&b?[..])?))
        .collect()
    }

    /// Jobs left running by a coordinator that stopped: back to the queue,
    /// so a restart loses none.
    pub fn requeue_running(&self) -> Result<Vec<String>> {
        let ids: Vec<String> = {
            let db = self.db();
            let mut stmt = db.prepare_cached("SELECT id FROM jobs WHERE state = ?1")?;
            stmt.query_map(params![JobState::Running as i32], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?
        };
        for id in &ids {
            self.transition(id, JobState::Queued, "the coordinator restarted")?;
        }
        Ok(ids)
    }
}

fn exists(tx: &rusqlite::Transaction<'_>, id: &str) -> Result<()> {
    let found: Option<i32> = tx
        .query_row("SELECT 1 FROM jobs WHERE id = ?1", params![id], |r| {
            r.get(0)
        })
        .optional()?;
    found
        .map(|_| ())
        .ok_or_else(|| Error::NotFound(format!("no job {id}")))
}

fn append(tx: &rusqlite::Transaction<'_>, id: &str, now: i64, kind: Kind) -> Result<u64> {
    let seq: u64 = tx.query_row(
        "SELECT COALESCE(MAX(seq), 0) + 1 FROM events WHERE job_id = ?1",
        params![id],
        |r| r.get::<_, i64>(0),
    )? as u64;
    let event = JobEvent {
        job_id: id.to_string(),
        seq,
        unix_ms: now,
        kind: Some(kind),
    };
    tx.execute(
        "INSERT INTO events (job_id, seq, unix_ms, body) VALUES (?1, ?2, ?3, ?4)",
        params![id, seq as i64, now, event.encode_to_vec()],
    )?;
    Ok(seq)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A job store's path in a fresh folder, removed with the folder.
    fn temp() -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("jobs.sqlite");
        (dir, path)
    }

    /// A long job's progress does not grow the write-ahead log without
    /// bound (with SQLite's default checkpoint every 1,000 pages it grew
    /// to 960 KB in a 600-step job and filled a small data directory),
    /// and reclaiming truncates it.
    #[test]
    fn the_write_ahead_log_stays_small_and_reclaiming_empties_it() {
        let (_dir, path) = temp();
        let store = Store::open(&path).unwrap();
        let job = store.create(&JobSpec::default()).unwrap();
        assert!(store.transition(&job.id, JobState::Running, "").unwrap().1);
        let wal = path.with_extension("sqlite-wal");
        let mut largest = 0;
        for step in 0..2_000 {
            let p = Progress {
                phase: "train".into(),
                env_steps: step,
                total_steps: 2_000,
                ..Progress::default()
            };
            store.progress(&job.id, &p).unwrap();
            largest = largest.max(std::fs::metadata(&wal).unwrap().len());
        }
        // 64 pages of 4 KB between checkpoints, and the log cut back to
        // 256 KB after each.
        assert!(largest < 400_000, "the log grew to {largest} bytes");
        assert!(store.reclaim());
        assert_eq!(std::fs::metadata(&wal).unwrap().len(), 0);
        assert_eq!(
            store.get(&job.id).unwrap().progress.unwrap().env_steps,
            1_999
        );
    }

    #[test]
    fn a_job_walks_its_state_machine_and_survives_a_reopen() {
        let (_dir, path) = temp();
        let store = Store::open(&path).unwrap();
        let spec = JobSpec {
            name: "home".into(),
            steps: 1000,
            ..JobSpec::default()
        };
        let job = store.create(&spec).unwrap();
        assert_eq!(job.state(), JobState::Queued);
        assert_eq!(
            store.next_queued().unwrap().as_deref(),
            Some(job.id.as_str())
        );
        // Not allowed: queued straight to succeeded.
        let (state, moved) = store.transition(&job.id, JobState::Succeeded, "").unwrap();
        assert_eq!((state, moved), (JobState::Queued, false));
        assert!(store.transition(&job.id, JobState::Running, "").unwrap().1);
        store.checkpoint(&job.id, "ab", 10, "train", 1000).unwrap();
        let second = store.checkpoint(&job.id, "cd", 12, "adapt", 200).unwrap();
        assert_eq!(second.version, 2);
        assert!(
            store
                .transition(&job.id, JobState::Succeeded, "")
                .unwrap()
                .1
        );
        // Final: nothing moves it again.
        assert!(
            !store
                .transition(&job.id, JobState::Cancelled, "")
                .unwrap()
                .1
        );
        drop(store);
        let store = Store::open(&path).unwrap();
        let back = store.get(&job.id).unwrap();
        assert_eq!(back.state(), JobState::Succeeded);
        assert_eq!(back.spec, Some(spec));
        assert_eq!(back.checkpoints.len(), 2);
        let events = store.events_after(&job.id, 0, 100).unwrap();
        let seqs: Vec<u64> = events.iter().map(|e| e.seq).collect();
        assert_eq!(seqs, vec![1, 2, 3, 4, 5]);
        assert_eq!(store.events_after(&job.id, 3, 100).unwrap().len(), 2);
    }

    #[test]
    fn running_jobs_go_back_to_the_queue_after_a_restart() {
        let (_dir, path) = temp();
        let store = Store::open(&path).unwrap();
        let job = store.create(&JobSpec::default()).unwrap();
        store.transition(&job.id, JobState::Running, "").unwrap();
        assert_eq!(store.requeue_running().unwrap(), vec![job.id.clone()]);
        assert_eq!(store.get(&job.id).unwrap().state(), JobState::Queued);
    }

    #[test]
    fn ids_that_could_name_a_path_are_refused() {
        for bad in [
            "",
            "../etc/passwd",
            "a/b",
            "J-1",
            "x".repeat(65).as_str(),
            "a b",
        ] {
            assert!(matches!(valid_job_id(bad), Err(Error::Invalid(_))), "{bad}");
        }
        valid_job_id("j-00ff").unwrap();
        let (_dir, path) = temp();
        let store = Store::open(&path).unwrap();
        assert!(matches!(store.get("j-0"), Err(Error::NotFound(_))));
        assert!(matches!(store.get("../x"), Err(Error::Invalid(_))));
    }
}
