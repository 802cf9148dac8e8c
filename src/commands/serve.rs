//! `mqmt serve`: the coordinator ([`coordinator::server::run`]) until
//! SIGTERM or ^C.

use std::time::Duration;

use coordinator::server::{Config, Error};
use job::roles::ServeArgs;

use super::grpc;
use super::{CliError, CliResult};

impl From<Error> for CliError {
    fn from(e: Error) -> Self {
        match e {
            Error::Input(m) => CliError::Input(m),
            Error::Transport(e) => e.into(),
            Error::Other(m) => CliError::Other(anyhow::anyhow!(m)),
        }
    }
}

pub fn run(args: &ServeArgs) -> CliResult {
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _in_role = tracing::info_span!("serve").entered();
    grpc::refuse_unprotected(
        "serve --listen",
        &args.listen,
        &args.token.token()?,
        args.insecure,
    )?;
    rt.block_on(async {
        let config = Config::from_args(args)?;
        let listener = grpc::bind(&args.listen).await?;
        // SIGTERM (Kubernetes) or ^C: stop taking calls, finish the open
        // ones; the job store is consistent after every write.
        let shutdown = grpc::shutdown_on_signals();
        tokio::select! {
            r = coordinator::server::run(config, listener, shutdown.clone().cancelled_owned()) => {
                r.map_err(CliError::from)
            }
            // Workers' assignment streams never end by themselves.
            _ = async {
                shutdown.cancelled().await;
                tokio::time::sleep(Duration::from_secs(5)).await;
            } => {
                tracing::info!("stopped");
                Ok(())
            }
        }
    })
}
