//! The coordinator's gRPC service: users submit, watch, cancel and download
//! jobs; workers register, take assignments, report progress and upload
//! checkpoints. Everything durable goes through the [`Store`] and the
//! [`Blobs`]; what lives only in memory is which worker holds which job.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::v1::coordinator_server::Coordinator;
use mqmt_proto::v1::{
    Assignment, AssignmentsRequest, CancelJobRequest, DownloadCheckpointRequest, FileChunk,
    GetJobRequest, HeartbeatRequest, HeartbeatResponse, Job, JobEvent, JobSpec, JobState,
    ListJobsRequest, ListJobsResponse, RegisterWorkerRequest, RegisterWorkerResponse,
    ReportRequest, ReportResponse, SubmitJobRequest, UploadCheckpointRequest,
    UploadCheckpointResponse, WatchJobRequest, report_request,
};
use tokio::sync::{Notify, mpsc};
use tokio_stream::{Stream, StreamExt, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};

use crate::blobs::{Blobs, sha256_hex};
use crate::store::{Store, is_final, valid_job_id};
use crate::{Error, Result};

/// Limits on what a request may carry.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Bytes of a map or task file.
    pub max_text: usize,
    /// Actor processes per job.
    pub max_actors: u32,
    /// Bytes of an uploaded checkpoint.
    pub max_checkpoint: u64,
    /// Bytes per streamed chunk.
    pub chunk: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_text: 1 << 20,
            max_actors: 64,
            max_checkpoint: 1 << 30,
            chunk: 1 << 20,
        }
    }
}

/// Checks a job's contents (maps, tasks, settings) before it is queued;
/// `Err` is the reason it is refused.
pub type Validator = dyn Fn(&JobSpec) -> std::result::Result<(), String> + Send + Sync;

/// The heartbeat period workers are told to keep.
pub const HEARTBEAT: Duration = Duration::from_millis(1000);

struct Worker {
    seen: Instant,
    job: Option<String>,
}

/// The coordinator.
pub struct Service {
    store: Arc<Store>,
    blobs: Arc<Blobs>,
    limits: Limits,
    validate: Arc<Validator>,
    workers: Arc<Mutex<HashMap<String, Worker>>>,
    changed: Arc<Notify>,
}

impl Service {
    /// A coordinator over `store` and `blobs`.
    pub fn new(
        store: Arc<Store>,
        blobs: Arc<Blobs>,
        limits: Limits,
        validate: Arc<Validator>,
    ) -> Service {
        let service = Service {
            store,
            blobs,
            limits,
            validate,
            workers: Arc::new(Mutex::new(HashMap::new())),
            changed: Arc::new(Notify::new()),
        };
        service.spawn_reaper();
        service
    }

    fn workers(&self) -> std::sync::MutexGuard<'_, HashMap<String, Worker>> {
        self.workers.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Requeues the jobs of workers whose heartbeats stopped.
    fn spawn_reaper(&self) {
        let (workers, store, changed) = (
            self.workers.clone(),
            self.store.clone(),
            self.changed.clone(),
        );
        if tokio::runtime::Handle::try_current().is_err() {
            return;
        }
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(HEARTBEAT).await;
                let lost: Vec<(String, Option<String>)> = {
                    let mut w = workers.lock().unwrap_or_else(|p| p.into_inner());
                    let dead: Vec<String> = w
                        .iter()
                        .filter(|(_, v)| v.seen.elapsed() > HEARTBEAT * 5)
                        .map(|(k, _)| k.clone())
                        .collect();
                    dead.into_iter()
                        .filter_map(|k| w.remove(&k).map(|v| (k, v.job)))
                        .collect()
                };
                for (_, job) in lost {
                    if let Some(job) = job {
                        let _ = store.transition(&job, JobState::Queued, "its worker was lost");
                    }
                    changed.notify_waiters();
                }
            }
        });
    }

    fn check_spec(&self, spec: &JobSpec) -> Result<()> {
        let texts = [
            ("map_text", &spec.map_text),
            ("tasks_text", &spec.tasks_text),
            ("adapt_map_text", &spec.adapt_map_text),
            ("adapt_tasks_text", &spec.adapt_tasks_text),
            ("config_toml", &spec.config_toml),
        ];
        for (field, text) in texts {
            if text.len() > self.limits.max_text {
                return Err(Error::Invalid(format!(
                    "{field} is {} bytes; the limit is {}",
                    text.len(),
                    self.limits.max_text
                )));
            }
        }
        for (field, text) in [
            ("name", &spec.name),
            ("map_name", &spec.map_name),
            ("tasks_name", &spec.tasks_name),
            ("adapt_map_name", &spec.adapt_map_name),
            ("adapt_tasks_name", &spec.adapt_tasks_name),
        ] {
            if text.len() > 256 {
                return Err(Error::Invalid(format!("{field} is longer than 256 bytes")));
            }
        }
        if spec.actors > self.limits.max_actors {
            return Err(Error::Invalid(format!(
                "actors = {}; the limit is {}",
                spec.actors, self.limits.max_actors
            )));
        }
        if spec.map_text.trim().is_empty() || spec.tasks_text.trim().is_empty() {
            return Err(Error::Invalid("a job needs map_text and tasks_text".into()));
        }
        if spec.adapt_map_text.trim().is_empty() != spec.adapt_tasks_text.trim().is_empty() {
            return Err(Error::Invalid(
                "adaptation needs both adapt_map_text and adapt_tasks_text".into(),
            ));
        }
        (self.validate)(spec).map_err(Error::Invalid)
    }

    fn worker_job(&self, worker: &str) -> Result<Option<String>> {
        let w = self.workers();
        let v = w
            .get(worker)
            .ok_or_else(|| Error::NotFound(format!("no worker {worker}: register again")))?;
        Ok(v.job.clone())
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Coordinator for Service {
    async fn submit_job(
        &self,
        request: Request<SubmitJobRequest>,
    ) -> std::result::Result<Response<Job>, Status> {
        let spec = request
            .into_inner()
            .spec
            .ok_or_else(|| Status::invalid_argument("the request has no spec"))?;
        self.check_spec(&spec)?;
        let job = self.store.create(&spec)?;
        self.changed.notify_waiters();
        Ok(Response::new(job))
    }

    async fn get_job(
        &self,
        request: Request<GetJobRequest>,
    ) -> std::result::Result<Response<Job>, Status> {
        Ok(Response::new(self.store.get(&request.into_inner().job_id)?))
    }

    async fn list_jobs(
        &self,
        request: Request<ListJobsRequest>,
    ) -> std::result::Result<Response<ListJobsResponse>, Status> {
        let limit = match request.into_inner().limit {
            0 => 100,
            n => n.min(10_000) as usize,
        };
        Ok(Response::new(ListJobsResponse {
            jobs: self.store.list(limit)?,
        }))
    }

    type WatchJobStream = BoxStream<JobEvent>;

    async fn watch_job(
        &self,
        request: Request<WatchJobRequest>,
    ) -> std::result::Result<Response<Self::WatchJobStream>, Status> {
        let req = request.into_inner();
        self.store.get(&req.job_id)?;
        let (tx, rx) = mpsc::channel(64);
        let (store, changed) = (self.store.clone(), self.changed.clone());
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
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn cancel_job(
        &self,
        request: Request<CancelJobRequest>,
    ) -> std::result::Result<Response<Job>, Status> {
        let id = request.into_inner().job_id;
        self.store
            .transition(&id, JobState::Cancelled, "cancelled by a user")?;
        self.changed.notify_waiters();
        Ok(Response::new(self.store.get(&id)?))
    }

    type DownloadCheckpointStream = BoxStream<FileChunk>;

    async fn download_checkpoint(
        &self,
        request: Request<DownloadCheckpointRequest>,
    ) -> std::result::Result<Response<Self::DownloadCheckpointStream>, Status> {
        let req = request.into_inner();
        let job = self.store.get(&req.job_id)?;
        let info = match req.version {
            0 => job.checkpoints.last(),
            v => job.checkpoints.iter().find(|c| c.version == v),
        }
        .cloned()
        .ok_or_else(|| {
            Status::not_found(match req.version {
                0 => format!("job {} has no checkpoint yet", job.id),
                v => format!("job {} has no checkpoint version {v}", job.id),
            })
        })?;
        let bytes = self.blobs.get(&info.sha256)?;
        let chunk = self.limits.chunk.max(1);
        let total = bytes.len() as u64;
        let pieces: Vec<std::result::Result<FileChunk, Status>> = bytes
            .chunks(chunk)
            .enumerate()
            .map(|(i, data)| {
                Ok(FileChunk {
                    total_size: total,
                    sha256: info.sha256.clone(),
                    offset: (i * chunk) as u64,
                    data: data.to_vec(),
                    version: info.version,
                })
            })
            .collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(pieces))))
    }

    async fn register_worker(
        &self,
        request: Request<RegisterWorkerRequest>,
    ) -> std::result::Result<Response<RegisterWorkerResponse>, Status> {
        let req = request.into_inner();
        if req.host.len() > 256 {
            return Err(Status::invalid_argument("host is longer than 256 bytes"));
        }
        let id = format!("w-{:016x}", rand::random::<u64>());
        self.workers().insert(
            id.clone(),
            Worker {
                seen: Instant::now(),
                job: None,
            },
        );
        Ok(Response::new(RegisterWorkerResponse {
            worker_id: id,
            heartbeat_ms: HEARTBEAT.as_millis() as u32,
        }))
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> std::result::Result<Response<HeartbeatResponse>, Status> {
        let id = request.into_inner().worker_id;
        match self.workers().get_mut(&id) {
            Some(w) => w.seen = Instant::now(),
            None => return Err(Status::not_found(format!("no worker {id}: register again"))),
        }
        Ok(Response::new(HeartbeatResponse {}))
    }

    type AssignmentsStream = BoxStream<Assignment>;

    async fn assignments(
        &self,
        request: Request<AssignmentsRequest>,
    ) -> std::result::Result<Response<Self::AssignmentsStream>, Status> {
        let worker = request.into_inner().worker_id;
        self.worker_job(&worker)?;
        let (tx, rx) = mpsc::channel(1);
        let (store, changed, workers) = (
            self.store.clone(),
            self.changed.clone(),
            self.workers.clone(),
        );
        tokio::spawn(async move {
            loop {
                let notified = changed.notified();
                let next = {
                    let mut w = workers.lock().unwrap_or_else(|p| p.into_inner());
                    let Some(me) = w.get_mut(&worker) else {
                        return;
                    };
                    // Busy until its job is over.
                    let busy = me
                        .job
                        .as_ref()
                        .is_some_and(|j| store.get(j).is_ok_and(|job| !is_final(job.state())));
                    if busy {
                        None
                    } else {
                        me.job = None;
                        match store.next_queued() {
                            Ok(Some(id)) => match store.transition(&id, JobState::Running, "") {
                                Ok((_, true)) => {
                                    me.job = Some(id.clone());
                                    Some(id)
                                }
                                _ => None,
                            },
                            _ => None,
                        }
                    }
                };
                if let Some(id) = next {
                    changed.notify_waiters();
                    let spec = store.get(&id).ok().and_then(|j| j.spec);
                    let sent = tx
                        .send(Ok(Assignment {
                            job_id: id.clone(),
                            spec,
                        }))
                        .await;
                    if sent.is_err() {
                        let _ = store.transition(&id, JobState::Queued, "its worker went away");
                        changed.notify_waiters();
                        return;
                    }
                    continue;
                }
                tokio::select! {
                    _ = notified => {}
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = tx.closed() => {
                        // The worker hung up: its running job goes back to the queue.
                        let job = workers
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .get_mut(&worker)
                            .and_then(|w| w.job.take());
                        if let Some(job) = job {
                            let _ = store.transition(&job, JobState::Queued, "its worker went away");
                            changed.notify_waiters();
                        }
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn report(
        &self,
        request: Request<ReportRequest>,
    ) -> std::result::Result<Response<ReportResponse>, Status> {
        let req = request.into_inner();
        valid_job_id(&req.job_id)?;
        let job = self.store.get(&req.job_id)?;
        if job.state() == JobState::Cancelled {
            return Ok(Response::new(ReportResponse { cancelled: true }));
        }
        match req.kind {
            Some(report_request::Kind::Progress(p)) => self.store.progress(&req.job_id, &p)?,
            Some(report_request::Kind::Evaluation(e)) => self.store.evaluation(&req.job_id, &e)?,
            Some(report_request::Kind::State(s)) => {
                let to = JobState::try_from(s.state)
                    .ok()
                    .filter(|s| matches!(s, JobState::Succeeded | JobState::Failed))
                    .ok_or_else(|| {
                        Status::invalid_argument("a worker reports only succeeded or failed")
                    })?;
                self.store.transition(&req.job_id, to, &s.reason)?;
            }
            None => return Err(Status::invalid_argument("the report is empty")),
        }
        self.changed.notify_waiters();
        let cancelled = self.store.get(&req.job_id)?.state() == JobState::Cancelled;
        Ok(Response::new(ReportResponse { cancelled }))
    }

    async fn upload_checkpoint(
        &self,
        request: Request<Streaming<UploadCheckpointRequest>>,
    ) -> std::result::Result<Response<UploadCheckpointResponse>, Status> {
        let mut stream = request.into_inner();
        let mut head: Option<(String, String, u64, String, u64)> = None;
        let mut bytes = Vec::new();
        while let Some(msg) = stream.next().await {
            let msg = msg?;
            let chunk = msg
                .chunk
                .ok_or_else(|| Status::invalid_argument("an upload message without a chunk"))?;
            if head.is_none() {
                valid_job_id(&msg.job_id)?;
                self.store.get(&msg.job_id)?;
                if chunk.total_size > self.limits.max_checkpoint {
                    return Err(Status::invalid_argument(format!(
                        "a {}-byte checkpoint; the limit is {}",
                        chunk.total_size, self.limits.max_checkpoint
                    )));
                }
                if !matches!(msg.phase.as_str(), "train" | "adapt") {
                    return Err(Status::invalid_argument("phase must be train or adapt"));
                }
                head = Some((
                    msg.job_id.clone(),
                    msg.phase.clone(),
                    msg.env_steps,
                    chunk.sha256.clone(),
                    chunk.total_size,
                ));
            }
            if chunk.offset != bytes.len() as u64 {
                return Err(Status::invalid_argument(format!(
                    "chunk at offset {} after {} bytes",
                    chunk.offset,
                    bytes.len()
                )));
            }
            if bytes.len() as u64 + chunk.data.len() as u64 > self.limits.max_checkpoint {
                return Err(Status::invalid_argument("the checkpoint is over the limit"));
            }
            bytes.extend_from_slice(&chunk.data);
        }
        let Some((job, phase, steps, sha, total)) = head else {
            return Err(Status::invalid_argument("an empty upload"));
        };
        if bytes.len() as u64 != total {
            return Err(Status::invalid_argument(format!(
                "got {} bytes of {total}",
                bytes.len()
            )));
        }
        if !sha.is_empty() && sha256_hex(&bytes) != sha.to_ascii_lowercase() {
            return Err(Status::invalid_argument(
                "the checkpoint does not match its sha256",
            ));
        }
        let stored = self.blobs.put(&bytes)?;
        let info = self
            .store
            .checkpoint(&job, &stored, bytes.len() as u64, &phase, steps)?;
        self.changed.notify_waiters();
        Ok(Response::new(UploadCheckpointResponse {
            checkpoint: Some(info),
        }))
    }
}
