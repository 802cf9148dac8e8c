//! `mqmt actor`: one actor process ([`actor::process`]), set up from its
//! flags and the job's files, or a container's actor that follows a slot.

use std::path::{Path, PathBuf};

use ::actor::process::{ActorConfig, Error};
use job::JobDir;
use job::roles::{ActorArgs as Args, HostJob};
use learner::{Inputs, Learner, OwnedNet};
use replay::shm::Backpressure;

use super::grpc;
use super::{CliError, CliResult};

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
    let host = HostJob {
        job_dir: job_dir.clone(),
        prefix: args.prefix.clone(),
        service: service.clone(),
    };
    grpc::stop_with_parent()?;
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
