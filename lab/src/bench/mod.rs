//! `mqmt bench`: every hot path measured on this machine, in one run, so
//! that ratios between them mean something (times here are noisy).
//!
//! - environment steps with observations, batched (E = 256, one thread);
//! - one actor's ε-greedy acting with the default network (one thread);
//! - the same transitions from an actor process into a real replay shard
//!   process (`mqmt replay`) over iceoryx2 and over gRPC on loopback;
//! - the learner's update on the default config, its GFLOP/s from the
//!   layer shapes, and an sgemm of the first layer's shape;
//! - a short `mqmt train` with 2 actors: its environment steps per second
//!   and the median weight broadcast latency (learner → actor applied).
//!
//! [`run`] (about 80 lines) is the list of measurements, each a line or
//! two; the figures are named where they are made.

mod inproc;
mod procs;

use std::path::Path;

use anyhow::Result;
use job::{Setup, TrainConfig, layout};

pub use procs::{PublishArgs, TrainRun, publish, train_rates, transport_rates};

/// The measurements `--only` names.
pub const PARTS: [&str; 6] = ["env", "actor", "transport", "learner", "train", "scaling"];

/// What a bench run measures.
#[derive(Clone, Debug, Default)]
pub struct Plan {
    /// Smaller runs: under a minute in all.
    pub quick: bool,
    /// Only these of [`PARTS`] (none: all but `scaling`).
    pub only: Vec<String>,
}

impl Plan {
    /// Whether `part` is measured.
    fn runs(&self, part: &str) -> bool {
        (self.only.is_empty() && part != "scaling") || self.only.iter().any(|p| p == part)
    }

    /// Whether figure `key` comes from a measurement this plan makes.
    fn measures(&self, key: &str) -> bool {
        let part = match key {
            "env_steps_per_sec" => "env",
            "actor_steps_per_sec" => "actor",
            "ipc_transitions_per_sec" | "grpc_transitions_per_sec" => "transport",
            "learner_updates_per_sec" | "learner_gflops" | "sgemm_gflops" => "learner",
            _ => "train",
        };
        self.runs(part)
    }
}

/// A bench run's figures.
pub struct Figures {
    /// Each figure by its name, in order (with `--only`, those measured).
    pub figures: Vec<(&'static str, f64)>,
    /// The ratios between them, in words (a full run only).
    pub summary: Option<String>,
}

/// What every measurement needs: the home world and the default settings.
fn home() -> Result<(Setup, TrainConfig)> {
    let cfg = TrainConfig::default();
    let (map, arena, tasks) = crate::home::training_world();
    let props = layout(&map, &arena, &tasks);
    let setup = Setup::new(arena, tasks, map, &props, &cfg)?;
    Ok((setup, cfg))
}

/// Env steps/s and updates/s once learning began, for 1, 2 and 4 actors
/// at three replay ratios (a markdown table): with fewer updates than
/// steps the actors' steps add up until the cores run out.
pub fn scaling(dir: &Path, steps: u64, say: &dyn Fn(&str)) -> Result<String> {
    let mut table = String::from(
        "| replay ratio | actors | env steps/s once learning began | updates/s | weight broadcast ms (median) |\n| --- | --- | --- | --- | --- |\n",
    );
    for ratio in [1.0, 0.25, 0.01] {
        for actors in [1, 2, 4] {
            say(&format!("{actors} actors at replay ratio {ratio}"));
            let r = train_rates(dir, steps, actors, ratio)?;
            table.push_str(&format!(
                "| {ratio} | {actors} | {:.0} | {:.1} | {:.2} |\n",
                r.paced_env_steps_per_sec, r.updates_per_sec, r.broadcast_ms
            ));
        }
    }
    Ok(table)
}

/// Measures what `plan` says in the scratch folder `dir`, saying what it
/// starts on through `say`.
pub fn run(plan: &Plan, dir: &Path, say: &dyn Fn(&str)) -> Result<Figures> {
    let q = plan.quick;
    let (setup, cfg) = home()?;
    let nan = f64::NAN;
    let env = if plan.runs("env") {
        say("environments");
        inproc::env_rate(&setup, if q { 5_000_000 } else { 50_000_000 })
    } else {
        nan
    };
    // One environment (the default), and 8 stepped together: one forward
    // pass a step for all of them (not a figure of its own).
    let (actor, actor8) = if plan.runs("actor") {
        say("acting");
        let acts = if q { 2_000 } else { 10_000 };
        let eight = TrainConfig {
            envs: 8,
            ..cfg.clone()
        };
        (
            inproc::actor_rate(&setup, &cfg, acts)?,
            inproc::actor_rate(&setup, &eight, acts / 8)?,
        )
    } else {
        (nan, nan)
    };
    let [ipc, grpc] = if plan.runs("transport") {
        say("transport (iceoryx2, then gRPC)");
        let (ipc, grpc) = if q {
            (4_000_000, 1_000_000)
        } else {
            (20_000_000, 4_000_000)
        };
        transport_rates(dir, ipc, grpc)?
    } else {
        [nan; 2]
    };
    let [updates, gflops, sgemm] = if plan.runs("learner") {
        say("learner");
        inproc::learner_rates(&setup, &cfg, if q { 20 } else { 200 })?
    } else {
        [nan; 3]
    };
    let train = if plan.runs("train") {
        say("a short train run with 2 actors");
        Some(train_rates(
            dir,
            if q { 2_000 } else { 6_000 },
            2,
            cfg.replay_ratio,
        )?)
    } else {
        None
    };
    let (train_env, broadcast, paced) = train.as_ref().map_or((nan, nan, nan), |t| {
        (t.env_steps_per_sec, t.broadcast_ms, t.updates_per_sec)
    });
    let figures: Vec<(&'static str, f64)> = [
        ("env_steps_per_sec", env),
        ("actor_steps_per_sec", actor),
        ("ipc_transitions_per_sec", ipc),
        ("grpc_transitions_per_sec", grpc),
        ("learner_updates_per_sec", updates),
        ("learner_gflops", gflops),
        ("sgemm_gflops", sgemm),
        ("train_env_steps_per_sec", train_env),
        ("weight_broadcast_ms", broadcast),
    ]
    .into_iter()
    .filter(|(k, _)| plan.only.is_empty() || plan.measures(k))
    .collect();
    let summary = plan.only.is_empty().then(|| {
        format!(
            "learner at {:.0} % of sgemm; iceoryx2 {:.1}× gRPC; in the train run the learner made {paced:.1} updates/s once learning began, {:.0} % of its rate alone; an actor with 8 environments (one forward pass a step for all) made {actor8:.0} env steps/s, {:.1}× one",
            100.0 * gflops / sgemm,
            ipc / grpc,
            100.0 * paced / updates,
            actor8 / actor
        )
    });
    Ok(Figures { figures, summary })
}
