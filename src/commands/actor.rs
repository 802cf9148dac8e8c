//! `mqmt actor`: one actor process ([`actor::process`]), set up from its
//! flags and the job's files, or a container's actor that follows a slot.

use std::path::Path;

use ::actor::process::Error;
use job::JobDir;
use job::roles::{ActorArgs as Args, HostJob};
use learner::{Inputs, Learner, OwnedNet};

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
    let (setup, cfg, _, _) = dir.setup().map_err(|e| CliError::Input(e.to_string()))?;
    let config = args
        .actor_config(&cfg, setup.tasks.len(), learner, args.token.token()?)
        .map_err(CliError::Input)?;
    let mut net = OwnedNet {
        setup: &setup,
        learner: Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)
            .map_err(anyhow::Error::from)?,
        inputs: Inputs::default(),
    };
    let (job, index) = (dir.id(), args.index.to_string());
    let _in_role = tracing::info_span!("actor", index = args.index, job = %job).entered();
    let role = grpc::RoleRuntime::start(
        &args.metrics,
        &[("role", "actor"), ("job_id", &job), ("actor", &index)],
        &[],
    )?;
    let channel = host.channel();
    let outcome = role
        .run(|| ::actor::process::run(&config, &setup.world, &mut net, &channel, &role.shutdown));
    role.finish();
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
