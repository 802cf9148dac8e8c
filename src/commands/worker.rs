//! `mqmt worker`: registers with the coordinator, takes assignments, and
//! runs each job as child processes of this binary: one replay shard, one
//! learner and N actors. It supervises them: a crashed actor is restarted
//! (its shard told to expect a new sequence), and a job fails with the
//! reason after repeated crashes or when the shard or learner dies.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{
    Assignment, AssignmentsRequest, HeartbeatRequest, JobState, RegisterWorkerRequest,
    ReportRequest, StateChange, report_request,
};
use tokio::process::{Child, Command};
use tokio_stream::StreamExt;

use super::grpc::{self, Authed};
use super::job::{JobDir, settings};
use super::{CliError, CliResult};

#[derive(clap::Args, Clone)]
pub struct Args {
    /// The coordinator.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Where job directories go.
    #[arg(long, default_value = "./mqmt-worker")]
    pub work: String,
    /// This host's name, as the coordinator shows it.
    #[arg(long, default_value = "")]
    pub host: String,
    /// Actor processes per job when the job does not say.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// Exit when the process that started this one exits (how `mqmt
    /// serve` starts its local workers).
    #[arg(long)]
    pub exit_with_parent: bool,
    /// Restarts of one actor before its job fails.
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    #[command(flatten)]
    pub token: grpc::TokenArgs,
    #[command(flatten)]
    pub tls: grpc::ClientTls,
}

/// How a job's processes ended.
enum Outcome {
    Succeeded,
    Failed(String),
    Cancelled,
}

struct Proc {
    name: String,
    child: Child,
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &str, args: &[String], log: &Path) -> anyhow::Result<Proc> {
        let exe = std::env::current_exe()?;
        let file = std::fs::File::create(log)?;
        let child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .kill_on_drop(true)
            .spawn()?;
        Ok(Proc {
            name: name.to_string(),
            child,
            log: log.to_path_buf(),
        })
    }

    /// The end of its log, for a failure's reason.
    fn tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .rev()
            .take(3)
            .collect();
        lines.into_iter().rev().collect::<Vec<_>>().join(" / ")
    }

    /// The address it announces in `path`, or why it never did.
    async fn announced(&mut self, path: &Path, timeout: Duration) -> Result<String, String> {
        let child = std::sync::Mutex::new(&mut self.child);
        let alive = || {
            let mut c = child.lock().unwrap_or_else(|p| p.into_inner());
            matches!(c.try_wait(), Ok(None))
        };
        let got = grpc::wait_announced(path, timeout, alive).await;
        got.map_err(|e| format!("the {}: {e} ({})", self.name, self.tail()))
    }

    fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    async fn stop(&mut self) {
        let _ = self.child.start_kill();
        let _ = tokio::time::timeout(Duration::from_secs(5), self.child.wait()).await;
    }
}

/// Runs one job to its end.
async fn run_job(args: &Args, client: &mut CoordinatorClient<Authed>, a: Assignment) -> Outcome {
    let Some(spec) = a.spec else {
        return Outcome::Failed("the assignment had no spec".into());
    };
    if let Err(e) = coordinator::store::valid_job_id(&a.job_id) {
        return Outcome::Failed(e.to_string());
    }
    let dir = Path::new(&args.work).join(&a.job_id);
    let _ = std::fs::remove_dir_all(&dir);
    let job = match JobDir::write(&dir, &spec) {
        Ok(j) => j,
        Err(e) => return Outcome::Failed(format!("writing the job's files: {e:#}")),
    };
    if let Err(e) = settings(&spec) {
        return Outcome::Failed(e);
    }
    let actors = if spec.actors > 0 {
        spec.actors
    } else {
        args.actors.max(1)
    };
    let service = format!("mqmt/{}/{}", a.job_id, std::process::id());
    let dir_arg = job.dir.display().to_string();
    let token_args: Vec<String> = match &args.token.token_file {
        Some(f) => vec!["--token-file".into(), f.clone()],
        None => vec![],
    };
    let ready = |name: &str| job.dir.join(format!("{name}.addr"));
    let log = |name: &str| job.dir.join(format!("{name}.log"));
    let mut replay_args: Vec<String> = vec![
        "replay".into(),
        "--job-dir".into(),
        dir_arg.clone(),
        "--prefix".into(),
        args.prefix.clone(),
        "--service".into(),
        service.clone(),
        "--ready-file".into(),
        ready("replay").display().to_string(),
    ];
    replay_args.extend(token_args.clone());
    let mut replay = match Proc::spawn("replay shard", &replay_args, &log("replay")) {
        Ok(p) => p,
        Err(e) => return Outcome::Failed(format!("starting the replay shard: {e:#}")),
    };
    let replay_addr = match replay
        .announced(&ready("replay"), Duration::from_secs(30))
        .await
    {
        Ok(a) => a,
        Err(reason) => {
            replay.stop().await;
            return Outcome::Failed(reason);
        }
    };
    let mut learner_args: Vec<String> = vec![
        "learner".into(),
        "--job-dir".into(),
        dir_arg.clone(),
        "--job".into(),
        a.job_id.clone(),
        "--server".into(),
        args.server.clone(),
        "--replay".into(),
        replay_addr,
        "--ready-file".into(),
        ready("learner").display().to_string(),
    ];
    learner_args.extend(token_args.clone());
    if let Some(ca) = &args.tls.tls_ca {
        learner_args.extend(["--tls-ca".to_string(), ca.clone()]);
    }
    let mut learner = match Proc::spawn("learner", &learner_args, &log("learner")) {
        Ok(p) => p,
        Err(e) => {
            replay.stop().await;
            return Outcome::Failed(format!("starting the learner: {e:#}"));
        }
    };
    let learner_addr = match learner
        .announced(&ready("learner"), Duration::from_secs(60))
        .await
    {
        Ok(a) => a,
        Err(reason) => {
            learner.stop().await;
            replay.stop().await;
            return Outcome::Failed(reason);
        }
    };
    let actor_args = |i: u32, generation: u32| -> Vec<String> {
        let mut v: Vec<String> = vec![
            "actor".into(),
            "--job-dir".into(),
            dir_arg.clone(),
            "--prefix".into(),
            args.prefix.clone(),
            "--service".into(),
            service.clone(),
            "--learner".into(),
            learner_addr.clone(),
            "--index".into(),
            i.to_string(),
            "--actors".into(),
            actors.to_string(),
            "--generation".into(),
            generation.to_string(),
            "--latency-log".into(),
            job.dir
                .join(format!("actor-{i}.latency"))
                .display()
                .to_string(),
        ];
        v.extend(token_args.clone());
        v
    };
    let mut procs: Vec<Proc> = Vec::new();
    for i in 0..actors {
        match Proc::spawn(
            &format!("actor {i}"),
            &actor_args(i, 0),
            &log(&format!("actor-{i}")),
        ) {
            Ok(p) => procs.push(p),
            Err(e) => {
                for p in &mut procs {
                    p.stop().await;
                }
                learner.stop().await;
                replay.stop().await;
                return Outcome::Failed(format!("starting actor {i}: {e:#}"));
            }
        }
    }
    let mut restarts = vec![0u32; actors as usize];
    let outcome = loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if let Ok(Some(status)) = learner.child.try_wait() {
            break match status.code() {
                Some(0) => Outcome::Succeeded,
                Some(c) if c == super::learner::EXIT_CANCELLED as i32 => Outcome::Cancelled,
                _ => Outcome::Failed(format!(
                    "the learner exited with {status} ({})",
                    learner.tail()
                )),
            };
        }
        if !replay.alive() {
            break Outcome::Failed(format!(
                "the replay shard died ({}); its transitions are lost",
                replay.tail()
            ));
        }
        let mut failed = None;
        for (i, p) in procs.iter_mut().enumerate() {
            let Ok(Some(status)) = p.child.try_wait() else {
                continue;
            };
            if status.success() {
                // Its weights stream ended: training is over.
                continue;
            }
            restarts[i] += 1;
            if restarts[i] > args.max_restarts {
                failed = Some(format!(
                    "{} crashed {} times, last with {status} ({})",
                    p.name,
                    restarts[i],
                    p.tail()
                ));
                break;
            }
            eprintln!(
                "worker: {} of job {} exited with {status}; restarting ({}/{})",
                p.name, a.job_id, restarts[i], args.max_restarts
            );
            let log = job.dir.join(format!("actor-{i}.{}.log", restarts[i]));
            match Proc::spawn(&p.name, &actor_args(i as u32, restarts[i]), &log) {
                Ok(np) => *p = np,
                Err(e) => {
                    failed = Some(format!("restarting {}: {e:#}", p.name));
                    break;
                }
            }
        }
        if let Some(reason) = failed {
            break Outcome::Failed(reason);
        }
        // A cancelled job: the learner learns it at its next report, but
        // a job still starting up might not report for a while.
        if let Ok(job) = client
            .get_job(mqmt_proto::v1::GetJobRequest {
                job_id: a.job_id.clone(),
            })
            .await
            && job.into_inner().state() == JobState::Cancelled
        {
            break Outcome::Cancelled;
        }
    };
    for p in &mut procs {
        p.stop().await;
    }
    learner.stop().await;
    replay.stop().await;
    outcome
}

pub async fn serve_jobs(args: Args) -> CliResult {
    let token = args.token.token()?;
    let channel = grpc::channel_tls(&args.server, &args.tls)?;
    let mut client = CoordinatorClient::new(grpc::authed(channel, token.as_deref())?);
    std::fs::create_dir_all(&args.work)
        .map_err(|e| CliError::Input(format!("--work {}: cannot create: {e}", args.work)))?;
    let host = if args.host.is_empty() {
        std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "worker".into())
    } else {
        args.host.clone()
    };
    // The coordinator may still be starting.
    let mut registered = None;
    for _ in 0..100 {
        match client
            .register_worker(RegisterWorkerRequest {
                host: host.clone(),
                actor_slots: args.actors,
            })
            .await
        {
            Ok(r) => {
                registered = Some(r.into_inner());
                break;
            }
            Err(s) if s.code() == tonic::Code::Unauthenticated => {
                return Err(CliError::Input(format!(
                    "the coordinator refused this worker: {}",
                    s.message()
                )));
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
    let reg = registered.ok_or_else(|| {
        CliError::Other(anyhow::anyhow!(
            "cannot reach the coordinator at {}",
            args.server
        ))
    })?;
    {
        let mut client = client.clone();
        let id = reg.worker_id.clone();
        let period = Duration::from_millis(reg.heartbeat_ms.max(100) as u64);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(period).await;
                let _ = client
                    .heartbeat(HeartbeatRequest {
                        worker_id: id.clone(),
                    })
                    .await;
            }
        });
    }
    let mut stream = client
        .assignments(AssignmentsRequest {
            worker_id: reg.worker_id.clone(),
        })
        .await
        .map_err(|s| CliError::Other(anyhow::anyhow!("assignments: {}", s.message())))?
        .into_inner();
    while let Some(a) = stream.next().await {
        let a = a.map_err(|s| CliError::Other(anyhow::anyhow!("assignments: {}", s.message())))?;
        let id = a.job_id.clone();
        eprintln!("worker: running job {id}");
        let outcome = run_job(&args, &mut client, a).await;
        let (state, reason) = match outcome {
            Outcome::Succeeded => (JobState::Succeeded, String::new()),
            Outcome::Failed(r) => (JobState::Failed, r),
            Outcome::Cancelled => {
                eprintln!("worker: job {id} cancelled");
                continue;
            }
        };
        eprintln!("worker: job {id} {}", state.as_str_name());
        let _ = client
            .report(ReportRequest {
                job_id: id,
                kind: Some(report_request::Kind::State(StateChange {
                    state: state as i32,
                    reason,
                })),
            })
            .await;
    }
    Ok(())
}

pub fn run(args: &Args) -> CliResult {
    if args.exit_with_parent {
        grpc::exit_with_parent();
    }
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    rt.block_on(serve_jobs(args.clone()))
}
