//! `mqmt learner`: the learner process ([`learner::process`]), set up
//! from its flags and the job's files ([`Config::from_args`]).

use job::roles::LearnerArgs as Args;
use learner::process::{Config, Error, Outcome};

use super::CliError;
use super::grpc;

impl From<Error> for CliError {
    fn from(e: Error) -> Self {
        match e {
            Error::Input(e) => CliError::Input(e),
            Error::Transport(e) => e.into(),
            e => CliError::Other(e.into()),
        }
    }
}

/// Runs the learner; its exit code says how it ended (0 done, 3
/// cancelled, 4 asked to stop).
pub fn run(args: &Args) -> Result<u8, CliError> {
    grpc::stop_with_parent()?;
    let (config, setup) = Config::from_args(args)?;
    let _in_role = tracing::info_span!("learner", job = %args.job).entered();
    let role = grpc::RoleRuntime::start(
        &args.metrics,
        &[("role", "learner"), ("job_id", &args.job)],
        &["phase"],
    )?;
    let listener = role.block_on(grpc::bind(&args.listen))?;
    let addr = listener.local_addr().map_err(anyhow::Error::from)?;
    grpc::announce(args.ready_file.as_deref(), addr).map_err(|e| CliError::Other(e.into()))?;
    let shutdown = role.shutdown.clone();
    let outcome = role.run(|| learner::process::run(config, setup, listener, shutdown));
    role.finish();
    let outcome = outcome?;
    match outcome {
        Outcome::Done => {}
        Outcome::Cancelled => tracing::info!("the job was cancelled"),
        Outcome::Terminated => tracing::info!("asked to stop: checkpointed and left"),
    }
    Ok(outcome.exit_code())
}
