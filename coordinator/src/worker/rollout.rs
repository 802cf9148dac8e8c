//! One rollout host's part of a job: its replay shard and actors, fed by
//! the learner another host runs.

use super::*;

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
    let mut lives = 0u32;
    let (mut replay, replay_addr) = match ctx.shard(ctx.cfg.shard_port, &ctx.log("replay")).await {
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
    let endpoints = |client: &mut CoordinatorClient<Authed>| {
        let mut client = client.clone();
        let req = EndpointsRequest {
            job_id: ctx.id.clone(),
            worker_id: worker.to_string(),
            run: ctx.run,
        };
        async move { client.endpoints(req).await.map(|r| r.into_inner()) }
    };
    let mut replay_now = replay_addr.clone();
    'job: {
        if let Err(reason) = announce(client, ctx, worker, "shard", &replay_addr).await {
            notice(client, &ctx.id, &source, reason.to_string()).await;
            break 'job;
        }
        // The learner may still be starting.
        let learner = loop {
            match endpoints(client).await {
                Ok(e) if e.finished => break 'job,
                Ok(e) if !e.learner.is_empty() => break e.learner,
                _ => {}
            }
            if ctx.shutdown.is_cancelled() {
                break 'job;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        let mut procs = match ctx.actors(span.0, span.1, &learner) {
            Ok(p) => p,
            Err(reason) => {
                notice(client, &ctx.id, &source, reason.to_string()).await;
                break 'job;
            }
        };
        let mut restarts = vec![0u32; procs.len()];
        let mut asked = std::time::Instant::now();
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if ctx.shutdown.is_cancelled() {
                break;
            }
            if !replay.alive() {
                lives += 1;
                let line = format!("its replay shard died ({})", replay.tail());
                if lives > ctx.cfg.max_restarts {
                    notice(client, &ctx.id, &source, format!("{line}; leaving the job")).await;
                    break;
                }
                notice(
                    client,
                    &ctx.id,
                    &source,
                    format!(
                        "{line}; restarting it on port {port} ({lives}/{})",
                        ctx.cfg.max_restarts
                    ),
                )
                .await;
                let log = ctx.job.dir.join(format!("replay.{lives}.log"));
                match ctx.shard(port, &log).await {
                    Ok((p, addr)) => {
                        replay = p;
                        replay_now = addr.clone();
                        if let Err(reason) = announce(client, ctx, worker, "shard", &addr).await {
                            notice(client, &ctx.id, &source, reason.to_string()).await;
                            break;
                        }
                    }
                    Err(reason) => {
                        notice(client, &ctx.id, &source, reason.to_string()).await;
                        break;
                    }
                }
            }
            let mut notices = Vec::new();
            let supervised =
                supervise_actors(ctx, &mut procs, &mut restarts, span, &learner, &mut notices);
            for n in notices {
                notice(client, &ctx.id, &source, n).await;
            }
            if let Err(reason) = supervised {
                notice(
                    client,
                    &ctx.id,
                    &source,
                    format!("{reason}; leaving the job"),
                )
                .await;
                break;
            }
            if asked.elapsed() > Duration::from_secs(1) {
                asked = std::time::Instant::now();
                if endpoints(client).await.is_ok_and(|e| e.finished) {
                    break;
                }
            }
        }
        stop_all(&mut procs).await;
    }
    if let Some(stats) = shard_stats(&replay_now, &ctx.token).await {
        notice(client, &ctx.id, &source, stats).await;
    }
    // Asked to stop, a shard whose streams have ended leaves at once, its
    // final counts written.
    replay.terminate(Duration::from_secs(3)).await;
    super::whole::clean_shm(ctx);
    // Free this host for the job's next run or another job.
    let _ = announce(client, ctx, worker, "leave", &replay_now).await;
    Outcome::Left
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
