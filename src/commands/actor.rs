//! `mqmt actor`: one actor process ([`actor::process`]), set up from its
//! flags and the job's files, or a container's actor that follows a slot.

use std::path::{Path, PathBuf};

use ::actor::process::{ActorConfig, Error};
use learner::{Inputs, Learner, OwnedNet};
use replay::shm::Backpressure;

use super::grpc;
use super::job::JobDir;
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// Run in a container of its own: follow the slot the host's worker
    /// publishes in this directory (`mqmt worker --external-actors`),
    /// running whatever actor it names; the other flags come from there.
    #[arg(long, conflicts_with_all = ["job_dir", "learner"])]
    follow: Option<String>,
    /// The slot to follow.
    #[arg(long, default_value_t = 0, requires = "follow")]
    slot: u32,
    /// The job's directory (written by the worker).
    #[arg(long)]
    job_dir: Option<String>,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    prefix: String,
    /// The iceoryx2 service from the job's actors to its replay shard.
    #[arg(long)]
    service: Option<String>,
    /// The learner serving `WatchWeights`.
    #[arg(long)]
    learner: Option<String>,
    /// This actor's index, 0-based.
    #[arg(long, default_value_t = 0)]
    index: u32,
    /// How many times this actor was restarted: a restarted actor sends
    /// under a new id, so its shard takes its new sequence.
    #[arg(long, default_value_t = 0)]
    generation: u32,
    /// How many actors the job runs.
    #[arg(long, default_value_t = 1)]
    actors: u32,
    /// The run's environment steps before this actor starts (a job going
    /// on from a checkpoint): where its ε schedule begins.
    #[arg(long, default_value_t = 0)]
    start_step: u64,
    /// When the shard's queue is full: `block` (wait for it) or `drop`
    /// (default: the job's `service.backpressure`).
    #[arg(long)]
    backpressure: Option<String>,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1))
    /// (default: the job's `service.apex_alpha`).
    #[arg(long)]
    apex_alpha: Option<f64>,
    /// Write one line per applied weights version here: the version, then
    /// µs from the learner publishing it to this actor holding all of it,
    /// then to this actor acting with it (later when the actor was
    /// waiting on a full queue).
    #[arg(long)]
    latency_log: Option<String>,
    #[command(flatten)]
    token: grpc::TokenArgs,
    #[command(flatten)]
    metrics: grpc::MetricsArgs,
}

pub fn run(args: &Args) -> CliResult {
    if let Some(dir) = &args.follow {
        return follow(dir, args.slot);
    }
    let (Some(job_dir), Some(service), Some(learner)) =
        (&args.job_dir, &args.service, &args.learner)
    else {
        return Err(CliError::Input(
            "an actor needs --job-dir, --service and --learner (or --follow DIR)".into(),
        ));
    };
    let host = super::job::HostJob {
        job_dir: job_dir.clone(),
        prefix: args.prefix.clone(),
        service: service.clone(),
    };
    grpc::exit_with_parent();
    let dir = JobDir::open(&host.job_dir);
    let (setup, cfg, _, _) = super::job::train_setup(&dir)?;
    let backpressure = match args.backpressure.as_deref() {
        None => cfg.service.backpressure,
        Some("block") => Backpressure::Block,
        Some("drop") => Backpressure::Drop,
        Some(other) => {
            return Err(CliError::Input(format!(
                "--backpressure {other}: use block or drop"
            )));
        }
    };
    let config = ActorConfig {
        index: args.index,
        actors: args.actors,
        generation: args.generation,
        start_step: args.start_step,
        seed: cfg.seed,
        tasks: setup.tasks.len(),
        context_len: cfg.learner.model.context_len,
        acting: cfg.acting(),
        exploration: cfg.exploration(),
        apex_alpha: args.apex_alpha.unwrap_or(cfg.service.apex_alpha),
        backpressure,
        learner: learner.clone(),
        token: args.token.token()?,
        latency_log: args.latency_log.as_ref().map(PathBuf::from),
    };
    let mut net = OwnedNet {
        setup: &setup,
        learner: Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)
            .map_err(anyhow::Error::from)?,
        inputs: Inputs::default(),
    };
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _entered = rt.enter();
    let shutdown = grpc::shutdown_on_signals();
    let role = tracing::info_span!(
        "actor",
        index = args.index,
        job = %dir.dir.file_name().unwrap_or_default().to_string_lossy()
    );
    let _in_role = role.enter();
    let (job, index) = (
        dir.dir
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string(),
        args.index.to_string(),
    );
    rt.block_on(args.metrics.start(
        &[("role", "actor"), ("job_id", &job), ("actor", &index)],
        &[],
        mqmt_proto::metrics::no_children(),
        shutdown.clone(),
    ))?;
    let outcome =
        ::actor::process::run(&config, &setup.world, &mut net, &host.channel(), &shutdown);
    args.metrics.finish();
    drop(_in_role);
    drop(_entered);
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    match outcome {
        Ok(r) => {
            tracing::info!(
                steps = r.steps,
                secs = r.acting_secs,
                "{} env steps in {:.1} s of acting ({:.0} steps/s, waits on the shard included)",
                r.steps,
                r.acting_secs,
                r.steps as f64 / r.acting_secs.max(1e-9)
            );
            Ok(())
        }
        Err(e @ (Error::Config(_) | Error::Transport(_))) => Err(CliError::Input(e.to_string())),
        Err(e) => Err(CliError::Other(e.into())),
    }
}

/// Runs what slot `slot` of `dir` says, one command at a time, until
/// SIGTERM.
fn follow(dir: &str, slot: u32) -> CliResult {
    let exe = std::env::current_exe().map_err(anyhow::Error::from)?;
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _entered = rt.enter();
    let shutdown = grpc::shutdown_on_signals();
    let role = tracing::info_span!("actor", slot);
    let _in_role = role.enter();
    coordinator::slots::follow(Path::new(dir), slot, &exe, &shutdown)
        .map_err(|e| CliError::Input(format!("--follow {dir}: {e}")))
}
