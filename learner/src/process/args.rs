//! A learner's settings ([`Config`]) from its flags ([`LearnerArgs`]) and
//! the job's directory: what `mqmt learner` runs with.

use std::path::Path;
use std::time::Duration;

use job::roles::LearnerArgs;
use job::{JobDir, Setup};
use mqmt_proto::transport;

use super::{AdaptJob, Config, Error, Start};

impl Config {
    /// The learner `args` describe, and the job's training world.
    pub fn from_args(args: &LearnerArgs) -> Result<(Config, Setup), Error> {
        let input = |e: &dyn std::fmt::Display| Error::Input(e.to_string());
        let dir = JobDir::open(&args.job_dir);
        let (setup, train, adapt, props) = dir.setup().map_err(|e| input(&e))?;
        let start = match &args.resume {
            None => Start::Fresh,
            // The job's trained checkpoint (training was over): only the
            // adaptation phase is left.
            Some(path) if job::checkpoint::resume_counts(Path::new(path))?.is_none() => {
                Start::Trained(path.into())
            }
            Some(path) => Start::Resume(path.into()),
        };
        let adapt = dir
            .adaptation()
            .map_err(|e| input(&e))?
            .map(|(map, arena, tasks)| AdaptJob {
                config: adapt,
                map,
                map_name: dir.file("adapt.map"),
                arena,
                tasks,
                tasks_name: dir.file("adapt.ltl"),
            });
        let config = Config {
            job: args.job.clone(),
            run: args.run,
            coordinator: transport::endpoint(
                &args.server,
                args.tls.tls_ca.as_deref().map(Path::new),
            )?,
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
        Ok((config, setup))
    }
}
