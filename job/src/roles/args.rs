//! Each role's flags, and what the process of a role runs with.

use mqmt_proto::flags::{ClientTls, HealthArgs, MetricsArgs, ServerTls, TokenArgs};

use crate::TrainConfig;

/// Where a job's processes on one host meet: its directory and the
/// iceoryx2 channel from its actors to its replay shard.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct HostJob {
    /// The job's directory (written by the worker).
    #[arg(long)]
    pub job_dir: String,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// The iceoryx2 service from the job's actors to its replay shard.
    #[arg(long)]
    pub service: String,
}

impl HostJob {
    /// The shared-memory channel.
    pub fn channel(&self) -> replay::shm::Channel {
        replay::shm::Channel {
            prefix: self.prefix.clone(),
            service: self.service.clone(),
        }
    }
}

/// `mqmt replay`: a host's replay shard.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct ReplayArgs {
    /// Where the job's processes on this host meet.
    #[command(flatten)]
    pub host: HostJob,
    /// Where to serve `Sample` (port 0: a free one).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub listen: String,
    /// Write the bound address here once listening.
    #[arg(long)]
    pub ready_file: Option<String>,
    /// Batches the learner may fall behind before the actors wait
    /// (default: the job's `service.max_lead`).
    #[arg(long)]
    pub max_lead: Option<u64>,
    /// Go on from this checkpoint (one written in the middle of training):
    /// its replay back in the ring, its transitions and updates counted.
    #[arg(long)]
    pub resume: Option<String>,
    /// The bearer token.
    #[command(flatten)]
    pub token: TokenArgs,
    /// Where its Prometheus series go.
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

/// `mqmt learner`: the learner.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct LearnerArgs {
    /// The job's directory (written by the worker).
    #[arg(long)]
    pub job_dir: String,
    /// The job's id at the coordinator.
    #[arg(long)]
    pub job: String,
    /// The run of the job this learner is (0: any): told that its run is
    /// over (the job was requeued and given to another), it stops.
    #[arg(long, default_value_t = 0)]
    pub run: u64,
    /// The coordinator.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// The replay shards to sample (comma-separated addresses).
    #[arg(long, env = "MQMT_REPLAY", default_value = "")]
    pub replay: String,
    /// Also sample every shard the coordinator lists for the job (its
    /// rollout hosts announce theirs), joining new ones as they come.
    #[arg(long)]
    pub discover: bool,
    /// Fail when no shard has been connected for this many seconds
    /// (default: the job's `service.shard_timeout_secs`).
    #[arg(long)]
    pub shard_timeout: Option<u64>,
    /// Where to serve `WatchWeights` (port 0: a free one).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub listen: String,
    /// Write the bound address here once listening.
    #[arg(long)]
    pub ready_file: Option<String>,
    /// Broadcast the weights every this many updates (default: the job's
    /// `service.publish_every`).
    #[arg(long)]
    pub publish_every: Option<u64>,
    /// Go on from this checkpoint (one written in the middle of training,
    /// which carries the optimiser, the counts, the tests and the replay),
    /// rather than from a fresh network; given the job's trained
    /// checkpoint, go straight to the adaptation phase.
    #[arg(long)]
    pub resume: Option<String>,
    /// The bearer token.
    #[command(flatten)]
    pub token: TokenArgs,
    /// The coordinator's certificate.
    #[command(flatten)]
    pub tls: ClientTls,
    /// Where its Prometheus series go.
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

/// `mqmt actor`: an actor, or a container's actor that follows a slot.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct ActorArgs {
    /// Run in a container of its own: follow the slot the host's worker
    /// publishes in this directory (`mqmt worker --external-actors`),
    /// running whatever actor it names; the other flags come from there.
    #[arg(long, conflicts_with_all = ["job_dir", "learner"])]
    pub follow: Option<String>,
    /// The slot to follow.
    #[arg(long, default_value_t = 0, requires = "follow")]
    pub slot: u32,
    /// The job's directory (written by the worker).
    #[arg(long)]
    pub job_dir: Option<String>,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// The iceoryx2 service from the job's actors to its replay shard.
    #[arg(long)]
    pub service: Option<String>,
    /// The learner serving `WatchWeights`.
    #[arg(long)]
    pub learner: Option<String>,
    /// This actor's index, 0-based.
    #[arg(long, default_value_t = 0)]
    pub index: u32,
    /// How many times this actor was restarted: a restarted actor sends
    /// under a new id, so its shard takes its new sequence.
    #[arg(long, default_value_t = 0)]
    pub generation: u32,
    /// How many actors the job runs.
    #[arg(long, default_value_t = 1)]
    pub actors: u32,
    /// The run's environment steps before this actor starts (a job going
    /// on from a checkpoint): where its ε schedule begins.
    #[arg(long, default_value_t = 0)]
    pub start_step: u64,
    /// When the shard's queue is full: `block` (wait for it) or `drop`
    /// (default: the job's `service.backpressure`).
    #[arg(long)]
    pub backpressure: Option<String>,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1))
    /// (default: the job's `service.apex_alpha`).
    #[arg(long)]
    pub apex_alpha: Option<f64>,
    /// Write one line per applied weights version here: the version, then
    /// µs from the learner publishing it to this actor holding all of it,
    /// then to this actor acting with it (later when the actor was
    /// waiting on a full queue).
    #[arg(long)]
    pub latency_log: Option<String>,
    /// The bearer token.
    #[command(flatten)]
    pub token: TokenArgs,
    /// Where its Prometheus series go.
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

/// `mqmt worker`: takes jobs from the coordinator and runs their
/// processes.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct WorkerArgs {
    /// The coordinator.
    #[arg(long, env = "MQMT_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// What this worker runs: `all` (whole jobs on this host), `learner`
    /// (the learners of jobs with rollout hosts) or `rollout` (one host's
    /// replay shard and actors of such a job).
    #[arg(long, env = "MQMT_ROLE", default_value = "all")]
    pub role: String,
    /// The name or IP other hosts reach this one by (a Kubernetes pod's
    /// DNS name or IP). Set, the learner and the shard listen on every
    /// interface and are announced under it; empty, they stay on loopback.
    #[arg(long, env = "MQMT_ADVERTISE", default_value = "")]
    pub advertise: String,
    /// The port of a rollout host's replay shard (0: a free one). A shard
    /// that dies is started again on the same port.
    #[arg(long, env = "MQMT_SHARD_PORT", default_value_t = 0)]
    pub shard_port: u16,
    /// The port of the learner's `WatchWeights` (0: a free one).
    #[arg(long, env = "MQMT_LEARNER_PORT", default_value_t = 0)]
    pub learner_port: u16,
    /// Where job directories go.
    #[arg(long, default_value = "./mqmt-worker")]
    pub work: String,
    /// This host's name, as the coordinator shows it (default: the
    /// machine's hostname).
    #[arg(long, env = "MQMT_HOST", default_value = "")]
    pub host: String,
    /// Actor processes per job when the job does not say.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// Exit when the process that started this one exits (how `mqmt
    /// serve` starts its local workers).
    #[arg(long)]
    pub exit_with_parent: bool,
    /// Run no actors here: publish each actor's command in this directory
    /// for the actor containers beside this one (`mqmt actor --follow DIR
    /// --slot I`), which must see `--work` and `/dev/shm` too.
    #[arg(long, env = "MQMT_EXTERNAL_ACTORS")]
    pub external_actors: Option<String>,
    /// Restarts of one actor, or of a job's learner or replay shard, before
    /// the job fails.
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    /// The bearer token.
    #[command(flatten)]
    pub token: TokenArgs,
    /// With `--advertise`, serve the learner and the shard beyond loopback
    /// with no token (refused without this flag).
    #[arg(long)]
    pub insecure: bool,
    /// The coordinator's certificate.
    #[command(flatten)]
    pub tls: ClientTls,
    /// The health probe.
    #[command(flatten)]
    pub health: HealthArgs,
    /// Where its Prometheus series go.
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

/// `mqmt serve`: the coordinator, and its local workers.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct ServeArgs {
    /// Where to listen for users and workers.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Where jobs and checkpoints are kept.
    #[arg(long, default_value = "./mqmt-data")]
    pub data: String,
    /// Workers to start on this host (0: wait for remote ones).
    #[arg(long, default_value_t = 1)]
    pub local_workers: u32,
    /// Actor processes per job when a job does not say.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// Write the bound address here once listening.
    #[arg(long)]
    pub ready_file: Option<String>,
    /// Restarts of one actor before its job fails (local workers).
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    /// The iceoryx2 prefix for local workers.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// The bearer token.
    #[command(flatten)]
    pub token: TokenArgs,
    /// Serve beyond loopback with no token (refused without this flag).
    #[arg(long)]
    pub insecure: bool,
    /// The server's certificate and key.
    #[command(flatten)]
    pub tls: ServerTls,
    /// The health probe.
    #[command(flatten)]
    pub health: HealthArgs,
    /// Where its Prometheus series go.
    #[command(flatten)]
    pub metrics: MetricsArgs,
    /// A TOML file of settings every job starts from (the keys of `mqmt
    /// train --config`, and `[adapt]`); a job's own settings override them
    /// key by key.
    #[arg(long, env = "MQMT_JOB_DEFAULTS")]
    pub job_defaults: Option<String>,
    /// The certificate local workers trust for this server (default: its
    /// own `--tls-cert`, right for a self-signed one).
    #[arg(long)]
    pub workers_tls_ca: Option<String>,
}

impl ReplayArgs {
    /// What the shard runs with: the job's settings `cfg` for one of
    /// `hosts` rollout hosts (each holds its part of the learning-starts
    /// steps; the updates per step stay the run's), going on from
    /// `resume`, serving with `token`.
    pub fn shard_config(
        &self,
        cfg: &TrainConfig,
        hosts: u64,
        resume: Option<replay::server::Resumed>,
        token: Option<String>,
    ) -> replay::server::ShardConfig {
        replay::server::ShardConfig {
            capacity: cfg.replay_capacity,
            limiter: replay::shard::Limiter {
                learning_starts: cfg.learning_starts.div_ceil(hosts.max(1)),
                ratio: cfg.replay_ratio(),
                max_lead: self.max_lead.unwrap_or(cfg.service.max_lead).max(1),
                total: cfg.steps,
            },
            batch_size: cfg.learner.batch_size,
            history: cfg.learner.model.context_len,
            token,
            resume,
        }
    }
}

impl ActorArgs {
    /// What the actor runs with, following `learner`: the job's settings
    /// `cfg` for its `tasks` tasks, with this actor's place in the job
    /// and the flags that override the job's `[service]` settings.
    pub fn actor_config(
        &self,
        cfg: &TrainConfig,
        tasks: usize,
        learner: &str,
        token: Option<String>,
    ) -> Result<actor::process::ActorConfig, String> {
        let backpressure = match self.backpressure.as_deref() {
            None => cfg.service.backpressure,
            Some("block") => replay::shm::Backpressure::Block,
            Some("drop") => replay::shm::Backpressure::Drop,
            Some(other) => return Err(format!("--backpressure {other}: use block or drop")),
        };
        Ok(actor::process::ActorConfig {
            index: self.index,
            actors: self.actors,
            generation: self.generation,
            start_step: self.start_step,
            seed: cfg.seed,
            tasks,
            context_len: cfg.learner.model.context_len,
            acting: cfg.acting(),
            exploration: cfg.exploration(),
            apex_alpha: self.apex_alpha.unwrap_or(cfg.service.apex_alpha),
            backpressure,
            learner: learner.to_string(),
            token,
            latency_log: self.latency_log.as_ref().map(std::path::PathBuf::from),
        })
    }
}
