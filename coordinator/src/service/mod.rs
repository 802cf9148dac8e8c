//! The coordinator's gRPC service: users submit, watch, cancel and download
//! jobs; workers register, take assignments, report progress and upload
//! checkpoints. Everything durable goes through the [`Store`] and the
//! [`Blobs`]; what lives only in memory is which worker holds which job.

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::v1::coordinator_server::Coordinator;
use mqmt_proto::v1::{
    AnnounceRequest, AnnounceResponse, Assignment, AssignmentsRequest, CancelJobRequest,
    DownloadCheckpointRequest, EndpointsRequest, EndpointsResponse, FileChunk, GetJobRequest,
    HeartbeatRequest, HeartbeatResponse, Job, JobEvent, JobSpec, JobState, ListJobsRequest,
    ListJobsResponse, RegisterWorkerRequest, RegisterWorkerResponse, ReportRequest, ReportResponse,
    SubmitJobRequest, UploadCheckpointRequest, UploadCheckpointResponse, WatchJobRequest,
    WorkerRole, report_request,
};
use tokio::sync::Notify;
use tokio_stream::{Stream, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};

mod live;
mod streams;
mod upload;

use self::live::{Live, Worker};
use self::upload::Upload;
use crate::blobs::Blobs;
use crate::store::{Store, is_final, valid_job_id};
use crate::{Error, Result};

/// Limits on what a request may carry.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Bytes of a map or task file.
    pub max_text: usize,
    /// Actor processes per job (per host).
    pub max_actors: u32,
    /// Rollout hosts per job.
    pub max_hosts: u32,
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
            max_hosts: 1024,
            max_checkpoint: 1 << 30,
            chunk: 1 << 20,
        }
    }
}

/// Checks a job's contents (maps, tasks, settings) before it is queued,
/// filling in what the deployment's defaults say; `Err` is the reason it
/// is refused.
pub type Validator = dyn Fn(&mut JobSpec) -> std::result::Result<(), String> + Send + Sync;

/// The heartbeat period workers are told to keep.
pub const HEARTBEAT: Duration = Duration::from_millis(1000);

/// The coordinator's Prometheus series: jobs by state, and the workers it
/// hears; registered once in a process.
fn counters() -> &'static (
    mqmt_proto::metrics::GaugeFamily,
    mqmt_proto::metrics::FGauge,
) {
    static C: std::sync::OnceLock<(
        mqmt_proto::metrics::GaugeFamily,
        mqmt_proto::metrics::FGauge,
    )> = std::sync::OnceLock::new();
    C.get_or_init(|| {
        (
            mqmt_proto::metrics::gauge_family("mqmt_jobs", "Jobs in the store, by state."),
            mqmt_proto::metrics::gauge(
                "mqmt_coordinator_workers",
                "Workers whose heartbeats the coordinator hears.",
            ),
        )
    })
}

/// The coordinator.
pub struct Service {
    store: Arc<Store>,
    blobs: Arc<Blobs>,
    limits: Limits,
    validate: Arc<Validator>,
    live: Arc<Mutex<Live>>,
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
            live: Arc::new(Mutex::new(Live::default())),
            changed: Arc::new(Notify::new()),
        };
        service.spawn_reaper();
        service
    }

    fn live(&self) -> std::sync::MutexGuard<'_, Live> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Drops the workers whose heartbeats stopped.
    fn spawn_reaper(&self) {
        let (live, store, changed) = (self.live.clone(), self.store.clone(), self.changed.clone());
        if tokio::runtime::Handle::try_current().is_err() {
            return;
        }
        let (jobs, workers) = counters();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(HEARTBEAT).await;
                if let Ok(counts) = store.counts() {
                    for state in [
                        JobState::Queued,
                        JobState::Running,
                        JobState::Succeeded,
                        JobState::Failed,
                        JobState::Cancelled,
                    ] {
                        let n = counts.iter().find(|c| c.0 == state).map_or(0, |c| c.1);
                        let name = state.as_str_name().trim_start_matches("JOB_STATE_");
                        jobs.get_or_create(&mqmt_proto::metrics::labels(&[(
                            "state",
                            &name.to_ascii_lowercase(),
                        )]))
                        .set(n as f64);
                    }
                }
                let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
                workers.set(l.workers.len() as f64);
                let dead: Vec<String> = l
                    .workers
                    .iter()
                    .filter(|(_, v)| v.seen.elapsed() > HEARTBEAT * 5)
                    .map(|(k, _)| k.clone())
                    .collect();
                for id in &dead {
                    l.lose(&store, id, "its worker was lost");
                }
                l.runs
                    .retain(|job, _| store.get(job).is_ok_and(|j| !is_final(j.state())));
                drop(l);
                if !dead.is_empty() {
                    changed.notify_waiters();
                }
            }
        });
    }

    /// Moves a job to its end state, even on a full disk: the reserve
    /// file gives up its room for it.
    fn record_end(&self, job: &str, to: JobState, reason: &str) -> Result<(JobState, bool)> {
        match self.store.transition(job, to, reason) {
            Err(Error::Full(_)) if self.blobs.release_reserve() => {
                self.store.transition(job, to, reason)
            }
            r => r,
        }
    }

    fn check_spec(&self, spec: &mut JobSpec) -> Result<()> {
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
        if spec.rollout_hosts > 0 && spec.actors == 0 {
            // Each host numbers its actors from the job's count: hosts
            // with different defaults would share indices (and seeds).
            return Err(Error::Invalid(
                "a job with rollout_hosts needs actors (per host) set".into(),
            ));
        }
        if spec.rollout_hosts > self.limits.max_hosts {
            return Err(Error::Invalid(format!(
                "rollout_hosts = {}; the limit is {}",
                spec.rollout_hosts, self.limits.max_hosts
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

    fn known(&self, worker: &str) -> Result<()> {
        if self.live().workers.contains_key(worker) {
            Ok(())
        } else {
            Err(Error::NotFound(format!(
                "no worker {worker}: register again"
            )))
        }
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Coordinator for Service {
    async fn submit_job(
        &self,
        request: Request<SubmitJobRequest>,
    ) -> std::result::Result<Response<Job>, Status> {
        let mut spec = request
            .into_inner()
            .spec
            .ok_or_else(|| Status::invalid_argument("the request has no spec"))?;
        self.check_spec(&mut spec)?;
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
        let rx = streams::job_events(self.store.clone(), self.changed.clone(), req);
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
        let role = WorkerRole::try_from(req.role)
            .map_err(|_| Status::invalid_argument(format!("role {} is unknown", req.role)))?;
        let id = format!("w-{:016x}", rand::random::<u64>());
        self.live().workers.insert(
            id.clone(),
            Worker {
                seen: Instant::now(),
                host: req.host,
                role,
                job: None,
                left: None,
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
        match self.live().workers.get_mut(&id) {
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
        self.known(&worker)?;
        let rx = streams::assignments(
            self.store.clone(),
            self.changed.clone(),
            self.live.clone(),
            worker,
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn announce(
        &self,
        request: Request<AnnounceRequest>,
    ) -> std::result::Result<Response<AnnounceResponse>, Status> {
        let req = request.into_inner();
        valid_job_id(&req.job_id)?;
        if req.address.is_empty() || req.address.len() > 256 || !req.address.contains(':') {
            return Err(Status::invalid_argument(
                "address must be host:port, at most 256 bytes",
            ));
        }
        let job = self.store.get(&req.job_id)?;
        {
            let mut l = self.live();
            let held = l
                .workers
                .get(&req.worker_id)
                .and_then(|w| w.job.clone())
                .filter(|h| h.job == req.job_id && (req.run == 0 || h.run == req.run))
                .ok_or_else(|| {
                    Status::failed_precondition(format!(
                        "worker {} does not run job {}",
                        req.worker_id, req.job_id
                    ))
                })?;
            let run = l
                .runs
                .get_mut(&req.job_id)
                .filter(|r| r.run == held.run)
                .ok_or_else(|| {
                    Status::failed_precondition(format!("job {} has moved on", req.job_id))
                })?;
            match req.kind.as_str() {
                "learner" => run.learner = req.address,
                "shard" => {
                    run.shards.insert(req.worker_id, req.address);
                }
                "leave" => {
                    run.shards.remove(&req.worker_id);
                    let left = (req.job_id.clone(), run.run);
                    if let Some(w) = l.workers.get_mut(&req.worker_id) {
                        w.job = None;
                        w.left = Some(left);
                    }
                }
                other => {
                    return Err(Status::invalid_argument(format!(
                        "kind {other:?}: use learner or shard"
                    )));
                }
            }
        }
        self.changed.notify_waiters();
        Ok(Response::new(AnnounceResponse {
            cancelled: job.state() == JobState::Cancelled,
        }))
    }

    async fn endpoints(
        &self,
        request: Request<EndpointsRequest>,
    ) -> std::result::Result<Response<EndpointsResponse>, Status> {
        let req = request.into_inner();
        valid_job_id(&req.job_id)?;
        let running = self.store.get(&req.job_id)?.state() == JobState::Running;
        let l = self.live();
        let run = l.runs.get(&req.job_id);
        let mine = (req.worker_id.is_empty()
            || l.workers
                .get(&req.worker_id)
                .and_then(|w| w.job.as_ref())
                .is_some_and(|h| h.job == req.job_id && run.is_some_and(|r| r.run == h.run)))
            && (req.run == 0 || run.is_some_and(|r| r.run == req.run));
        let Some(run) = run.filter(|_| running && mine) else {
            return Ok(Response::new(EndpointsResponse {
                finished: true,
                ..EndpointsResponse::default()
            }));
        };
        Ok(Response::new(EndpointsResponse {
            learner: run.learner.clone(),
            shards: run.shards.values().cloned().collect(),
            finished: false,
        }))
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
            Some(report_request::Kind::Notice(n)) => {
                if n.source.len() > 256 || n.message.len() > 4096 {
                    return Err(Status::invalid_argument(
                        "a notice's source is at most 256 bytes and its message 4,096",
                    ));
                }
                self.store.notice(&req.job_id, &n)?
            }
            Some(report_request::Kind::State(s)) => {
                let to = JobState::try_from(s.state)
                    .ok()
                    .filter(|s| matches!(s, JobState::Succeeded | JobState::Failed))
                    .ok_or_else(|| {
                        Status::invalid_argument("a worker reports only succeeded or failed")
                    })?;
                self.record_end(&req.job_id, to, &s.reason)?;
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
        let Upload {
            job,
            phase,
            steps,
            bytes,
        } = self.receive(request.into_inner()).await?;
        let stored = match self.blobs.put(&bytes) {
            Ok(s) => s,
            Err(e @ (Error::Full(_) | Error::Other(_))) => {
                // Its checkpoints cannot be kept (a full disk, a data
                // directory that cannot be written): the job cannot go on.
                let why = match &e {
                    Error::Full(m) | Error::Other(m) => m.clone(),
                    _ => String::new(),
                };
                let _ = self.record_end(&job, JobState::Failed, &why);
                self.changed.notify_waiters();
                return Err(e.into());
            }
            Err(e) => return Err(e.into()),
        };
        let info = self
            .store
            .checkpoint(&job, &stored, bytes.len() as u64, &phase, steps)?;
        self.changed.notify_waiters();
        Ok(Response::new(UploadCheckpointResponse {
            checkpoint: Some(info),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio_stream::StreamExt;

    /// A service on a fresh folder, removed with the folder.
    fn service() -> (tempfile::TempDir, Service) {
        let temp = tempfile::tempdir().unwrap();
        let dir = temp.path();
        let service = Service::new(
            Arc::new(Store::open(&dir.join("jobs.sqlite")).unwrap()),
            Arc::new(Blobs::open(&dir.join("checkpoints")).unwrap()),
            Limits::default(),
            Arc::new(|_: &mut JobSpec| Ok(())),
        );
        (temp, service)
    }

    async fn register(s: &Service, role: WorkerRole) -> String {
        s.register_worker(Request::new(RegisterWorkerRequest {
            host: format!("{role:?}"),
            actor_slots: 2,
            role: role as i32,
        }))
        .await
        .unwrap()
        .into_inner()
        .worker_id
    }

    /// A worker's assignment stream (one per worker: dropping it is the
    /// worker going away).
    async fn stream(s: &Service, worker: &str) -> BoxStream<Assignment> {
        s.assignments(Request::new(AssignmentsRequest {
            worker_id: worker.into(),
        }))
        .await
        .unwrap()
        .into_inner()
    }

    /// The next assignment on `stream`, or None within half a second.
    async fn next(stream: &mut BoxStream<Assignment>) -> Option<Assignment> {
        tokio::time::timeout(Duration::from_millis(500), stream.next())
            .await
            .ok()
            .flatten()
            .map(|a| a.unwrap())
    }

    async fn endpoints(s: &Service, job: &str, worker: &str, run: u64) -> EndpointsResponse {
        s.endpoints(Request::new(EndpointsRequest {
            job_id: job.into(),
            worker_id: worker.into(),
            run,
        }))
        .await
        .unwrap()
        .into_inner()
    }

    async fn announce(s: &Service, a: &Assignment, worker: &str, kind: &str, address: &str) {
        s.announce(Request::new(AnnounceRequest {
            job_id: a.job_id.clone(),
            worker_id: worker.into(),
            kind: kind.into(),
            address: address.into(),
            run: a.run,
        }))
        .await
        .unwrap();
    }

    #[tokio::test]
    async fn a_multi_host_job_gets_a_learner_and_its_rollout_hosts_and_frees_them() {
        let (_dir, s) = service();
        let job = s
            .submit_job(Request::new(SubmitJobRequest {
                spec: Some(JobSpec {
                    map_text: "A".into(),
                    tasks_text: "F a".into(),
                    rollout_hosts: 1,
                    actors: 2,
                    ..JobSpec::default()
                }),
            }))
            .await
            .unwrap()
            .into_inner();
        // A whole-job worker (on loopback) does not take it.
        let all = register(&s, WorkerRole::All).await;
        let mut all_s = stream(&s, &all).await;
        assert!(next(&mut all_s).await.is_none());
        // A rollout host has nothing to join before a learner runs it.
        let r1 = register(&s, WorkerRole::Rollout).await;
        let mut r1_s = stream(&s, &r1).await;
        assert!(next(&mut r1_s).await.is_none());
        let learner = register(&s, WorkerRole::Learner).await;
        let mut learner_s = stream(&s, &learner).await;
        let l = next(&mut learner_s).await.unwrap();
        assert_eq!(
            (l.role(), l.job_id.as_str()),
            (WorkerRole::Learner, job.id.as_str())
        );
        let h = next(&mut r1_s).await.unwrap();
        assert_eq!(
            (h.role(), h.host_index, h.run),
            (WorkerRole::Rollout, 0, l.run)
        );
        // One host wanted: a second rollout worker waits.
        let r2 = register(&s, WorkerRole::Rollout).await;
        let mut r2_s = stream(&s, &r2).await;
        assert!(next(&mut r2_s).await.is_none());
        announce(&s, &l, &learner, "learner", "10.0.0.1:50052").await;
        announce(&s, &h, &r1, "shard", "10.0.0.2:50061").await;
        let e = endpoints(&s, &job.id, &r1, h.run).await;
        assert_eq!(e.learner, "10.0.0.1:50052");
        assert_eq!(e.shards, ["10.0.0.2:50061"]);
        assert!(!e.finished);
        // Another run of the job is not this one.
        assert!(endpoints(&s, &job.id, "", h.run + 1).await.finished);
        // The host leaves: its shard goes, its place is free for another.
        announce(&s, &h, &r1, "leave", "10.0.0.2:50061").await;
        assert!(endpoints(&s, &job.id, "", l.run).await.shards.is_empty());
        let h2 = next(&mut r2_s).await.unwrap();
        assert_eq!((h2.host_index, h2.run), (0, l.run));
        // The learner's worker goes: the job is queued again, and the
        // rollout host's run is over.
        s.live().lose(&s.store, &learner, "gone");
        assert_eq!(s.store.get(&job.id).unwrap().state(), JobState::Queued);
        assert!(endpoints(&s, &job.id, &r2, h2.run).await.finished);
    }
}
