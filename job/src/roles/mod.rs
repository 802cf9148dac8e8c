//! The command line of each process a job runs: the replay shard
//! ([`ReplayArgs`]), the learner ([`LearnerArgs`]), an actor
//! ([`ActorArgs`]) and the worker that starts them ([`WorkerArgs`]).
//!
//! The binary's role subcommands parse these types, and whoever starts a
//! role writes its command line with [`Invocation::to_args`], so that the
//! flags a role reads and those its parent writes are one definition:
//! [`Invocation::from_args`] reads back what `to_args` wrote (tested for
//! every role). `mqmt serve`'s own flags are [`ServeArgs`]. A learner's exit code says how it ended ([`Outcome`]).

mod args;
mod write;

use clap::{Parser, Subcommand};

pub use args::{ActorArgs, HostJob, LearnerArgs, ReplayArgs, ServeArgs, WorkerArgs};
use write::Args;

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
    use mqmt_proto::flags::{ClientTls, HealthArgs, MetricsArgs, TokenArgs};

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
