//! The command line of each process a job runs: the replay shard
//! ([`ReplayArgs`]), the learner ([`LearnerArgs`]), an actor
//! ([`ActorArgs`]) and the worker that starts them ([`WorkerArgs`]).
//!
//! The binary's role subcommands parse these types, and whoever starts a
//! role writes its command line with [`Invocation::to_args`], so that the
//! flags a role reads and those its parent writes are one definition:
//! [`Invocation::from_args`] reads back what `to_args` wrote (tested for
//! every role). A learner's exit code says how it ended ([`Outcome`]).

use clap::{Parser, Subcommand};
use mqmt_proto::flags::{ClientTls, HealthArgs, MetricsArgs, ServerTls, TokenArgs};

/// The environment variable a spawning process sets to its pid, so that
/// a role it started can tell its parent died before the role looked.
pub const PARENT_PID: &str = "MQMT_PARENT_PID";

/// How log lines are written on standard error.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

impl LogFormat {
    /// The flag's value.
    pub fn as_str(self) -> &'static str {
        match self {
            LogFormat::Text => "text",
            LogFormat::Json => "json",
        }
    }
}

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

    fn push(&self, a: &mut Args) {
        a.value("--job-dir", &self.job_dir);
        a.value("--prefix", &self.prefix);
        a.value("--service", &self.service);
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

/// A process a worker (or `mqmt serve`, for its local workers) starts:
/// the binary's last four subcommands, in this order.
#[derive(Subcommand, Clone, Debug, PartialEq)]
pub enum Role {
    /// A worker: takes jobs from the coordinator and runs their processes.
    Worker(WorkerArgs),
    /// Process role: a host's replay shard (iceoryx2 in, gRPC `Sample` out).
    Replay(ReplayArgs),
    /// Process role: the learner (samples the shards, updates, broadcasts weights).
    Learner(LearnerArgs),
    /// Process role: an actor (steps environments, publishes transitions).
    Actor(ActorArgs),
}

/// A role's whole command line: the role and the log format it writes.
#[derive(Parser, Clone, Debug, PartialEq)]
#[command(name = "mqmt", no_binary_name = true)]
pub struct Invocation {
    /// How the role's log lines are written (the binary's global
    /// `--log-format`); unset, the role's own default.
    #[arg(long, global = true, value_enum)]
    pub log_format: Option<LogFormat>,
    /// The role and its flags.
    #[command(subcommand)]
    pub role: Role,
}

impl Invocation {
    /// `role`, logging as `log_format` says.
    pub fn new(role: Role, log_format: Option<LogFormat>) -> Invocation {
        Invocation { log_format, role }
    }

    /// The arguments of the binary that run this role: the subcommand,
    /// then every flag that is not its default.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Args::default();
        match &self.role {
            Role::Replay(r) => {
                a.word("replay");
                r.push(&mut a);
            }
            Role::Learner(l) => {
                a.word("learner");
                l.push(&mut a);
            }
            Role::Actor(r) => {
                a.word("actor");
                r.push(&mut a);
            }
            Role::Worker(w) => {
                a.word("worker");
                w.push(&mut a);
            }
        }
        if let Some(f) = self.log_format {
            a.value("--log-format", f.as_str());
        }
        a.0
    }

    /// Reads a command line [`Invocation::to_args`] wrote.
    pub fn from_args<I, T>(args: I) -> Result<Invocation, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        Invocation::try_parse_from(args)
    }
}

/// A command line being written.
#[derive(Default)]
struct Args(Vec<String>);

impl Args {
    fn word(&mut self, w: &str) {
        self.0.push(w.to_string());
    }

    fn value(&mut self, flag: &str, v: impl ToString) {
        self.0.extend([flag.to_string(), v.to_string()]);
    }

    fn some(&mut self, flag: &str, v: Option<impl ToString>) {
        if let Some(v) = v {
            self.value(flag, v);
        }
    }

    fn flag(&mut self, flag: &str, on: bool) {
        if on {
            self.word(flag);
        }
    }

    fn token(&mut self, t: &TokenArgs) {
        self.some("--token-file", t.token_file.as_ref());
    }

    fn tls(&mut self, t: &ClientTls) {
        self.some("--tls-ca", t.tls_ca.as_ref());
    }

    fn metrics(&mut self, m: &MetricsArgs) {
        self.some("--metrics-listen", m.metrics_listen.as_ref());
        self.some("--metrics-file", m.metrics_file.as_ref());
        for l in &m.metrics_label {
            self.value("--metrics-label", l);
        }
    }
}

impl ReplayArgs {
    fn push(&self, a: &mut Args) {
        self.host.push(a);
        a.value("--listen", &self.listen);
        a.some("--ready-file", self.ready_file.as_ref());
        a.some("--max-lead", self.max_lead);
        a.some("--resume", self.resume.as_ref());
        a.token(&self.token);
        a.metrics(&self.metrics);
    }
}

impl LearnerArgs {
    fn push(&self, a: &mut Args) {
        a.value("--job-dir", &self.job_dir);
        a.value("--job", &self.job);
        a.value("--run", self.run);
        a.value("--server", &self.server);
        if !self.replay.is_empty() {
            a.value("--replay", &self.replay);
        }
        a.flag("--discover", self.discover);
        a.some("--shard-timeout", self.shard_timeout);
        a.value("--listen", &self.listen);
        a.some("--ready-file", self.ready_file.as_ref());
        a.some("--publish-every", self.publish_every);
        a.some("--resume", self.resume.as_ref());
        a.token(&self.token);
        a.tls(&self.tls);
        a.metrics(&self.metrics);
    }
}

impl ActorArgs {
    fn push(&self, a: &mut Args) {
        if let Some(dir) = &self.follow {
            a.value("--follow", dir);
            a.value("--slot", self.slot);
        }
        a.some("--job-dir", self.job_dir.as_ref());
        a.value("--prefix", &self.prefix);
        a.some("--service", self.service.as_ref());
        a.some("--learner", self.learner.as_ref());
        a.value("--index", self.index);
        a.value("--actors", self.actors);
        a.value("--generation", self.generation);
        a.value("--start-step", self.start_step);
        a.some("--backpressure", self.backpressure.as_ref());
        a.some("--apex-alpha", self.apex_alpha);
        a.some("--latency-log", self.latency_log.as_ref());
        a.token(&self.token);
        a.metrics(&self.metrics);
    }
}

impl WorkerArgs {
    fn push(&self, a: &mut Args) {
        a.value("--server", &self.server);
        a.value("--role", &self.role);
        a.value("--advertise", &self.advertise);
        a.value("--shard-port", self.shard_port);
        a.value("--learner-port", self.learner_port);
        a.value("--work", &self.work);
        a.value("--host", &self.host);
        a.value("--actors", self.actors);
        a.value("--prefix", &self.prefix);
        a.flag("--exit-with-parent", self.exit_with_parent);
        a.some("--external-actors", self.external_actors.as_ref());
        a.value("--max-restarts", self.max_restarts);
        a.token(&self.token);
        a.flag("--insecure", self.insecure);
        a.tls(&self.tls);
        a.some("--health-listen", self.health.health_listen.as_ref());
        a.metrics(&self.metrics);
    }
}

/// How a learner ended without failing, read by the worker from its exit
/// code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// It trained (and adapted, when asked) and uploaded everything.
    Done,
    /// The job was cancelled, or its run given to another learner.
    Cancelled,
    /// It was asked to stop: it checkpointed and left.
    Terminated,
}

impl Outcome {
    /// The process exit code a worker reads it by.
    pub const fn exit_code(self) -> u8 {
        match self {
            Outcome::Done => 0,
            Outcome::Cancelled => 3,
            Outcome::Terminated => 4,
        }
    }

    /// The outcome an exit code says (`None`: the learner failed).
    pub fn from_exit_code(code: i32) -> Option<Outcome> {
        [Outcome::Done, Outcome::Cancelled, Outcome::Terminated]
            .into_iter()
            .find(|o| i32::from(o.exit_code()) == code)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics() -> MetricsArgs {
        MetricsArgs {
            metrics_listen: None,
            metrics_file: Some("/w/j/actor-1.prom".into()),
            metrics_label: vec!["job_id=j".into(), "role=actor".into()],
        }
    }

    fn token() -> TokenArgs {
        TokenArgs {
            token_file: Some("/t".into()),
        }
    }

    /// Every role, with every kind of flag set or left at its default.
    fn roles() -> Vec<Role> {
        let host = HostJob {
            job_dir: "/w/j".into(),
            prefix: "mqmt_".into(),
            service: "mqmt/j/1".into(),
        };
        vec![
            Role::Replay(ReplayArgs {
                host: host.clone(),
                listen: "0.0.0.0:4".into(),
                ready_file: Some("/w/j/replay.addr".into()),
                max_lead: None,
                resume: Some("/w/j/resume.safetensors".into()),
                token: token(),
                metrics: metrics(),
            }),
            Role::Learner(LearnerArgs {
                job_dir: "/w/j".into(),
                job: "j".into(),
                run: 7,
                server: "https://c:50051".into(),
                replay: String::new(),
                discover: true,
                shard_timeout: Some(9),
                listen: "127.0.0.1:0".into(),
                ready_file: None,
                publish_every: None,
                resume: None,
                token: TokenArgs::default(),
                tls: ClientTls {
                    tls_ca: Some("/ca.pem".into()),
                },
                metrics: MetricsArgs::default(),
            }),
            Role::Actor(ActorArgs {
                job_dir: Some("/w/j".into()),
                prefix: "p_".into(),
                service: Some("mqmt/j/1".into()),
                learner: Some("127.0.0.1:5".into()),
                index: 3,
                generation: 2,
                actors: 6,
                start_step: 500,
                backpressure: Some("drop".into()),
                apex_alpha: Some(0.5),
                latency_log: Some("/w/j/actor-1.latency".into()),
                token: token(),
                metrics: metrics(),
                ..ActorArgs::default()
            }),
            Role::Actor(ActorArgs {
                follow: Some("/slots".into()),
                slot: 2,
                prefix: "mqmt_".into(),
                actors: 1,
                ..ActorArgs::default()
            }),
            Role::Worker(WorkerArgs {
                server: "http://127.0.0.1:1".into(),
                role: "all".into(),
                work: "/w/worker-0".into(),
                host: "local-0".into(),
                actors: 2,
                prefix: "mqmt_".into(),
                exit_with_parent: true,
                max_restarts: 3,
                health: HealthArgs {
                    health_listen: Some("127.0.0.1:0".into()),
                },
                ..WorkerArgs::default()
            }),
        ]
    }

    #[test]
    fn every_role_reads_back_the_command_line_written_for_it() {
        for role in roles() {
            for log_format in [None, Some(LogFormat::Json)] {
                let written = Invocation::new(role.clone(), log_format);
                let args = written.to_args();
                let read = Invocation::from_args(&args)
                    .unwrap_or_else(|e| panic!("{args:?} does not parse: {e}"));
                assert_eq!(read, written, "{args:?}");
            }
        }
    }

    #[test]
    fn a_learner_named_no_shard_discovers_them_and_one_named_shards_samples_them() {
        let Role::Learner(mut l) = roles().swap_remove(1) else {
            unreachable!("the second role is the learner")
        };
        let args = Invocation::new(Role::Learner(l.clone()), None).to_args();
        assert!(args.contains(&"--discover".to_string()));
        assert!(!args.contains(&"--replay".to_string()));
        l.discover = false;
        l.replay = "127.0.0.1:5".into();
        let args = Invocation::new(Role::Learner(l), None).to_args();
        let at = args.iter().position(|a| a == "--replay").unwrap();
        assert_eq!(args[at + 1], "127.0.0.1:5");
        assert!(!args.contains(&"--discover".to_string()));
    }

    #[test]
    fn an_exit_code_reads_back_as_its_outcome() {
        for o in [Outcome::Done, Outcome::Cancelled, Outcome::Terminated] {
            assert_eq!(Outcome::from_exit_code(o.exit_code().into()), Some(o));
        }
        assert_eq!(Outcome::from_exit_code(1), None);
    }
}
