//! `mqmt worker`: a worker ([`coordinator::worker::serve`]) until SIGTERM.

use coordinator::worker::Error;
use job::roles::{LogFormat, WorkerArgs};

use super::grpc;
use super::{CliError, CliResult};

pub fn run(args: &WorkerArgs, log_format: LogFormat) -> CliResult {
    if args.exit_with_parent {
        grpc::stop_with_parent()?;
    }
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    // Its roles log as it does; text is their own default.
    let log_format = (log_format == LogFormat::Json).then_some(LogFormat::Json);
    rt.block_on(async {
        let shutdown = grpc::shutdown_on_signals();
        coordinator::worker::serve(args, log_format, shutdown).await
    })
    .map_err(|e| match e {
        Error::Input(m) => CliError::Input(m),
        Error::Transport(e) => e.into(),
        e => CliError::Other(e.into()),
    })
}
