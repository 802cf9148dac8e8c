//! The client commands against a running `mqmt serve`: `submit`, `jobs`,
//! `watch`, `cancel` and `download`.

use std::path::Path;

use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{
    CancelJobRequest, Job, JobState, ListJobsRequest, SubmitJobRequest, WatchJobRequest, job_event,
};
use tokio_stream::StreamExt;

use super::grpc::{self, Authed};
use super::{CliError, CliResult, emit};
use lab::remote::{JobLog, job_json, result_table, state_name};

/// Where the coordinator is, and the token.
#[derive(clap::Args, Clone)]
pub struct Conn {
    /// The coordinator.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    #[command(flatten)]
    pub token: grpc::TokenArgs,
    #[command(flatten)]
    pub tls: grpc::ClientTls,
}

impl Conn {
    /// A client of the coordinator.
    pub fn client(&self) -> Result<CoordinatorClient<Authed>, CliError> {
        let token = self.token.token()?;
        Ok(CoordinatorClient::new(grpc::authed(
            grpc::channel_tls(&self.server, &self.tls)?,
            token.as_deref(),
        )?)
        .max_decoding_message_size(grpc::MAX_MESSAGE)
        .max_encoding_message_size(grpc::MAX_MESSAGE))
    }
}

/// A refused call: bad input is exit 2, the rest exit 1.
pub fn status_error(what: &str, s: tonic::Status) -> CliError {
    let msg = format!("{what}: {}", s.message());
    match s.code() {
        tonic::Code::InvalidArgument | tonic::Code::NotFound | tonic::Code::Unauthenticated => {
            CliError::Input(msg)
        }
        tonic::Code::Unavailable => CliError::Other(anyhow::anyhow!(
            "{what}: the coordinator is not reachable ({})",
            s.message()
        )),
        _ => CliError::Other(anyhow::anyhow!(msg)),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(anyhow::Error::from)?)
}

#[derive(clap::Args)]
pub struct SubmitArgs {
    /// The training map.
    #[arg(long)]
    map: String,
    /// The training tasks.
    #[arg(long)]
    tasks: String,
    /// Environment steps to train for.
    #[arg(long)]
    steps: Option<u64>,
    /// A map to adapt the trained model on.
    #[arg(long, requires = "adapt_tasks")]
    adapt_map: Option<String>,
    /// The new tasks to adapt to.
    #[arg(long, requires = "adapt_map")]
    adapt_tasks: Option<String>,
    /// Environment steps of adaptation.
    #[arg(long)]
    adapt_steps: Option<u64>,
    /// A TOML file of settings (train keys, and an `[adapt]` table).
    #[arg(long)]
    config: Option<String>,
    /// Actor processes per host (default: the worker's; 2 with
    /// `--rollout-hosts`).
    #[arg(long)]
    actors: Option<u32>,
    /// Run on this many rollout hosts (`mqmt worker --role rollout`), each
    /// a replay shard and its actors, with the learner on a `--role
    /// learner` worker; 0 runs the whole job on one worker.
    #[arg(long, default_value_t = 0)]
    rollout_hosts: u32,
    /// The seed of everything random.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A name for the job.
    #[arg(long, default_value = "")]
    name: String,
    #[command(flatten)]
    conn: Conn,
}

/// A text file, or exit 2 naming it.
pub fn read_text(path: &str) -> Result<String, CliError> {
    job::spec::read_text(path).map_err(|e| CliError::Input(e.to_string()))
}

pub fn submit(args: &SubmitArgs) -> CliResult {
    let mut spec = job::spec::from_files(
        &args.map,
        &args.tasks,
        args.adapt_map.as_deref().zip(args.adapt_tasks.as_deref()),
        args.config.as_deref(),
    )
    .map_err(|e| CliError::Input(e.to_string()))?;
    spec.name = args.name.clone();
    spec.steps = args.steps.unwrap_or(0);
    spec.adapt_steps = args.adapt_steps.unwrap_or(0);
    // A multi-host job fixes its actors per host (2 unless given), so
    // that every host numbers its actors alike.
    let per_host = if args.rollout_hosts > 0 { 2 } else { 0 };
    spec.actors = args.actors.unwrap_or(per_host);
    spec.rollout_hosts = args.rollout_hosts;
    spec.seed = args.seed;
    // Checked here too, so a bad file is named before anything is sent.
    job::validate(&spec).map_err(|e| CliError::Input(e.to_string()))?;
    let rt = runtime()?;
    let _entered = rt.enter();
    let mut client = args.conn.client()?;
    let job = rt
        .block_on(client.submit_job(SubmitJobRequest { spec: Some(spec) }))
        .map_err(|s| status_error("submit", s))?
        .into_inner();
    emit(&format!("{}\n", job.id))
}

#[derive(clap::Args)]
pub struct JobsArgs {
    /// At most this many, newest first.
    #[arg(long, default_value_t = 50)]
    limit: u32,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    conn: Conn,
}

pub fn jobs(args: &JobsArgs) -> CliResult {
    let rt = runtime()?;
    let _entered = rt.enter();
    let mut client = args.conn.client()?;
    let jobs = rt
        .block_on(client.list_jobs(ListJobsRequest { limit: args.limit }))
        .map_err(|s| status_error("jobs", s))?
        .into_inner()
        .jobs;
    if args.json {
        let rows: Vec<serde_json::Value> = jobs.iter().map(job_json).collect();
        return emit(&format!("{}\n", serde_json::Value::Array(rows)));
    }
    let mut out = format!(
        "{:<20} {:<10} {:>9} {:>10}  {}\n",
        "JOB", "STATE", "STEPS", "NORMALISED", "NAME"
    );
    for j in &jobs {
        let p = j.progress.clone().unwrap_or_default();
        out += &format!(
            "{:<20} {:<10} {:>9} {:>10.3}  {}\n",
            j.id,
            state_name(j.state()),
            p.env_steps,
            p.mean_normalized,
            j.spec.as_ref().map_or("", |s| s.name.as_str())
        );
    }
    emit(&out)
}

#[derive(clap::Args)]
pub struct WatchArgs {
    /// The job.
    job: String,
    /// Also write its tests here as they come: each phase's metrics CSV
    /// and TensorBoard event files (`tensorboard --logdir DIR`).
    #[arg(long, value_name = "DIR")]
    events: Option<String>,
    #[command(flatten)]
    conn: Conn,
}

/// A job's events from its first: its history, then (unless
/// `history_only`) live to its end. `what` names the command in errors.
async fn job_events(
    client: &mut CoordinatorClient<Authed>,
    id: &str,
    history_only: bool,
    what: &str,
) -> Result<tonic::Streaming<mqmt_proto::v1::JobEvent>, CliError> {
    Ok(client
        .watch_job(WatchJobRequest {
            job_id: id.to_string(),
            after_seq: 0,
            history_only,
        })
        .await
        .map_err(|s| status_error(what, s))?
        .into_inner())
}

/// Follows a job to its end with a progress bar, writing its tests into
/// `log` when there is one; returns it.
pub async fn follow(
    client: &mut CoordinatorClient<Authed>,
    id: &str,
    mut log: Option<&mut JobLog>,
) -> Result<Job, CliError> {
    let mut stream = job_events(client, id, false, "watch").await?;
    let mut shown = Shown::new()?;
    while let Some(event) = stream.next().await {
        let event = event.map_err(|s| status_error("watch", s))?;
        if let Some(log) = log.as_deref_mut() {
            log.event(&event)?;
        }
        shown.event(id, event);
    }
    shown.finish();
    Ok(client
        .get_job(mqmt_proto::v1::GetJobRequest {
            job_id: id.to_string(),
        })
        .await
        .map_err(|s| status_error("watch", s))?
        .into_inner())
}

/// What a followed job shows: a progress bar of its phase, under it the
/// greedy tests so far and each task's latest score, and above it a line
/// for each change of state, checkpoint and notice.
struct Shown {
    bars: indicatif::MultiProgress,
    bar: indicatif::ProgressBar,
    tests_line: indicatif::ProgressBar,
    tasks_line: indicatif::ProgressBar,
    tests: Vec<f64>,
    tests_phase: String,
    phase: String,
}

impl Shown {
    fn new() -> Result<Shown, CliError> {
        let bars = indicatif::MultiProgress::new();
        let bar = bars.add(super::step_bar(0)?);
        let (tests_line, tasks_line) = (super::text_line(&bars)?, super::text_line(&bars)?);
        Ok(Shown {
            bars,
            bar,
            tests_line,
            tasks_line,
            tests: Vec::new(),
            tests_phase: String::new(),
            phase: String::new(),
        })
    }

    /// A line above the bars (shown on a terminal or not: logs read them).
    fn line(&self, line: String) {
        self.bars.suspend(|| tracing::info!("{line}"));
    }

    fn event(&mut self, id: &str, event: mqmt_proto::v1::JobEvent) {
        match event.kind {
            Some(job_event::Kind::Evaluation(e)) => {
                if e.phase != self.tests_phase {
                    self.tests_phase = e.phase.clone();
                    self.tests.clear();
                }
                self.tests.push(e.mean_normalized);
                self.tests_line.set_message(format!(
                    "{} tests {}  {:.3}",
                    e.phase,
                    super::sparkline(&self.tests, 60),
                    e.mean_normalized
                ));
                self.tasks_line.set_message(super::task_scores(
                    e.tasks.iter().map(|t| (t.name.as_str(), t.normalized)),
                ));
            }
            Some(job_event::Kind::Progress(p)) => {
                if p.phase != self.phase {
                    self.phase = p.phase.clone();
                    self.bar.reset();
                    self.bar.set_length(p.total_steps);
                    self.bar.set_prefix(self.phase.clone());
                }
                self.bar.set_position(p.env_steps.min(p.total_steps));
                self.bar.set_message(format!(
                    "{}: normalised {:.3}  success {:.0}%  {:.0} steps/s  {:.0} upd/s",
                    p.phase,
                    p.mean_normalized,
                    100.0 * p.success_rate,
                    p.env_steps_per_sec,
                    p.updates_per_sec
                ));
            }
            Some(job_event::Kind::State(s)) => {
                let state = JobState::try_from(s.state).unwrap_or(JobState::Unspecified);
                self.line(format!(
                    "{id}: {}{}",
                    state_name(state),
                    if s.reason.is_empty() {
                        String::new()
                    } else {
                        format!(" ({})", s.reason)
                    }
                ));
            }
            Some(job_event::Kind::Checkpoint(c)) => self.line(format!(
                "{id}: checkpoint {} ({}, {} bytes, sha256 {})",
                c.version,
                c.phase,
                c.size,
                &c.sha256[..c.sha256.len().min(12)]
            )),
            Some(job_event::Kind::Notice(n)) => {
                self.line(format!("{id}: {}: {}", n.source, n.message))
            }
            _ => {}
        }
    }

    fn finish(self) {
        self.bar.finish_and_clear();
        self.tests_line.finish_and_clear();
        self.tasks_line.finish_and_clear();
    }
}

pub fn watch(args: &WatchArgs) -> Result<u8, CliError> {
    coordinator::store::valid_job_id(&args.job).map_err(|e| CliError::Input(e.to_string()))?;
    let rt = runtime()?;
    let _entered = rt.enter();
    let mut client = args.conn.client()?;
    let mut log = args
        .events
        .as_ref()
        .map(|d| JobLog::create(Path::new(d)))
        .transpose()?;
    let job = rt.block_on(follow(&mut client, &args.job, log.as_mut()))?;
    emit(&result_table(&job))?;
    let state = job.state();
    emit(&format!(
        "{}: {}{}\n",
        job.id,
        state_name(state),
        if job.reason.is_empty() {
            String::new()
        } else {
            format!(" ({})", job.reason)
        }
    ))?;
    Ok(if state == JobState::Succeeded { 0 } else { 1 })
}

#[derive(clap::Args)]
pub struct CancelArgs {
    /// The job.
    job: String,
    #[command(flatten)]
    conn: Conn,
}

pub fn cancel(args: &CancelArgs) -> CliResult {
    coordinator::store::valid_job_id(&args.job).map_err(|e| CliError::Input(e.to_string()))?;
    let rt = runtime()?;
    let _entered = rt.enter();
    let mut client = args.conn.client()?;
    let job = rt
        .block_on(client.cancel_job(CancelJobRequest {
            job_id: args.job.clone(),
        }))
        .map_err(|s| status_error("cancel", s))?
        .into_inner();
    emit(&format!("{}: {}\n", job.id, state_name(job.state())))
}

#[derive(clap::Args)]
pub struct DownloadArgs {
    /// The job.
    job: String,
    /// The checkpoint version (default: the newest).
    #[arg(long, default_value_t = 0)]
    version: u32,
    /// Where to write the checkpoint.
    #[arg(long, required_unless_present = "events")]
    out: Option<String>,
    /// Write the job's tests so far into DIR instead: each phase's
    /// metrics CSV and TensorBoard event files.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["out", "version"])]
    events: Option<String>,
    #[command(flatten)]
    conn: Conn,
}

/// Downloads a checkpoint into `out`, checking its size and sha256; writes
/// it atomically. Returns the sha256.
pub async fn download_to(
    client: &mut CoordinatorClient<Authed>,
    job: &str,
    version: u32,
    out: &Path,
) -> Result<String, CliError> {
    use coordinator::download::DownloadError;
    coordinator::download::download(client, job, version, out)
        .await
        .map_err(|e| match e {
            DownloadError::Refused(s) => status_error("download", s),
            e @ DownloadError::Corrupt(_) => CliError::Other(e.into()),
            e @ DownloadError::Write { .. } => CliError::Input(e.to_string()),
        })
}

pub fn download(args: &DownloadArgs) -> CliResult {
    coordinator::store::valid_job_id(&args.job).map_err(|e| CliError::Input(e.to_string()))?;
    let rt = runtime()?;
    let _entered = rt.enter();
    let mut client = args.conn.client()?;
    if let Some(dir) = &args.events {
        let mut log = JobLog::create(Path::new(dir))?;
        let tests = rt.block_on(history(&mut client, &args.job, &mut log))?;
        let files: Vec<String> = log
            .written()
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        return emit(&format!("{tests} tests: {}\n", files.join(", ")));
    }
    let out = args.out.as_deref().unwrap_or_default();
    let sha = rt.block_on(download_to(
        &mut client,
        &args.job,
        args.version,
        Path::new(out),
    ))?;
    emit(&format!("{out} (sha256 {sha})\n"))
}

/// Writes a job's history so far into `log`; returns how many tests it
/// held.
async fn history(
    client: &mut CoordinatorClient<Authed>,
    id: &str,
    log: &mut JobLog,
) -> Result<usize, CliError> {
    let mut stream = job_events(client, id, true, "download").await?;
    let mut tests = 0;
    while let Some(event) = stream.next().await {
        let event = event.map_err(|s| status_error("download", s))?;
        tests += matches!(event.kind, Some(job_event::Kind::Evaluation(_))) as usize;
        log.event(&event)?;
    }
    Ok(tests)
}
