//! `mqmt learner`: the learner process ([`learner::process`]), set up
//! from its flags and the job's files.

use std::path::Path;
use std::time::Duration;

use learner::process::{AdaptJob, Config, Error, Outcome, Start};
use ltl::Arena;

use job::JobDir;
use job::roles::LearnerArgs as Args;

use super::CliError;
use super::grpc;

/// Runs the learner; its exit code says how it ended (0 done, 3
/// cancelled, 4 asked to stop).
pub fn run(args: &Args) -> Result<u8, CliError> {
    grpc::stop_with_parent()?;
    let dir = JobDir::open(&args.job_dir);
    let spec = dir.spec().map_err(|e| CliError::Input(e.to_string()))?;
    let (setup, train, adapt, props) = super::job::train_setup(&dir)?;
    let start = match &args.resume {
        None => Start::Fresh,
        // The job's trained checkpoint (training was over): only the
        // adaptation phase is left.
        Some(path)
            if job::checkpoint::resume_counts(Path::new(path))
                .map_err(|e| CliError::Other(e.into()))?
                .is_none() =>
        {
            Start::Trained(path.into())
        }
        Some(path) => Start::Resume(path.into()),
    };
    let adapt = if spec.adapt_map_text.is_empty() {
        None
    } else {
        let (map_name, tasks_name) = (dir.file("adapt.map"), dir.file("adapt.ltl"));
        let mut arena = Arena::new();
        let tasks = super::load_tasks(&mut arena, &tasks_name)?;
        Some(AdaptJob {
            config: adapt,
            map: super::load_map(&map_name)?,
            map_name,
            arena,
            tasks,
            tasks_name,
        })
    };
    let config = Config {
        job: args.job.clone(),
        run: args.run,
        coordinator: grpc::endpoint(&args.server, &args.tls)?,
        token: args.token.token()?,
        replay: args
            .replay
            .split(',')
            .map(str::trim)
            .filter(|a| !a.is_empty())
            .map(String::from)
            .collect(),
        discover: args.discover,
        shard_timeout: Duration::from_secs(
            args.shard_timeout
                .unwrap_or(train.service.shard_timeout_secs)
                .max(1),
        ),
        publish_every: args.publish_every.unwrap_or(train.service.publish_every),
        out: dir.dir.join("out"),
        train,
        props,
        start,
        adapt,
    };
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _entered = rt.enter();
    let shutdown = grpc::shutdown_on_signals();
    let role = tracing::info_span!("learner", job = %args.job);
    let _in_role = role.enter();
    rt.block_on(args.metrics.start(
        &[("role", "learner"), ("job_id", &args.job)],
        &["phase"],
        mqmt_proto::metrics::no_children(),
        shutdown.clone(),
    ))?;
    let listener = rt.block_on(grpc::bind(&args.listen))?;
    let addr = listener.local_addr().map_err(anyhow::Error::from)?;
    grpc::announce(args.ready_file.as_deref(), addr).map_err(|e| CliError::Other(e.into()))?;
    let outcome = learner::process::run(config, setup, listener, shutdown);
    args.metrics.finish();
    // A blocking task left in the runtime (a name lookup) must not hold
    // the exit past the worker's grace.
    drop(_in_role);
    drop(_entered);
    rt.shutdown_timeout(Duration::from_secs(1));
    match outcome {
        Ok(outcome) => {
            match outcome {
                Outcome::Done => {}
                Outcome::Cancelled => tracing::info!("the job was cancelled"),
                Outcome::Terminated => tracing::info!("asked to stop: checkpointed and left"),
            }
            Ok(outcome.exit_code())
        }
        Err(Error::Input(e)) => Err(CliError::Input(e)),
        Err(Error::Transport(e)) => Err(e.into()),
        Err(e) => Err(CliError::Other(e.into())),
    }
}
