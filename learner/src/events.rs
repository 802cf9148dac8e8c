//! TensorBoard event files, written as a run goes: `tensorboard --logdir
//! runs/` shows a running job's curves. A small writer on `prost`: an
//! event file is a sequence of TFRecords (a little-endian length, its
//! masked CRC-32C, the bytes, their masked CRC-32C), each an `Event`
//! protocol buffer; the first names the file version, the others carry
//! scalar summaries.
//!
//! [`RunLog`] keeps a phase's `metrics.csv` and its scalars together, so
//! that both hold every greedy test the moment it is measured.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::{Metrics, MetricsLog, WriteError};

/// `tensorflow.Event`, with the fields a scalar log uses.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
    #[prost(message, optional, tag = "7")]
    session_log: Option<SessionLog>,
}

/// `tensorflow.SessionLog`: a `START` at step s tells TensorBoard that
/// the run started again there, and that what it read at steps ≥ s
/// before is stale.
#[derive(Clone, PartialEq, prost::Message)]
struct SessionLog {
    /// 1: START.
    #[prost(int32, tag = "1")]
    status: i32,
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value`, a scalar one.
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// CRC-32C (Castagnoli), as TFRecord frames use it.
fn crc32c(bytes: &[u8]) -> u32 {
    const POLY: u32 = 0x82f6_3b78;
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 == 1 { (c >> 1) ^ POLY } else { c >> 1 };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    !bytes.iter().fold(!0u32, |c, &b| {
        TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8)
    })
}

/// The CRC as TFRecord stores it: rotated and offset, so that a CRC of
/// bytes holding CRCs stays strong.
fn masked_crc(bytes: &[u8]) -> u32 {
    crc32c(bytes).rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// Seconds since the Unix epoch, now.
pub fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An event file of scalars, each event flushed as it is written.
pub struct EventLog {
    path: PathBuf,
    file: std::fs::File,
}

impl EventLog {
    /// Creates a new event file of `phase` in `dir` (creating the
    /// folder), named as TensorBoard expects
    /// (`events.out.tfevents.<time>.<host>.<pid>.<n>.<phase>`).
    pub fn create(dir: &Path, phase: &str) -> Result<EventLog, WriteError> {
        let failed = |path: &Path| {
            let path = path.to_path_buf();
            move |source| WriteError { path, source }
        };
        std::fs::create_dir_all(dir).map_err(failed(dir))?;
        let host = std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty() && h.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'))
            .unwrap_or_else(|| "mqmt".into());
        let wall = now();
        let mut n = 0;
        let (file, path) = loop {
            let path = dir.join(format!(
                "events.out.tfevents.{}.{host}.{}.{n}.{phase}",
                wall as u64,
                std::process::id()
            ));
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                Err(e) => return Err(failed(&path)(e)),
            }
        };
        let mut log = EventLog { path, file };
        log.write(&Event {
            wall_time: wall,
            step: 0,
            file_version: Some("brain.Event:2".into()),
            summary: None,
            session_log: None,
        })?;
        Ok(log)
    }

    /// Where it writes.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &Event) -> Result<(), WriteError> {
        let bytes = record(&prost::Message::encode_to_vec(event));
        self.file
            .write_all(&bytes)
            .and_then(|()| self.file.flush())
            .map_err(|source| WriteError {
                path: self.path.clone(),
                source,
            })
    }

    /// Writes `values` (tag, value) at `step` and `wall_time` (seconds
    /// since the epoch) as one event; NaN values are left out.
    pub fn scalars(
        &mut self,
        step: u64,
        wall_time: f64,
        values: &[(String, f64)],
    ) -> Result<(), WriteError> {
        let value = values
            .iter()
            .filter(|(_, v)| !v.is_nan())
            .map(|(tag, v)| SummaryValue {
                tag: tag.clone(),
                simple_value: Some(*v as f32),
            })
            .collect();
        self.write(&Event {
            wall_time,
            step: step as i64,
            file_version: None,
            summary: Some(Summary { value }),
            session_log: None,
        })
    }

    /// Marks a run that started again at `step`: TensorBoard drops what
    /// it read of steps ≥ `step` from the earlier files.
    pub fn restart_at(&mut self, step: u64) -> Result<(), WriteError> {
        self.write(&Event {
            wall_time: now(),
            step: step as i64,
            file_version: None,
            summary: None,
            session_log: Some(SessionLog { status: 1 }),
        })
    }
}

/// The scalars of one greedy test under `phase` (`train`, `adapt`):
/// `<phase>/mean_normalized`, `success_rate`, `loss`, `epsilon`,
/// `updates_per_sec`, `env_steps_per_sec` (when given) and
/// `<phase>/task/<name>`, each task's normalised reward.
pub fn scalars_of(phase: &str, m: &Metrics, env_steps_per_sec: Option<f64>) -> Vec<(String, f64)> {
    let mut out = vec![
        (format!("{phase}/mean_normalized"), m.mean_normalized()),
        (format!("{phase}/success_rate"), m.success_rate()),
        (format!("{phase}/loss"), m.loss),
        (format!("{phase}/epsilon"), m.epsilon),
        (format!("{phase}/updates_per_sec"), m.updates_per_sec),
    ];
    if let Some(r) = env_steps_per_sec {
        out.push((format!("{phase}/env_steps_per_sec"), r));
    }
    out.extend(
        m.eval
            .iter()
            .map(|r| (format!("{phase}/task/{}", r.name), r.normalized)),
    );
    out
}

/// One phase of a run as it goes: its `metrics.csv` (created with the
/// header of the first test's tasks) and its scalars in an event file.
pub struct RunLog {
    phase: String,
    csv_path: PathBuf,
    csv: Option<MetricsLog>,
    events: EventLog,
    /// The previous test's step and wall time, for env steps/s.
    last: Option<(u64, f64)>,
    /// The tests so far, each step once.
    rows: Vec<Metrics>,
    /// The first write that failed in [`RunLog::keep`], for
    /// [`RunLog::check`].
    failed: Option<WriteError>,
}

impl RunLog {
    /// A log of a fresh run's `phase`, writing `csv` and an event file in
    /// `events_dir`; the folder's earlier event files of the phase go (a
    /// folder is one TensorBoard run).
    pub fn create(phase: &str, csv: &Path, events_dir: &Path) -> Result<RunLog, WriteError> {
        if let Ok(entries) = std::fs::read_dir(events_dir) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if name.starts_with("events.out.tfevents.") && name.ends_with(&format!(".{phase}"))
                {
                    std::fs::remove_file(e.path()).map_err(|source| WriteError {
                        path: e.path(),
                        source,
                    })?;
                }
            }
        }
        Ok(RunLog {
            phase: phase.to_string(),
            csv_path: csv.to_path_buf(),
            csv: None,
            events: EventLog::create(events_dir, phase)?,
            last: None,
            rows: Vec::new(),
            failed: None,
        })
    }

    /// A log of a run of `phase` going on from a checkpoint whose tests
    /// were `rows`: the CSV is written afresh with them, the earlier event
    /// files stay (they hold their scalars, at the times they were made),
    /// and a new one starts with a restart mark after the last of them,
    /// so that TensorBoard drops the tests the earlier run made after its
    /// checkpoint.
    pub fn resume(
        phase: &str,
        csv: &Path,
        events_dir: &Path,
        rows: &[Metrics],
    ) -> Result<RunLog, WriteError> {
        let mut events = EventLog::create(events_dir, phase)?;
        let mut log_csv = None;
        if let Some(first) = rows.first() {
            let names: Vec<String> = first.eval.iter().map(|r| r.name.clone()).collect();
            let mut c = MetricsLog::create(csv, &names)?;
            for m in rows {
                c.append(m)?;
            }
            log_csv = Some(c);
        }
        let last = rows.last().map_or(0, |m| m.step);
        events.restart_at(last + 1)?;
        Ok(RunLog {
            phase: phase.to_string(),
            csv_path: csv.to_path_buf(),
            csv: log_csv,
            events,
            last: None,
            rows: rows.to_vec(),
            failed: None,
        })
    }

    /// The event file it writes.
    pub fn events_path(&self) -> &Path {
        self.events.path()
    }

    /// The tests so far, each step once (what its CSV holds).
    pub fn rows(&self) -> &[Metrics] {
        &self.rows
    }

    /// Records a test made earlier and handed over only now (a per-task
    /// run's tests, joined at its end): its scalars carry no env steps/s,
    /// which its wall time would not measure.
    pub fn record_late(&mut self, m: &Metrics) -> Result<(), WriteError> {
        self.write(m, now(), None)
    }

    /// Records a test from a run's callback, which cannot stop the run:
    /// made now (`live`) or handed over late ([`RunLog::record_late`]).
    /// After the first failure it writes nothing more and keeps the
    /// failure for [`RunLog::check`].
    pub fn keep(&mut self, m: &Metrics, live: bool) {
        if self.failed.is_none() {
            let written = if live {
                self.record(m)
            } else {
                self.record_late(m)
            };
            self.failed = written.err();
        }
    }

    /// The failure [`RunLog::keep`] kept, if any.
    pub fn check(&mut self) -> Result<(), WriteError> {
        self.failed.take().map_or(Ok(()), Err)
    }

    /// Records a test made now.
    pub fn record(&mut self, m: &Metrics) -> Result<(), WriteError> {
        self.record_at(m, now())
    }

    /// Records a test made at `wall_time` (seconds since the epoch).
    pub fn record_at(&mut self, m: &Metrics, wall_time: f64) -> Result<(), WriteError> {
        let rate = self
            .last
            .filter(|&(step, wall)| m.step > step && wall_time > wall)
            .map(|(step, wall)| (m.step - step) as f64 / (wall_time - wall));
        self.last = Some((m.step, wall_time));
        self.write(m, wall_time, rate)
    }

    /// Appends a test. One at a step the log already holds means the run
    /// started again from a checkpoint before it (a service job's learner
    /// that died, seen from its events): the tests from that step on are
    /// dropped from the CSV, rewritten, and from TensorBoard's view, by a
    /// restart mark.
    fn write(&mut self, m: &Metrics, wall_time: f64, rate: Option<f64>) -> Result<(), WriteError> {
        if self.rows.last().is_some_and(|r| r.step >= m.step) {
            self.rows.retain(|r| r.step < m.step);
            let names: Vec<String> = m.eval.iter().map(|r| r.name.clone()).collect();
            let mut csv = MetricsLog::create(&self.csv_path, &names)?;
            for r in &self.rows {
                csv.append(r)?;
            }
            self.csv = Some(csv);
            self.events.restart_at(m.step)?;
        }
        self.rows.push(m.clone());
        if self.csv.is_none() {
            let names: Vec<String> = m.eval.iter().map(|r| r.name.clone()).collect();
            self.csv = Some(MetricsLog::create(&self.csv_path, &names)?);
        }
        if let Some(csv) = self.csv.as_mut() {
            csv.append(m)?;
        }
        self.events
            .scalars(m.step, wall_time, &scalars_of(&self.phase, m, rate))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_at(step: u64, score: f64) -> Metrics {
        Metrics {
            step,
            epsilon: 0.5,
            loss: f64::NAN,
            updates: step,
            updates_per_sec: 1.0,
            eval: vec![crate::TaskResult {
                name: "a".into(),
                formula: "F a".into(),
                success: score > 0.0,
                steps: None,
                discounted_return: score,
                optimal_steps: Some(1),
                normalized: score,
            }],
        }
    }

    /// The events of an event file, its records' CRCs checked.
    fn read_events(path: &Path) -> Vec<Event> {
        let bytes = std::fs::read(path).unwrap();
        let (mut at, mut out) = (0, Vec::new());
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            out.push(<Event as prost::Message>::decode(data).unwrap());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn a_test_at_a_step_seen_before_is_a_restart_from_there() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("m.csv");
        let mut log = RunLog::create("train", &csv, dir.path()).unwrap();
        for (step, score) in [(0, 0.0), (500, 0.1), (1000, 0.2), (500, 0.3), (1000, 0.4)] {
            log.record_at(&test_at(step, score), 1e9 + step as f64)
                .unwrap();
        }
        let text = std::fs::read_to_string(&csv).unwrap();
        let scores: Vec<&str> = text.lines().skip(1).map(|l| &l[l.len() - 6..]).collect();
        assert_eq!(scores, ["0.0000", "0.3000", "0.4000"], "{text}");
        let events = read_events(log.events_path());
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        let restarts: Vec<i64> = events
            .iter()
            .filter(|e| e.session_log.as_ref().is_some_and(|l| l.status == 1))
            .map(|e| e.step)
            .collect();
        assert_eq!(restarts, [500]);
        // A fresh log of the phase in the folder replaces the file.
        let again = RunLog::create("train", &csv, dir.path()).unwrap();
        let files = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .contains("tfevents")
            })
            .count();
        assert_eq!(files, 1);
        drop(again);
    }

    #[test]
    fn crc32c_matches_its_check_value() {
        // The CRC-32C catalogue's check value, and RFC 3720's 32 zero bytes.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
    }

    #[test]
    fn a_record_frames_its_bytes_with_their_length_and_crcs() {
        let r = record(b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[8..12], &masked_crc(&3u64.to_le_bytes()).to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(&r[15..], &masked_crc(b"abc").to_le_bytes());
    }
}
