//! `mqmt replay`: a host's replay shard ([`replay::server`]), set up from
//! its flags and the job's files.

use std::path::Path;

use job::JobDir;
use job::roles::ReplayArgs as Args;

use super::grpc;
use super::{CliError, CliResult};

pub fn run(args: &Args) -> CliResult {
    grpc::stop_with_parent()?;
    let dir = JobDir::open(&args.host.job_dir);
    let (_, cfg, _, _) = dir.setup().map_err(|e| CliError::Input(e.to_string()))?;
    let hosts = u64::from(
        dir.spec()
            .map_err(|e| CliError::Input(e.to_string()))?
            .rollout_hosts,
    );
    let resume = match &args.resume {
        Some(path) => {
            let resumed = learner::checkpoint::shard_resume(Path::new(path))?;
            match &resumed {
                Some(_) => tracing::info!("going on from {path}"),
                None => tracing::info!("{path} is a trained checkpoint: training is over"),
            }
            resumed
        }
        None => None,
    };
    let config = args.shard_config(&cfg, hosts, resume, args.token.token()?);
    let channel = args.host.channel();
    let job = dir.id();
    let _in_role = tracing::info_span!("replay", job = %job).entered();
    let role =
        grpc::RoleRuntime::start(&args.metrics, &[("role", "replay"), ("job_id", &job)], &[])?;
    let served = role.block_on(async {
        let listener = grpc::bind(&args.listen).await?;
        let addr = listener.local_addr().map_err(anyhow::Error::from)?;
        let ready = || grpc::announce(args.ready_file.as_deref(), addr);
        replay::server::run(config, channel, listener, ready, role.shutdown.clone())
            .await
            .map_err(|e| match e {
                replay::server::Error::Resume(_) => CliError::Input(format!(
                    "{}: {e}",
                    args.resume.as_deref().unwrap_or_default()
                )),
                e => CliError::Other(e.into()),
            })
    });
    role.finish();
    served
}
