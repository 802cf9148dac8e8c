//! `mqmt replay`: a host's replay shard ([`replay::server`]), set up from
//! its flags and the job's files.

use std::path::Path;

use replay::server::{Resumed, ShardConfig};
use replay::shard::Limiter;

use job::JobDir;
use job::roles::ReplayArgs as Args;

use super::grpc;
use super::{CliError, CliResult};

pub fn run(args: &Args) -> CliResult {
    grpc::stop_with_parent()?;
    let dir = JobDir::open(&args.host.job_dir);
    let (_, cfg, _, _) = super::job::train_setup(&dir)?;
    // With several rollout hosts, each shard holds its part of the
    // learning-starts steps; the updates per step stay the run's.
    let hosts = u64::from(
        dir.spec()
            .map_err(|e| CliError::Input(e.to_string()))?
            .rollout_hosts
            .max(1),
    );
    let limiter = Limiter {
        learning_starts: cfg.learning_starts.div_ceil(hosts),
        ratio: cfg.replay_ratio(),
        max_lead: args.max_lead.unwrap_or(cfg.service.max_lead).max(1),
        total: cfg.steps,
    };
    // The job's trained checkpoint has no replay to go on from: training
    // is over, and this shard only stands by.
    let resume = match &args.resume {
        Some(path)
            if job::checkpoint::resume_counts(Path::new(path))
                .map_err(|e| CliError::Other(e.into()))?
                .is_none() =>
        {
            tracing::info!("{path} is a trained checkpoint: training is over");
            None
        }
        Some(path) => {
            let r = learner::load_resume(Path::new(path))?;
            let used = match r
                .point
                .shards
                .iter()
                .find(|s| s.instance == r.point.instance)
            {
                Some(s) => s.taken,
                None => r.updates,
            };
            tracing::info!("going on from {path}");
            Some(Resumed {
                replay: r.point.replay,
                inserted: r.point.inserted,
                used,
                instance: r.point.instance,
            })
        }
        None => None,
    };
    let config = ShardConfig {
        capacity: cfg.replay_capacity,
        limiter,
        batch_size: cfg.learner.batch_size,
        history: cfg.learner.model.context_len,
        token: args.token.token()?,
        resume,
    };
    let channel = args.host.channel();
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let role = tracing::info_span!(
        "replay",
        job = %dir.dir.file_name().unwrap_or_default().to_string_lossy()
    );
    let _entered = role.enter();
    let job = dir
        .dir
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    let served = rt.block_on(async {
        let shutdown = grpc::shutdown_on_signals();
        args.metrics
            .start(
                &[("role", "replay"), ("job_id", &job)],
                &[],
                mqmt_proto::metrics::no_children(),
                shutdown.clone(),
            )
            .await?;
        let listener = grpc::bind(&args.listen).await?;
        let addr = listener.local_addr().map_err(anyhow::Error::from)?;
        let ready = || grpc::announce(args.ready_file.as_deref(), addr);
        replay::server::run(config, channel, listener, ready, shutdown)
            .await
            .map_err(|e| match e {
                replay::server::Error::Resume(_) => CliError::Input(format!(
                    "{}: {e}",
                    args.resume.as_deref().unwrap_or_default()
                )),
                e => CliError::Other(e.into()),
            })
    });
    args.metrics.finish();
    served
}
