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

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ::actor::Acting;
use ::world::{EnvConfig, Envs, Steps};
use candle_core::{Device, Tensor};
use learner::{Inputs, Net, Setup, TrainConfig, layout};
use learner::{Learner, QNet, flops_per_update};
use mqmt_proto::v1::replay_client::ReplayClient;
use mqmt_proto::v1::{JobSpec, ReplayStatsRequest};
use replay::Ring;
use replay::Transition;
use replay::shm::{Backpressure, Channel, Sender};

use super::job::JobDir;
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// Smaller runs: under a minute in all.
    #[arg(long)]
    quick: bool,
    /// One JSON object with the figures, instead of the table.
    #[arg(long)]
    json: bool,
    /// Only these measurements (comma-separated: env, actor, transport,
    /// learner, train), and only their figures (what `cargo bench --bench
    /// service` repeats for its statistics); `scaling` (never by default)
    /// is its own table: train runs with 1, 2 and 4 actors at replay
    /// ratios 1, 0.25 and 0.01.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// (internal) Be the actor-side process of a transport measurement:
    /// `ipc` or `grpc`.
    #[arg(long, hide = true)]
    publish: Option<String>,
    #[arg(long, hide = true, default_value = "")]
    target: String,
    #[arg(long, hide = true, default_value_t = 0)]
    count: u64,
}

/// What every measurement needs: the home world and the default settings.
fn home() -> Result<(Setup, TrainConfig), CliError> {
    let cfg = TrainConfig::default();
    let map = ::world::GridMap::parse("home-21.map", super::train::HOME_MAP)
        .map_err(|e| CliError::Other(e.into()))?;
    let mut arena = ltl::Arena::new();
    let tasks = ltl::TaskSet::parse(
        &mut arena,
        "home-sequential-train.ltl",
        super::train::HOME_TASKS,
    )
    .map_err(|e| CliError::Other(e.into()))?;
    let props = layout(&map, &arena, &tasks);
    let setup = Setup::new(arena, tasks, map, &props, &cfg)?;
    Ok((setup, cfg))
}

/// Batched environment steps with observations per second.
fn env_rate(setup: &Setup, steps: usize) -> f64 {
    let e = 256;
    let mut envs = Envs::new(
        &setup.world,
        e,
        0,
        9,
        EnvConfig {
            slip: 0.1,
            ..EnvConfig::default()
        },
    );
    let mut x = 12345u64;
    let actions: Vec<Vec<u8>> = (0..64)
        .map(|_| {
            (0..e)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % 4) as u8
                })
                .collect()
        })
        .collect();
    let (mut out, mut obs) = (Steps::default(), Vec::new());
    let rounds = (steps / e).max(64);
    let start = Instant::now();
    for r in 0..rounds {
        envs.step(&setup.world, &actions[r % actions.len()], &mut out);
        envs.observe(&setup.world, &mut obs);
    }
    std::hint::black_box((&out.shaped, &obs));
    (rounds * e) as f64 / start.elapsed().as_secs_f64()
}

/// One actor's ε-greedy steps per second with the default network.
fn actor_rate(setup: &Setup, cfg: &TrainConfig, acts: usize) -> Result<f64, CliError> {
    let learner =
        Learner::new(setup.dims(), cfg.learner.clone(), 1).map_err(anyhow::Error::from)?;
    let mut acting = Acting::new(&setup.world, setup.tasks.len(), &cfg.acting(), 1, 1);
    let context = cfg.learner.model.context_len + 1;
    let mut ring = Ring::new((cfg.envs * context * 4).max(64));
    let mut inputs = Inputs::default();
    let mut net = Net {
        setup,
        learner: &learner,
        inputs: &mut inputs,
    };
    let start = Instant::now();
    for _ in 0..acts {
        acting
            .act(&setup.world, &mut net, &mut ring, 0.1, &mut |_| {})
            .map_err(anyhow::Error::from)?;
    }
    Ok((acts * cfg.envs) as f64 / start.elapsed().as_secs_f64())
}

/// Updates per second, achieved GFLOP/s and the sgemm GFLOP/s of the
/// first layer's shape, on a replay filled by acting.
fn learner_rates(setup: &Setup, cfg: &TrainConfig, updates: usize) -> Result<[f64; 3], CliError> {
    let mut learner =
        Learner::new(setup.dims(), cfg.learner.clone(), 1).map_err(anyhow::Error::from)?;
    let mut acting = Acting::new(&setup.world, setup.tasks.len(), &cfg.acting(), 2, 2);
    let mut ring = Ring::new(4096);
    let mut inputs = Inputs::default();
    for _ in 0..4096 / cfg.envs {
        let mut net = Net {
            setup,
            learner: &learner,
            inputs: &mut inputs,
        };
        acting
            .act(&setup.world, &mut net, &mut ring, 1.0, &mut |_| {})
            .map_err(anyhow::Error::from)?;
    }
    let tables = setup.tables();
    // One untimed update: candle allocates its buffers.
    learner
        .update(&ring, &tables)
        .map_err(anyhow::Error::from)?;
    let start = Instant::now();
    for _ in 0..updates {
        learner
            .update(&ring, &tables)
            .map_err(anyhow::Error::from)?;
    }
    let per = start.elapsed().as_secs_f64() / updates as f64;
    let dims = setup.dims();
    let model = &cfg.learner.model;
    let rows = cfg.learner.batch_size * setup.world.subtasks().count();
    let flops = flops_per_update(dims, model, rows, cfg.learner.batch_size);
    let (k, m) = (QNet::input_width(&dims, model), model.hidden[0]);
    let dev = Device::Cpu;
    let a = Tensor::ones((rows, k), candle_core::DType::F32, &dev).map_err(anyhow::Error::from)?;
    let w = Tensor::ones((k, m), candle_core::DType::F32, &dev).map_err(anyhow::Error::from)?;
    let n = (updates * 10).max(50);
    a.matmul(&w).map_err(anyhow::Error::from)?;
    let start = Instant::now();
    for _ in 0..n {
        std::hint::black_box(a.matmul(&w).map_err(anyhow::Error::from)?);
    }
    let gemm = start.elapsed().as_secs_f64() / n as f64;
    Ok([
        1.0 / per,
        flops / per / 1e9,
        2.0 * (rows * k * m) as f64 / gemm / 1e9,
    ])
}

/// The actor side of a transport measurement (a process of its own).
fn publish(how: &str, target: &str, count: u64) -> CliResult {
    match how {
        "ipc" => {
            let (prefix, service) = target
                .split_once('|')
                .ok_or_else(|| CliError::Input("--target PREFIX|SERVICE".into()))?;
            let channel = Channel {
                prefix: prefix.into(),
                service: service.into(),
            };
            let mut tx = Sender::new(&channel, 0, Backpressure::Block, Duration::from_secs(60))
                .map_err(anyhow::Error::from)?;
            // When sending starts, for the shard's side to time the rest.
            println!("start_us {}", super::grpc::now_us());
            for i in 0..count {
                tx.push(Transition::numbered(i))
                    .map_err(anyhow::Error::from)?;
            }
            tx.flush().map_err(anyhow::Error::from)?;
            Ok(())
        }
        "grpc" => {
            let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
            rt.block_on(async {
                let mut client =
                    ReplayClient::new(super::grpc::authed(super::grpc::channel(target)?, None)?);
                // Batches of 64, as iceoryx2 carries them, each made as it
                // is sent: the iceoryx2 side's time also includes making
                // its batches.
                let batches = (0..count).step_by(replay::shm::BATCH).map(move |from| {
                    let to = (from + replay::shm::BATCH as u64).min(count);
                    let sent: Vec<(u64, Transition)> =
                        (from..to).map(|i| (i, Transition::numbered(i))).collect();
                    replay::codec::pack(0, &sent)
                });
                println!("start_us {}", super::grpc::now_us());
                client
                    .insert(tokio_stream::iter(batches))
                    .await
                    .map_err(|s| CliError::Other(anyhow::anyhow!("insert: {}", s.message())))?;
                Ok(())
            })
        }
        other => Err(CliError::Input(format!("--publish {other}: ipc or grpc"))),
    }
}

/// Whether figure `key` comes from a measurement `runs` says to make.
fn measured(key: &str, runs: &dyn Fn(&str) -> bool) -> bool {
    let part = match key {
        "env_steps_per_sec" => "env",
        "actor_steps_per_sec" => "actor",
        "ipc_transitions_per_sec" | "grpc_transitions_per_sec" => "transport",
        "learner_updates_per_sec" | "learner_gflops" | "sgemm_gflops" => "learner",
        _ => "train",
    };
    runs(part)
}

/// A child process of this binary, killed on drop.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str], dir: &Path, log: &str) -> Result<Child, CliError> {
    let exe = std::env::current_exe().map_err(anyhow::Error::from)?;
    let file = std::fs::File::create(dir.join(log)).map_err(anyhow::Error::from)?;
    let child = Command::new(exe)
        .args(args)
        .current_dir(dir)
        .env_remove("MQMT_TOKEN")
        // What it measures is read back from the learner's text log.
        .env("MQMT_LOG_FORMAT", "text")
        .stdin(Stdio::null())
        .stdout(file.try_clone().map_err(anyhow::Error::from)?)
        .stderr(file)
        .spawn()
        .map_err(anyhow::Error::from)?;
    Ok(Child(child))
}

/// Transitions per second from an actor process into a `mqmt replay`
/// process: (iceoryx2, gRPC), the same transitions, the same shard.
fn transport_rates(dir: &Path, ipc_count: u64, grpc_count: u64) -> Result<[f64; 2], CliError> {
    let mut out = [0.0; 2];
    for (i, (how, count)) in [("ipc", ipc_count), ("grpc", grpc_count)]
        .into_iter()
        .enumerate()
    {
        let job_dir = dir.join(format!("shard-{how}"));
        let spec = JobSpec {
            map_text: super::train::HOME_MAP.into(),
            tasks_text: super::train::HOME_TASKS.into(),
            // No learner: nothing is due, so the shard never holds inserts.
            // The default ring (25,000), as in training: it wraps, as a
            // running shard's does, rather than fill memory never touched.
            // The run's length is the count: the shard notes when the
            // last one went in.
            config_toml: format!("steps = {count}\nlearning_starts = {}\n", count + 1),
            ..JobSpec::default()
        };
        JobDir::write(&job_dir, &spec).map_err(|e| CliError::Other(e.into()))?;
        let prefix = format!("mqmtbench{}_", std::process::id());
        let service = format!("bench/{how}");
        let ready = job_dir.join("replay.addr");
        let dir_s = job_dir.display().to_string();
        let ready_s = ready.display().to_string();
        let shard = std::sync::Mutex::new(spawn(
            &[
                "replay",
                "--job-dir",
                &dir_s,
                "--prefix",
                &prefix,
                "--service",
                &service,
                "--ready-file",
                &ready_s,
            ],
            dir,
            &format!("replay-{how}.log"),
        )?);
        let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
        let _entered = rt.enter();
        let addr = rt
            .block_on(super::grpc::wait_announced(
                &ready,
                Duration::from_secs(30),
                || {
                    let mut c = shard.lock().unwrap_or_else(|p| p.into_inner());
                    matches!(c.0.try_wait(), Ok(None))
                },
            ))
            .map_err(|e| CliError::Other(e.into()))?;
        let target = match how {
            "ipc" => format!("{prefix}|{service}"),
            _ => addr.clone(),
        };
        let count_s = count.to_string();
        let publisher = spawn(
            &[
                "bench",
                "--publish",
                how,
                "--target",
                &target,
                "--count",
                &count_s,
            ],
            dir,
            &format!("publish-{how}.log"),
        )?;
        let mut client =
            ReplayClient::new(super::grpc::authed(super::grpc::channel(&addr)?, None)?);
        // From the moment the publisher starts sending (it says when) to
        // the moment the shard holds the last transition.
        let done_us = rt.block_on(async {
            let deadline = Instant::now() + Duration::from_secs(300);
            loop {
                let s = client
                    .stats(ReplayStatsRequest {})
                    .await
                    .map_err(|s| CliError::Other(anyhow::anyhow!("stats: {}", s.message())))?
                    .into_inner();
                if s.inserted >= count && s.full_at_unix_us > 0 {
                    return Ok::<_, CliError>(s.full_at_unix_us);
                }
                if Instant::now() > deadline {
                    return Err(CliError::Other(anyhow::anyhow!(
                        "the {how} transport moved {} of {count} transitions in 300 s",
                        s.inserted
                    )));
                }
                // Seldom: the shard times itself, and asking it often
                // would take the CPU the measurement runs on.
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })?;
        let log = std::fs::read_to_string(dir.join(format!("publish-{how}.log")))
            .map_err(anyhow::Error::from)?;
        let start_us: i64 = log
            .lines()
            .find_map(|l| l.strip_prefix("start_us "))
            .and_then(|n| n.trim().parse().ok())
            .ok_or_else(|| CliError::Other(anyhow::anyhow!("the {how} publisher never started")))?;
        out[i] = count as f64 / ((done_us - start_us) as f64 / 1e6).max(1e-6);
        // Both processes gone first, then their shared memory.
        drop(publisher);
        drop(shard);
        replay::shm::remove_shm(&prefix);
    }
    Ok(out)
}

/// A short `mqmt train` with `actors` actors at `replay_ratio` updates per
/// environment step: (env steps/s, median weight broadcast latency in ms,
/// the learner's updates/s once learning began, env steps/s then).
fn train_rates(
    dir: &Path,
    steps: u64,
    actors: usize,
    replay_ratio: f64,
) -> Result<[f64; 4], CliError> {
    let run = dir.join(format!("train-{actors}-{replay_ratio}"));
    std::fs::create_dir_all(&run).map_err(anyhow::Error::from)?;
    let config = run.join("bench.toml");
    std::fs::write(
        &config,
        format!(
            "learning_starts = {}\neval_every = {steps}\nreplay_ratio = {replay_ratio}\n",
            steps / 2
        ),
    )
    .map_err(anyhow::Error::from)?;
    let out = run.join("out");
    let steps_s = steps.to_string();
    let (config_s, out_s) = (config.display().to_string(), out.display().to_string());
    let mut child = spawn(
        &[
            "train",
            "--steps",
            &steps_s,
            "--actors",
            &actors.to_string(),
            "--adapt-steps",
            "20",
            "--config",
            &config_s,
            "--out",
            &out_s,
        ],
        &run,
        "train.log",
    )?;
    let status = child.0.wait().map_err(anyhow::Error::from)?;
    if !status.success() {
        return Err(CliError::Other(anyhow::anyhow!(
            "the bench's train run failed; see {}",
            run.join("train.log").display()
        )));
    }
    // The job's processes' files: service/work/worker-0/<job>/.
    let work = out.join("service/work/worker-0");
    let job: PathBuf = std::fs::read_dir(&work)
        .map_err(|e| CliError::Other(anyhow::anyhow!("{}: {e}", work.display())))?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
        .ok_or_else(|| {
            CliError::Other(anyhow::anyhow!("no job directory in {}", work.display()))
        })?;
    let log = std::fs::read_to_string(job.join("learner.log")).map_err(anyhow::Error::from)?;
    // "... N env steps, U updates in T s; ..."
    let line = log
        .lines()
        .find(|l| l.contains(" env steps, ") && l.contains(" updates in "))
        .ok_or_else(|| CliError::Other(anyhow::anyhow!("no closing line in the learner's log")))?;
    let n: f64 = line
        .split(" env steps, ")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|w| w.parse().ok())
        .unwrap_or(0.0);
    let after = |marker: &str| -> f64 {
        line.split(marker)
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|w| w.parse().ok())
            .unwrap_or(f64::NAN)
    };
    let t = after(" updates in ");
    // "... then E env steps/s and U updates/s ..."
    let paced = after(" env steps/s and ");
    let paced_env = line
        .split(" env steps/s and ")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|w| w.parse().ok())
        .unwrap_or(f64::NAN);
    let mut latencies: Vec<f64> = Vec::new();
    for i in 0..actors {
        let text =
            std::fs::read_to_string(job.join(format!("actor-{i}.latency"))).unwrap_or_default();
        latencies.extend(
            text.lines()
                .filter_map(|l| l.split(',').nth(1))
                .filter_map(|us| us.parse::<f64>().ok())
                .map(|us| us / 1e3),
        );
    }
    let median = mqmt::lpopl::percentile(&mut latencies, 50.0);
    Ok([n / t, median, paced, paced_env])
}

/// Env steps/s and updates/s once learning began, for 1, 2 and 4 actors
/// at three replay ratios: with fewer updates than steps the actors' steps
/// add up until the cores run out.
fn scaling(dir: &Path, steps: u64) -> Result<String, CliError> {
    let mut table = String::from(
        "| replay ratio | actors | env steps/s once learning began | updates/s | weight broadcast ms (median) |\n| --- | --- | --- | --- | --- |\n",
    );
    for ratio in [1.0, 0.25, 0.01] {
        for actors in [1, 2, 4] {
            eprintln!("bench: {actors} actors at replay ratio {ratio}");
            let [_, broadcast, updates, env] = train_rates(dir, steps, actors, ratio)?;
            table.push_str(&format!(
                "| {ratio} | {actors} | {env:.0} | {updates:.1} | {broadcast:.2} |\n"
            ));
        }
    }
    Ok(table)
}

pub fn run(args: &Args) -> CliResult {
    if let Some(how) = &args.publish {
        return publish(how, &args.target, args.count);
    }
    let dir = std::env::temp_dir().join(format!("mqmt-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(anyhow::Error::from)?;
    let q = args.quick;
    const PARTS: [&str; 6] = ["env", "actor", "transport", "learner", "train", "scaling"];
    if let Some(bad) = args.only.iter().find(|p| !PARTS.contains(&p.as_str())) {
        return Err(CliError::Input(format!(
            "--only {bad}: use {}",
            PARTS.join(", ")
        )));
    }
    let runs = |part: &str| {
        (args.only.is_empty() && part != "scaling") || args.only.iter().any(|p| p == part)
    };
    if runs("scaling") {
        // Its own table, not part of the figures.
        let table = scaling(&dir, if q { 4_000 } else { 12_000 });
        let _ = std::fs::remove_dir_all(&dir);
        return super::emit(&table?);
    }
    let (setup, cfg) = home()?;
    let say = |what: &str| {
        if !args.json {
            eprintln!("bench: {what}");
        }
    };
    let nan = f64::NAN;
    let env = if runs("env") {
        say("environments");
        env_rate(&setup, if q { 5_000_000 } else { 50_000_000 })
    } else {
        nan
    };
    // One environment (the default), and 8 stepped together: one forward
    // pass a step for all of them (not a JSON key).
    let (actor, actor8) = if runs("actor") {
        say("acting");
        let acts = if q { 2_000 } else { 10_000 };
        let eight = TrainConfig {
            envs: 8,
            ..cfg.clone()
        };
        (
            actor_rate(&setup, &cfg, acts)?,
            actor_rate(&setup, &eight, acts / 8)?,
        )
    } else {
        (nan, nan)
    };
    let [ipc, grpc] = if runs("transport") {
        say("transport (iceoryx2, then gRPC)");
        transport_rates(
            &dir,
            if q { 4_000_000 } else { 20_000_000 },
            if q { 1_000_000 } else { 4_000_000 },
        )?
    } else {
        [nan; 2]
    };
    let [updates, gflops, sgemm] = if runs("learner") {
        say("learner");
        learner_rates(&setup, &cfg, if q { 20 } else { 200 })?
    } else {
        [nan; 3]
    };
    let [train, broadcast, paced] = if runs("train") {
        say("a short train run with 2 actors");
        let [env, broadcast, paced, _] =
            train_rates(&dir, if q { 2_000 } else { 6_000 }, 2, cfg.replay_ratio)?;
        [env, broadcast, paced]
    } else {
        [nan; 3]
    };
    let _ = std::fs::remove_dir_all(&dir);
    let figures = [
        ("env_steps_per_sec", env),
        ("actor_steps_per_sec", actor),
        ("ipc_transitions_per_sec", ipc),
        ("grpc_transitions_per_sec", grpc),
        ("learner_updates_per_sec", updates),
        ("learner_gflops", gflops),
        ("sgemm_gflops", sgemm),
        ("train_env_steps_per_sec", train),
        ("weight_broadcast_ms", broadcast),
    ];
    // With --only, what was measured.
    let figures: Vec<(&str, f64)> = figures
        .into_iter()
        .filter(|(k, _)| args.only.is_empty() || measured(k, &runs))
        .collect();
    if args.json {
        let map: serde_json::Map<String, serde_json::Value> = figures
            .iter()
            .map(|(k, v)| ((*k).to_string(), serde_json::json!(*v)))
            .collect();
        return super::emit(&format!("{}\n", serde_json::Value::Object(map)));
    }
    let mut table = String::from("| measurement | value |\n| --- | --- |\n");
    for (k, v) in figures {
        table.push_str(&format!("| {k} | {v:.3} |\n"));
    }
    if !args.only.is_empty() {
        return super::emit(&table);
    }
    table.push_str(&format!(
        "\nlearner at {:.0} % of sgemm; iceoryx2 {:.1}× gRPC; in the train run the learner made {paced:.1} updates/s once learning began, {:.0} % of its rate alone; an actor with 8 environments (one forward pass a step for all) made {actor8:.0} env steps/s, {:.1}× one\n",
        100.0 * gflops / sgemm,
        ipc / grpc,
        100.0 * paced / updates,
        actor8 / actor
    ));
    super::emit(&table)
}
