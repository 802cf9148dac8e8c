//! What the coordinator keeps only in memory: the workers it hears from,
//! the job each holds, and where each running job's roles listen. A
//! coordinator that restarts loses it, and the workers register again.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use mqmt_proto::v1::{JobState, Notice, WorkerRole};

use crate::store::{Store, is_final};

pub(super) struct Worker {
    pub(super) seen: Instant,
    pub(super) host: String,
    pub(super) role: WorkerRole,
    pub(super) job: Option<Held>,
    /// The run a rollout host left (it does not rejoin it).
    pub(super) left: Option<(String, u64)>,
}

/// A job a worker runs: as its learner (`host_index` 0) or as one of its
/// rollout hosts, in one run of the job.
#[derive(Clone)]
pub(super) struct Held {
    pub(super) job: String,
    pub(super) host_index: u32,
    pub(super) run: u64,
}

/// Where one run of a job listens: its learner and its shards (by the
/// rollout worker that announced each).
#[derive(Default)]
pub(super) struct Run {
    pub(super) run: u64,
    pub(super) learner: String,
    pub(super) shards: BTreeMap<String, String>,
}

/// What lives only in memory: the workers, and the running jobs' runs.
#[derive(Default)]
pub(super) struct Live {
    pub(super) workers: HashMap<String, Worker>,
    pub(super) runs: HashMap<String, Run>,
    pub(super) next_run: u64,
}

impl Live {
    /// Drops worker `id`: a learner's job goes back to the queue; a
    /// rollout host's shard leaves its job, which goes on without it.
    pub(super) fn lose(&mut self, store: &Store, id: &str, why: &str) {
        let Some(w) = self.workers.remove(id) else {
            return;
        };
        let Some(held) = w.job else {
            return;
        };
        if w.role == WorkerRole::Rollout {
            let current = self.runs.get_mut(&held.job).filter(|r| r.run == held.run);
            if let Some(run) = current {
                run.shards.remove(id);
                let _ = store.notice(
                    &held.job,
                    &Notice {
                        source: "coordinator".into(),
                        message: format!(
                            "rollout host {} ({}) was lost: {why}",
                            held.host_index, w.host
                        ),
                    },
                );
            }
        } else if self.runs.get(&held.job).is_some_and(|r| r.run == held.run) {
            self.runs.remove(&held.job);
            let _ = store.transition(&held.job, JobState::Queued, why);
        }
    }

    /// Whether the worker's job still needs it.
    pub(super) fn busy(&self, store: &Store, w: &Worker) -> bool {
        let Some(held) = &w.job else {
            return false;
        };
        let current = self.runs.get(&held.job).is_some_and(|r| r.run == held.run);
        let state = store.get(&held.job).map(|j| j.state());
        match w.role {
            WorkerRole::Rollout => current && state.is_ok_and(|s| s == JobState::Running),
            _ => state.is_ok_and(|s| !is_final(s)),
        }
    }

    /// The next job for worker `id`, if one needs it, recorded as held.
    pub(super) fn assign(&mut self, store: &Store, id: &str) -> Option<(Held, WorkerRole)> {
        let w = self.workers.get(id)?;
        if self.busy(store, w) {
            return None;
        }
        let role = w.role;
        if let Some(held) = self.workers.get_mut(id).and_then(|w| w.job.take()) {
            if let Some(run) = self.runs.get_mut(&held.job) {
                run.shards.remove(id);
            }
        }
        if role == WorkerRole::Rollout {
            return self.join_rollout(store, id);
        }
        let queued = store.in_state(JobState::Queued).ok()?;
        for job in queued {
            let Some(spec) = store.get(&job).ok().and_then(|j| j.spec) else {
                continue;
            };
            // A learner-only worker needs rollout hosts to feed it; a
            // job with rollout hosts needs a learner that other hosts can
            // reach, which a whole-job worker (on loopback) is not.
            if (role == WorkerRole::Learner) != (spec.rollout_hosts > 0) {
                continue;
            }
            if !matches!(store.transition(&job, JobState::Running, ""), Ok((_, true))) {
                continue;
            }
            self.next_run += 1;
            let held = Held {
                job: job.clone(),
                host_index: 0,
                run: self.next_run,
            };
            self.runs.insert(
                job,
                Run {
                    run: self.next_run,
                    ..Run::default()
                },
            );
            if let Some(w) = self.workers.get_mut(id) {
                w.job = Some(held.clone());
            }
            let as_role = if spec.rollout_hosts > 0 {
                WorkerRole::Learner
            } else {
                WorkerRole::All
            };
            return Some((held, as_role));
        }
        None
    }

    /// A rollout host's place in the oldest running job short of hosts.
    pub(super) fn join_rollout(&mut self, store: &Store, id: &str) -> Option<(Held, WorkerRole)> {
        let running = store.in_state(JobState::Running).ok()?;
        let left = self.workers.get(id).and_then(|w| w.left.clone());
        for job in running {
            let Some(run) = self.runs.get(&job) else {
                continue;
            };
            if left.as_ref() == Some(&(job.clone(), run.run)) {
                continue;
            }
            let Some(spec) = store.get(&job).ok().and_then(|j| j.spec) else {
                continue;
            };
            let taken: Vec<u32> = self
                .workers
                .values()
                .filter_map(|w| w.job.as_ref().filter(|_| w.role == WorkerRole::Rollout))
                .filter(|h| h.job == job && h.run == run.run)
                .map(|h| h.host_index)
                .collect();
            let Some(index) = (0..spec.rollout_hosts).find(|i| !taken.contains(i)) else {
                continue;
            };
            let held = Held {
                job,
                host_index: index,
                run: run.run,
            };
            if let Some(w) = self.workers.get_mut(id) {
                w.job = Some(held.clone());
            }
            return Some((held, WorkerRole::Rollout));
        }
        None
    }
}
