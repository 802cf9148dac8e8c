//! The server streams that follow the store: a job's events as they are
//! written, and a worker's assignments as jobs come.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use mqmt_proto::v1::{Assignment, JobEvent, WatchJobRequest};
use tokio::sync::{Notify, mpsc};
use tonic::Status;

use super::live::Live;
use crate::store::{Store, is_final};

/// A job's events after `req.after_seq`, then each as it is written, until
/// the job's final state has been sent (or at once with `history_only`).
pub(super) fn job_events(
    store: Arc<Store>,
    changed: Arc<Notify>,
    req: WatchJobRequest,
) -> mpsc::Receiver<Result<JobEvent, Status>> {
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(async move {
        let mut after = req.after_seq;
        loop {
            let notified = changed.notified();
            let events = match store.events_after(&req.job_id, after, 256) {
                Ok(e) => e,
                Err(e) => {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            };
            let fetched = events.len();
            for e in events {
                after = e.seq;
                if tx.send(Ok(e)).await.is_err() {
                    return;
                }
            }
            if fetched == 256 {
                continue;
            }
            if req.history_only {
                return;
            }
            match store.get(&req.job_id) {
                Ok(job) if is_final(job.state()) => {
                    // Everything up to the final state has been sent.
                    if store
                        .events_after(&req.job_id, after, 1)
                        .is_ok_and(|e| e.is_empty())
                    {
                        return;
                    }
                    continue;
                }
                Ok(_) => {}
                Err(e) => {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            }
            tokio::select! {
                _ = notified => {}
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = tx.closed() => return,
            }
        }
    });
    rx
}

/// `worker`'s assignments, one as each job is given it, until it hangs up
/// (its job then goes back to the queue) or is forgotten.
pub(super) fn assignments(
    store: Arc<Store>,
    changed: Arc<Notify>,
    live: Arc<Mutex<Live>>,
    worker: String,
) -> mpsc::Receiver<Result<Assignment, Status>> {
    let (tx, rx) = mpsc::channel(1);
    tokio::spawn(async move {
        loop {
            let notified = changed.notified();
            let next = {
                let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
                if !l.workers.contains_key(&worker) {
                    return;
                }
                l.assign(&store, &worker)
            };
            if let Some((held, role)) = next {
                changed.notify_waiters();
                let spec = store.get(&held.job).ok().and_then(|j| j.spec);
                let sent = tx
                    .send(Ok(Assignment {
                        job_id: held.job.clone(),
                        spec,
                        role: role as i32,
                        host_index: held.host_index,
                        run: held.run,
                    }))
                    .await;
                if sent.is_err() {
                    let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
                    l.lose(&store, &worker, "its worker went away");
                    changed.notify_waiters();
                    return;
                }
                continue;
            }
            tokio::select! {
                _ = notified => {}
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = tx.closed() => {
                    // The worker hung up: a learner's job goes back to
                    // the queue, a rollout host's shard leaves its job.
                    let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
                    l.lose(&store, &worker, "its worker went away");
                    drop(l);
                    changed.notify_waiters();
                    return;
                }
            }
        }
    });
    rx
}
