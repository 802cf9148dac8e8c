//! A job as the worker runs it, and the command line of each of its
//! roles: the replay shard, the learner and the actors.

use std::path::{Path, PathBuf};
use std::time::Duration;

use mqmt_proto::v1::JobSpec;
use tokio_util::sync::CancellationToken;

use super::procs::{Actor, Proc};
use super::{Config, Failure};
use crate::slots::Slot;
use job::JobDir;
use job::roles::{self, ActorArgs, HostJob, Invocation, LearnerArgs, ReplayArgs};
use mqmt_proto::flags::{ClientTls, MetricsArgs, TokenArgs};

/// What the worker runs a job with: its directory, its channel and the
/// flags every child gets.
pub(super) struct JobCtx<'a> {
    pub(super) cfg: &'a Config,
    pub(super) id: String,
    /// The run of the job this assignment is.
    pub(super) run: u64,
    pub(super) job: JobDir,
    pub(super) spec: JobSpec,
    pub(super) service: String,
    pub(super) actors: u32,
    /// The token every role calls and serves with.
    pub(super) token: TokenArgs,
    /// The checkpoint the job's processes go on from, if any.
    pub(super) resume: Option<PathBuf>,
    /// The run's environment steps at that checkpoint.
    pub(super) start_step: u64,
    /// Cancelled when this worker is asked to stop.
    pub(super) shutdown: CancellationToken,
}

/// One of a job's processes, as the worker starts it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Role<'r> {
    /// The host's replay shard, on `port` (0: a free one).
    Replay { port: u16 },
    /// The learner, sampling `replay` (empty: the shards the coordinator
    /// names), on `port`.
    Learner { replay: &'r str, port: u16 },
    /// Actor `i` of this host: the job's actor `first + i` of `total`,
    /// restarted `generation` times, following `learner`.
    Actor {
        i: u32,
        first: u32,
        total: u32,
        generation: u32,
        learner: &'r str,
    },
}

impl JobCtx<'_> {
    pub(super) fn ready(&self, name: &str) -> PathBuf {
        self.job.dir.join(format!("{name}.addr"))
    }

    pub(super) fn log(&self, name: &str) -> PathBuf {
        self.job.dir.join(format!("{name}.log"))
    }

    fn file(&self, name: &str) -> String {
        self.job.dir.join(name).display().to_string()
    }

    fn host(&self) -> HostJob {
        HostJob {
            job_dir: self.job.dir.display().to_string(),
            prefix: self.cfg.prefix.clone(),
            service: self.service.clone(),
        }
    }

    /// The address a role binds: this host's network when other hosts
    /// must reach it, else loopback.
    pub(super) fn listen(&self, port: u16) -> String {
        let host = if self.cfg.advertise.is_empty() {
            "127.0.0.1"
        } else {
            "0.0.0.0"
        };
        format!("{host}:{port}")
    }

    /// The checkpoint the job's processes go on from, if any.
    fn resume_file(&self) -> Option<String> {
        self.resume.as_ref().map(|p| p.display().to_string())
    }

    /// The command line of `role`: every flag a role of this job gets.
    pub(super) fn argv(&self, role: Role<'_>) -> Vec<String> {
        let metrics = self.metrics(role);
        let token = self.token.clone();
        let role = match role {
            Role::Replay { port } => roles::Role::Replay(ReplayArgs {
                host: self.host(),
                listen: self.listen(port),
                ready_file: Some(self.file("replay.addr")),
                max_lead: None,
                resume: self.resume_file(),
                token,
                metrics,
            }),
            Role::Learner { replay, port } => roles::Role::Learner(LearnerArgs {
                job_dir: self.job.dir.display().to_string(),
                job: self.id.clone(),
                run: self.run,
                server: self.cfg.server.clone(),
                replay: replay.to_string(),
                discover: replay.is_empty(),
                shard_timeout: None,
                listen: self.listen(port),
                ready_file: Some(self.file("learner.addr")),
                publish_every: None,
                resume: self.resume_file(),
                token,
                tls: ClientTls {
                    tls_ca: self.cfg.tls_ca.clone(),
                },
                metrics,
            }),
            Role::Actor {
                i,
                first,
                total,
                generation,
                learner,
            } => {
                let host = self.host();
                roles::Role::Actor(ActorArgs {
                    job_dir: Some(host.job_dir),
                    prefix: host.prefix,
                    service: Some(host.service),
                    learner: Some(learner.to_string()),
                    index: first + i,
                    actors: total,
                    generation,
                    start_step: self.start_step,
                    latency_log: Some(self.file(&format!("actor-{i}.latency"))),
                    token,
                    metrics,
                    ..ActorArgs::default()
                })
            }
        };
        Invocation::new(role, self.cfg.log_format).to_args()
    }

    /// `--metrics-file` in the job's folder and the labels of `role`'s
    /// series, when this worker serves metrics.
    fn metrics(&self, role: Role<'_>) -> MetricsArgs {
        if !self.cfg.metrics {
            return MetricsArgs::default();
        }
        let (name, extra) = match role {
            Role::Replay { .. } => ("replay".to_string(), None),
            Role::Learner { .. } => ("learner".to_string(), None),
            Role::Actor { i, first, .. } => (format!("actor-{i}"), Some(first + i)),
        };
        let kind = name.split('-').next().unwrap_or_default().to_string();
        let mut labels = self.cfg.metrics_labels.clone();
        labels.push(format!("job_id={}", self.id));
        labels.push(format!("role={kind}"));
        if !self.cfg.host.is_empty() {
            labels.push(format!("worker={}", self.cfg.host));
        }
        if let Some(index) = extra {
            labels.push(format!("actor={index}"));
        }
        MetricsArgs {
            metrics_listen: None,
            metrics_file: Some(self.file(&format!("{name}.prom"))),
            metrics_label: labels,
        }
    }

    /// Counts a start of `role` that follows an earlier one of this job.
    fn restarted(&self, role: &str) {
        super::counters()
            .restarts
            .get_or_create(&mqmt_proto::metrics::labels(&[
                ("job_id", &self.id),
                ("role", role),
            ]))
            .inc();
    }

    /// Starts the replay shard on `port`; returns it and its address.
    pub(super) async fn shard(&self, port: u16, log: &Path) -> Result<(Proc, String), Failure> {
        // Its address file is there when it ran before in this job.
        if std::fs::remove_file(self.ready("replay")).is_ok() {
            self.restarted("replay");
        }
        let a = self.argv(Role::Replay { port });
        let mut p = Proc::spawn("replay shard", &a, log).map_err(|source| Failure::Spawn {
            what: "starting the replay shard".into(),
            source,
        })?;
        match p
            .announced(&self.ready("replay"), Duration::from_secs(30))
            .await
        {
            Ok(addr) => Ok((p, addr)),
            Err(reason) => {
                p.stop().await;
                Err(reason)
            }
        }
    }

    /// Starts the learner, sampling `replay` or (empty) the shards the
    /// coordinator names; returns it and its address.
    pub(super) async fn learner(
        &self,
        replay: &str,
        log: &Path,
        port: Option<u16>,
    ) -> Result<(Proc, String), Failure> {
        if std::fs::remove_file(self.ready("learner")).is_ok() {
            self.restarted("learner");
        }
        let a = self.argv(Role::Learner {
            replay,
            port: port.unwrap_or(self.cfg.learner_port),
        });
        let mut p = Proc::spawn("learner", &a, log).map_err(|source| Failure::Spawn {
            what: "starting the learner".into(),
            source,
        })?;
        match p
            .announced(&self.ready("learner"), Duration::from_secs(60))
            .await
        {
            Ok(addr) => Ok((p, addr)),
            Err(reason) => {
                p.stop().await;
                Err(reason)
            }
        }
    }

    /// Starts actor `i` of this host (global index `first + i` of `total`).
    pub(super) fn actor(
        &self,
        i: u32,
        first: u32,
        total: u32,
        generation: u32,
        learner: &str,
    ) -> std::io::Result<Actor> {
        let a = self.argv(Role::Actor {
            i,
            first,
            total,
            generation,
            learner,
        });
        let log = match generation {
            0 => self.log(&format!("actor-{i}")),
            g => {
                self.restarted("actor");
                self.job.dir.join(format!("actor-{i}.{g}.log"))
            }
        };
        let name = format!("actor {i}");
        match &self.cfg.external_actors {
            Some(dir) => Ok(Actor::Slot {
                slot: Slot::publish(Path::new(dir), i, &log, &a)?,
                name,
            }),
            None => Ok(Actor::Child(Proc::spawn(&name, &a, &log)?)),
        }
    }

    /// Starts this host's actors.
    pub(super) fn actors(
        &self,
        first: u32,
        total: u32,
        learner: &str,
    ) -> Result<Vec<Actor>, Failure> {
        (0..self.actors)
            .map(|i| {
                self.actor(i, first, total, 0, learner)
                    .map_err(|source| Failure::Spawn {
                        what: format!("starting actor {i}"),
                        source,
                    })
            })
            .collect()
    }
}

/// Restarts the actors that crashed; `Err` once one crashed too often.
pub(super) fn supervise_actors(
    ctx: &JobCtx<'_>,
    procs: &mut [Actor],
    restarts: &mut [u32],
    (first, total): (u32, u32),
    learner: &str,
    notices: &mut Vec<String>,
) -> Result<(), Failure> {
    for (i, p) in procs.iter_mut().enumerate() {
        let Some((success, status)) = p.exited() else {
            continue;
        };
        if success {
            // Its weights stream ended: training is over.
            continue;
        }
        restarts[i] += 1;
        if restarts[i] > ctx.cfg.max_restarts {
            return Err(Failure::CrashedTooOften {
                role: p.name().to_string(),
                times: restarts[i],
                status: status.to_string(),
                tail: p.tail(),
            });
        }
        let line = format!(
            "{} exited with {status}; restarting ({}/{})",
            p.name(),
            restarts[i],
            ctx.cfg.max_restarts
        );
        tracing::info!("job {}: {line}", ctx.id);
        notices.push(line);
        *p = ctx
            .actor(i as u32, first, total, restarts[i], learner)
            .map_err(|source| Failure::Spawn {
                what: format!("restarting {}", p.name()),
                source,
            })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use mqmt_proto::v1::WorkerRole;

    fn config(advertise: &str, tls_ca: Option<&str>, log: Option<&str>) -> Config {
        Config {
            server: "http://coordinator:50051".into(),
            tls_ca: tls_ca.map(String::from),
            token_file: None,
            role: WorkerRole::All,
            advertise: advertise.into(),
            shard_port: 0,
            learner_port: 7001,
            work: PathBuf::from("/w"),
            host: "h".into(),
            actors: 2,
            prefix: "mqmt_".into(),
            external_actors: None,
            max_restarts: 3,
            metrics: true,
            metrics_labels: vec!["cluster=c1".into()],
            log_format: log.map(|_| job::roles::LogFormat::Json),
        }
    }

    fn ctx<'a>(cfg: &'a Config, resume: Option<&str>) -> JobCtx<'a> {
        JobCtx {
            cfg,
            id: "j-1".into(),
            run: 7,
            job: JobDir::open("/w/j-1"),
            spec: JobSpec::default(),
            service: "mqmt/j-1/1".into(),
            actors: 2,
            token: TokenArgs {
                token_file: Some("/t".into()),
            },
            resume: resume.map(PathBuf::from),
            start_step: 500,
            shutdown: CancellationToken::new(),
        }
    }

    /// The value after `flag` in `argv`.
    fn value<'a>(argv: &'a [String], flag: &str) -> Option<&'a str> {
        argv.iter()
            .position(|a| a == flag)
            .map(|i| argv[i + 1].as_str())
    }

    #[test]
    fn a_learner_with_no_shard_named_discovers_them_and_gets_the_coordinators_ca() {
        let cfg = config("", Some("/ca.pem"), None);
        let a = ctx(&cfg, None).argv(Role::Learner {
            replay: "",
            port: 9,
        });
        assert_eq!(a[0], "learner");
        assert!(a.contains(&"--discover".to_string()) && value(&a, "--replay").is_none());
        assert_eq!(value(&a, "--tls-ca"), Some("/ca.pem"));
        assert_eq!(value(&a, "--run"), Some("7"));
        assert_eq!(value(&a, "--listen"), Some("127.0.0.1:9"));
        assert_eq!(value(&a, "--resume"), None);
        let named = ctx(&cfg, None).argv(Role::Learner {
            replay: "127.0.0.1:5",
            port: 9,
        });
        assert_eq!(value(&named, "--replay"), Some("127.0.0.1:5"));
        assert!(!named.contains(&"--discover".to_string()));
    }

    #[test]
    fn every_role_gets_the_token_the_log_format_and_the_checkpoint_to_go_on_from() {
        let cfg = config("host-a", None, Some("json"));
        let c = ctx(&cfg, Some("/w/j-1/resume.safetensors"));
        let roles = [
            Role::Replay { port: 4 },
            Role::Learner {
                replay: "",
                port: 5,
            },
            Role::Actor {
                i: 1,
                first: 2,
                total: 6,
                generation: 3,
                learner: "l:1",
            },
        ];
        for role in roles {
            let a = c.argv(role);
            assert_eq!(value(&a, "--token-file"), Some("/t"), "{a:?}");
            assert_eq!(value(&a, "--log-format"), Some("json"), "{a:?}");
            let resumes = !matches!(role, Role::Actor { .. });
            assert_eq!(
                value(&a, "--resume").is_some(),
                resumes,
                "only the shard and the learner read the checkpoint: {a:?}"
            );
        }
        // Other hosts reach this one: every interface.
        assert_eq!(
            value(&c.argv(Role::Replay { port: 4 }), "--listen"),
            Some("0.0.0.0:4")
        );
        let actor = c.argv(roles[2]);
        assert_eq!(value(&actor, "--index"), Some("3"));
        assert_eq!(value(&actor, "--actors"), Some("6"));
        assert_eq!(value(&actor, "--generation"), Some("3"));
        assert_eq!(value(&actor, "--start-step"), Some("500"));
        assert_eq!(
            value(&actor, "--latency-log"),
            Some("/w/j-1/actor-1.latency")
        );
        assert_eq!(value(&actor, "--service"), Some("mqmt/j-1/1"));
        // Each role writes its Prometheus series into the job's folder,
        // labelled with the job, its role and (an actor) its index.
        assert_eq!(value(&actor, "--metrics-file"), Some("/w/j-1/actor-1.prom"));
        let labels: Vec<&str> = actor
            .windows(2)
            .filter(|w| w[0] == "--metrics-label")
            .map(|w| w[1].as_str())
            .collect();
        assert_eq!(
            labels,
            [
                "cluster=c1",
                "job_id=j-1",
                "role=actor",
                "worker=h",
                "actor=3"
            ]
        );
        assert_eq!(
            value(&c.argv(roles[1]), "--metrics-file"),
            Some("/w/j-1/learner.prom")
        );
    }
}
