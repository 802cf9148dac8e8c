//! One rollout host's part of a job: its replay shard and actors, fed by
//! the learner another host runs.

use super::*;
use mqmt_proto::v1::EndpointsResponse;

/// One rollout host: a replay shard and its actors, fed by the job's
/// learner wherever it runs. A shard that dies is started again on the
/// same port (the learner reconnects, the actors' publishers find the new
/// subscriber); the host leaves the job when the coordinator says it is
/// over. It never decides the job's outcome.
pub(super) async fn run_rollout(
    ctx: &JobCtx<'_>,
    client: &mut CoordinatorClient<Authed>,
    worker: &str,
    host_index: u32,
) -> Outcome {
    let source = format!("rollout {host_index} ({})", ctx.cfg.host);
    let hosts = ctx.spec.rollout_hosts.max(1);
    let span = (host_index * ctx.actors, hosts * ctx.actors);
    let (replay, replay_addr) = match ctx.shard(ctx.cfg.shard_port, &ctx.log("replay")).await {
        Ok(r) => r,
        Err(reason) => {
            notice(
                client,
                &ctx.id,
                &source,
                format!("{reason}; leaving the job"),
            )
            .await;
            return Outcome::Left;
        }
    };
    let port: u16 = replay_addr
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or(0);
    let mut host = Host {
        ctx,
        worker,
        source,
        port,
        replay,
        replay_now: replay_addr,
        lives: 0,
    };
    host.serve(client, span).await;
    if let Some(stats) = shard_stats(&host.replay_now, &ctx.token).await {
        host.note(client, stats).await;
    }
    // Asked to stop, a shard whose streams have ended leaves at once, its
    // final counts written.
    host.replay.terminate(Duration::from_secs(3)).await;
    super::whole::clean_shm(ctx);
    // Free this host for the job's next run or another job.
    let _ = announce(client, ctx, worker, "leave", &host.replay_now).await;
    Outcome::Left
}

/// A rollout host's part of a running job.
struct Host<'a> {
    ctx: &'a JobCtx<'a>,
    worker: &'a str,
    /// Who the job's events say speaks (`rollout I (HOST)`).
    source: String,
    /// The shard's port, kept across restarts.
    port: u16,
    replay: Proc,
    /// The shard's address now.
    replay_now: String,
    /// Restarts of the shard so far.
    lives: u32,
}

impl Host<'_> {
    /// Tells the job's events `line`.
    async fn note(&self, client: &mut CoordinatorClient<Authed>, line: String) {
        notice(client, &self.ctx.id, &self.source, line).await;
    }

    /// Where the job's learner and shards are, and whether it is over.
    async fn endpoints(
        &self,
        client: &CoordinatorClient<Authed>,
    ) -> Result<EndpointsResponse, tonic::Status> {
        let mut client = client.clone();
        let req = EndpointsRequest {
            job_id: self.ctx.id.clone(),
            worker_id: self.worker.to_string(),
            run: self.ctx.run,
        };
        client.endpoints(req).await.map(|r| r.into_inner())
    }

    /// The learner's address once it is announced (it may still be
    /// starting); `None` when the job is over or this worker stops.
    async fn learner(&self, client: &CoordinatorClient<Authed>) -> Option<String> {
        loop {
            match self.endpoints(client).await {
                Ok(e) if e.finished => return None,
                Ok(e) if !e.learner.is_empty() => return Some(e.learner),
                _ => {}
            }
            if self.ctx.shutdown.is_cancelled() {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    /// Announces the shard, starts the actors once the learner is there,
    /// and tends both until the job is over, this worker stops, or one
    /// fails for good.
    async fn serve(&mut self, client: &mut CoordinatorClient<Authed>, span: (u32, u32)) {
        let ctx = self.ctx;
        if let Err(reason) = announce(client, ctx, self.worker, "shard", &self.replay_now).await {
            self.note(client, reason.to_string()).await;
            return;
        }
        let Some(learner) = self.learner(client).await else {
            return;
        };
        let mut procs = match ctx.actors(span.0, span.1, &learner) {
            Ok(p) => p,
            Err(reason) => {
                self.note(client, reason.to_string()).await;
                return;
            }
        };
        let mut restarts = vec![0u32; procs.len()];
        let mut asked = std::time::Instant::now();
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if ctx.shutdown.is_cancelled() || !self.shard_alive(client).await {
                break;
            }
            let mut notices = Vec::new();
            let supervised =
                supervise_actors(ctx, &mut procs, &mut restarts, span, &learner, &mut notices);
            for n in notices {
                self.note(client, n).await;
            }
            if let Err(reason) = supervised {
                self.note(client, format!("{reason}; leaving the job"))
                    .await;
                break;
            }
            if asked.elapsed() > Duration::from_secs(1) {
                asked = std::time::Instant::now();
                if self.endpoints(client).await.is_ok_and(|e| e.finished) {
                    break;
                }
            }
        }
        stop_all(&mut procs).await;
    }

    /// Whether the shard runs, restarting it on its port (and announcing
    /// it again) when it died; `false` once it died too often or cannot
    /// be started.
    async fn shard_alive(&mut self, client: &mut CoordinatorClient<Authed>) -> bool {
        if self.replay.alive() {
            return true;
        }
        let ctx = self.ctx;
        self.lives += 1;
        let line = format!("its replay shard died ({})", self.replay.tail());
        if self.lives > ctx.cfg.max_restarts {
            self.note(client, format!("{line}; leaving the job")).await;
            return false;
        }
        self.note(
            client,
            format!(
                "{line}; restarting it on port {} ({}/{})",
                self.port, self.lives, ctx.cfg.max_restarts
            ),
        )
        .await;
        let log = ctx.job.dir.join(format!("replay.{}.log", self.lives));
        match ctx.shard(self.port, &log).await {
            Ok((p, addr)) => {
                self.replay = p;
                self.replay_now = addr.clone();
                if let Err(reason) = announce(client, ctx, self.worker, "shard", &addr).await {
                    self.note(client, reason.to_string()).await;
                    return false;
                }
                true
            }
            Err(reason) => {
                self.note(client, reason.to_string()).await;
                false
            }
        }
    }
}

/// What a shard took in, for the job's events.
async fn shard_stats(addr: &str, token: &TokenArgs) -> Option<String> {
    let token = token.token().ok()?;
    let channel = transport::authed(transport::channel(addr).ok()?, token.as_deref()).ok()?;
    let mut client = mqmt_proto::v1::replay_client::ReplayClient::new(channel);
    let s = tokio::time::timeout(
        Duration::from_secs(2),
        client.stats(mqmt_proto::v1::ReplayStatsRequest {}),
    )
    .await
    .ok()?
    .ok()?
    .into_inner();
    Some(format!(
        "its replay shard took in {} transitions ({} stored, {} batches sampled, {} lost)",
        s.inserted, s.stored, s.sampled_batches, s.lost
    ))
}
