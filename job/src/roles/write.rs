//! Writing a role's command line: every flag that is not its default, as
//! the role's parser reads it back.

use mqmt_proto::flags::{ClientTls, MetricsArgs, TokenArgs};

use super::{ActorArgs, HostJob, LearnerArgs, ReplayArgs, WorkerArgs};

/// A command line being written.
#[derive(Default)]
pub(super) struct Args(pub(super) Vec<String>);

impl Args {
    pub(super) fn word(&mut self, w: &str) {
        self.0.push(w.to_string());
    }

    pub(super) fn value(&mut self, flag: &str, v: impl ToString) {
        self.0.extend([flag.to_string(), v.to_string()]);
    }

    pub(super) fn some(&mut self, flag: &str, v: Option<impl ToString>) {
        if let Some(v) = v {
            self.value(flag, v);
        }
    }

    pub(super) fn flag(&mut self, flag: &str, on: bool) {
        if on {
            self.word(flag);
        }
    }

    pub(super) fn token(&mut self, t: &TokenArgs) {
        self.some("--token-file", t.token_file.as_ref());
    }

    pub(super) fn tls(&mut self, t: &ClientTls) {
        self.some("--tls-ca", t.tls_ca.as_ref());
    }

    pub(super) fn metrics(&mut self, m: &MetricsArgs) {
        self.some("--metrics-listen", m.metrics_listen.as_ref());
        self.some("--metrics-file", m.metrics_file.as_ref());
        for l in &m.metrics_label {
            self.value("--metrics-label", l);
        }
    }
}

impl ReplayArgs {
    pub(super) fn push(&self, a: &mut Args) {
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
    pub(super) fn push(&self, a: &mut Args) {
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
    pub(super) fn push(&self, a: &mut Args) {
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
    pub(super) fn push(&self, a: &mut Args) {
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

impl HostJob {
    pub(super) fn push(&self, a: &mut Args) {
        a.value("--job-dir", &self.job_dir);
        a.value("--prefix", &self.prefix);
        a.value("--service", &self.service);
    }
}
