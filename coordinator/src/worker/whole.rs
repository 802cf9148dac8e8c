//! A job on one host (a shard, a learner and actors, all children of this
//! worker), and the learner of a job whose rollouts run on other hosts.
//!
//! `run_whole` (about 85 lines) is the one loop that tends a whole job's
//! processes, restarting each as its own rule says; its branches share
//! the job's processes and restart counts.

use super::*;

/// The processes of a whole job on one host.
struct Whole {
    replay: Proc,
    learner: Proc,
    learner_addr: String,
    actors: Vec<Actor>,
}

impl Whole {
    /// Starts the shard, the learner, then the actors; `life` numbers the
    /// logs of a restart.
    async fn start(ctx: &JobCtx<'_>, life: u32, restarts: &[u32]) -> Result<Whole, Failure> {
        let log = |name: &str| match life {
            0 => ctx.log(name),
            l => ctx.job.dir.join(format!("{name}.r{l}.log")),
        };
        let (mut replay, replay_addr) = ctx.shard(0, &log("replay")).await?;
        let (mut learner, learner_addr) =
            match ctx.learner(&replay_addr, &log("learner"), None).await {
                Ok(l) => l,
                Err(reason) => {
                    replay.stop().await;
                    return Err(reason);
                }
            };
        let mut actors = Vec::new();
        for i in 0..ctx.actors {
            match ctx.actor(i, 0, ctx.actors, restarts[i as usize], &learner_addr) {
                Ok(a) => actors.push(a),
                Err(source) => {
                    stop_all(&mut actors).await;
                    learner.stop().await;
                    replay.stop().await;
                    return Err(Failure::Spawn {
                        what: format!("starting actor {i}"),
                        source,
                    });
                }
            }
        }
        Ok(Whole {
            replay,
            learner,
            learner_addr,
            actors,
        })
    }

    async fn stop(&mut self, ctx: &JobCtx<'_>) {
        stop_all(&mut self.actors).await;
        self.learner.stop().await;
        self.replay.stop().await;
        clean_shm(ctx);
    }
}

/// Removes what this host's killed processes left in shared memory.
pub(super) fn clean_shm(ctx: &JobCtx<'_>) {
    match replay::shm::cleanup_dead(&ctx.cfg.prefix) {
        Ok(0) => {}
        Ok(n) => tracing::info!(
            "job {}: removed the shared memory of {n} dead processes",
            ctx.id
        ),
        Err(e) => tracing::info!("job {}: cleaning up shared memory: {e}", ctx.id),
    }
}

/// The whole job on this host: shard, learner and actors. An actor that
/// dies is started again; a learner or shard that dies takes the others
/// with it, and all start again from the newest checkpoint.
pub(super) async fn run_whole(
    ctx: &mut JobCtx<'_>,
    client: &mut CoordinatorClient<Authed>,
) -> Outcome {
    let span = (0, ctx.actors);
    let mut restarts = vec![0u32; ctx.actors as usize];
    // Deaths of the learner and of the shard.
    let (mut learner_deaths, mut shard_deaths, mut life) = (0u32, 0u32, 0u32);
    let mut starts_failed = 0u32;
    let mut whole = match Whole::start(ctx, 0, &restarts).await {
        Ok(w) => w,
        Err(reason) => return Outcome::Failed(reason),
    };
    let outcome = loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let died = match learner_turn(&mut whole.learner, &ctx.shutdown).await {
            Some(Outcome::Crashed(reason)) => {
                learner_deaths += 1;
                Some((reason, learner_deaths))
            }
            Some(o) => break o,
            None if !whole.replay.alive() => {
                shard_deaths += 1;
                Some((whole.replay.ended("died".into()), shard_deaths))
            }
            None => None,
        };
        if let Some((mut reason, mut deaths)) = died {
            if ended_at_coordinator(client, &ctx.id).await {
                // The coordinator ended it (it could not keep a checkpoint).
                break Outcome::Cancelled;
            }
            let max = ctx.cfg.max_restarts;
            whole.stop(ctx).await;
            // Start again from the newest checkpoint; a start that fails
            // (a process killed before it listened) counts as a death.
            let started = loop {
                if deaths > max {
                    break Err(Failure::DiedTooOften {
                        last: Box::new(reason),
                        deaths,
                    });
                }
                life += 1;
                going_on(ctx, client, &reason, (deaths, max), life).await;
                match Whole::start(ctx, life, &restarts).await {
                    Ok(w) => break Ok(w),
                    Err(why) => {
                        starts_failed += 1;
                        (reason, deaths) = (why, starts_failed);
                    }
                }
            };
            match started {
                Ok(w) => whole = w,
                Err(reason) => return Outcome::Failed(reason),
            }
            continue;
        }
        let mut notices = Vec::new();
        let supervised = supervise_actors(
            ctx,
            &mut whole.actors,
            &mut restarts,
            span,
            &whole.learner_addr,
            &mut notices,
        );
        for n in notices {
            notice(client, &ctx.id, "worker", n).await;
        }
        if let Err(reason) = supervised {
            break Outcome::Failed(reason);
        }
        if ended_at_coordinator(client, &ctx.id).await {
            break Outcome::Cancelled;
        }
    };
    if matches!(outcome, Outcome::Succeeded) {
        // The learner is gone, and with it the shard's last stream: asked
        // to stop, the shard leaves at once, its final counts written.
        whole.replay.terminate(Duration::from_secs(3)).await;
    }
    whole.stop(ctx).await;
    outcome
}

/// Only the learner: the job's rollout hosts run its shards and actors. A
/// learner that dies is started again on the same port (the actors'
/// weight streams reconnect to it) from its newest checkpoint; it tells
/// the shards, which outlive it, how many of their batches it had used.
pub(super) async fn run_learner(
    ctx: &mut JobCtx<'_>,
    client: &mut CoordinatorClient<Authed>,
    worker: &str,
) -> Outcome {
    let (mut learner, addr) = match ctx.learner("", &ctx.log("learner"), None).await {
        Ok(l) => l,
        Err(reason) => return Outcome::Failed(reason),
    };
    if let Err(reason) = announce(client, ctx, worker, "learner", &addr).await {
        learner.stop().await;
        return Outcome::Failed(reason);
    }
    let port = addr.rsplit(':').next().and_then(|p| p.parse().ok());
    let (mut deaths, max) = (0u32, ctx.cfg.max_restarts);
    let outcome = loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        match learner_turn(&mut learner, &ctx.shutdown).await {
            Some(Outcome::Crashed(_)) if ended_at_coordinator(client, &ctx.id).await => {
                break Outcome::Cancelled;
            }
            Some(Outcome::Crashed(mut reason)) => {
                // Started again until it stays up, or has died too often.
                loop {
                    deaths += 1;
                    if deaths > max {
                        break;
                    }
                    going_on(ctx, client, &reason, (deaths, max), deaths).await;
                    let log = ctx.job.dir.join(format!("learner.r{deaths}.log"));
                    match ctx.learner("", &log, port).await {
                        Ok((l, _)) => {
                            learner = l;
                            break;
                        }
                        Err(why) => reason = why,
                    }
                }
                if deaths > max {
                    break Outcome::Failed(Failure::DiedTooOften {
                        last: Box::new(reason),
                        deaths,
                    });
                }
            }
            Some(o) => break o,
            None => {}
        }
        if ended_at_coordinator(client, &ctx.id).await {
            break Outcome::Cancelled;
        }
    };
    learner.stop().await;
    outcome
}
