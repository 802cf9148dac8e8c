//! The distributed service with real processes, real iceoryx2 shared
//! memory, real gRPC and the real SQLite file: `mqmt serve` with local
//! workers on a free port, a job submitted, watched to success, its
//! checkpoint downloaded and evaluated; the token refused or missing on
//! every RPC; a Python client generated from `proto/` against the server.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::learner_client::LearnerClient;
use mqmt_proto::v1::replay_client::ReplayClient;
use mqmt_proto::v1::*;
use tonic::transport::Channel;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_mqmt");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn temp_dir(name: &str) -> common::Scratch {
    common::Scratch::new(&format!("svc-{name}"))
}

/// A process killed (with its children, which exit with it) on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn wait_file(path: &Path, child: &mut Child) -> String {
    let start = Instant::now();
    loop {
        if let Ok(t) = std::fs::read_to_string(path) {
            return t.trim().to_string();
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the process exited before listening"
        );
        assert!(start.elapsed() < Duration::from_secs(60), "not listening");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `mqmt serve` on a free port.
struct Serve {
    proc: Proc,
    url: String,
    prefix: String,
}

impl Serve {
    fn start(dir: &Path, workers: u32, token_file: Option<&Path>) -> Serve {
        Serve::start_with(dir, workers, token_file, &[])
    }

    fn start_with(dir: &Path, workers: u32, token_file: Option<&Path>, extra: &[&str]) -> Serve {
        // The directory's name is unique per test and process.
        let name = dir.file_name().unwrap().to_string_lossy().replace('-', "");
        let prefix = format!("{name}_");
        let ready = dir.join("addr");
        let mut cmd = Command::new(BIN);
        cmd.args(["serve", "--listen", "127.0.0.1:0", "--actors", "2"])
            .arg("--data")
            .arg(dir.join("data"))
            .arg("--ready-file")
            .arg(&ready)
            .args(["--local-workers", &workers.to_string(), "--prefix", &prefix])
            .args(extra)
            .env_remove("MQMT_TOKEN")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("serve.log")).unwrap());
        if let Some(f) = token_file {
            cmd.arg("--token-file").arg(f);
        }
        let mut child = cmd.spawn().unwrap();
        let addr = wait_file(&ready, &mut child);
        let url = if extra.contains(&"--tls-cert") {
            // The test certificate names localhost.
            format!("https://localhost:{}", addr.rsplit(':').next().unwrap())
        } else {
            format!("http://{addr}")
        };
        Serve {
            proc: Proc(child),
            url,
            prefix,
        }
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.proc.0.kill();
        let _ = self.proc.0.wait();
        // Its workers and their children exit with it.
        std::thread::sleep(Duration::from_millis(1200));
        replay::shm::remove_shm(&self.prefix);
    }
}

fn mqmt(args: &[&str], token_file: Option<&Path>) -> Output {
    mqmt_with(args, token_file, None)
}

fn mqmt_with(args: &[&str], token_file: Option<&Path>, tls_ca: Option<&str>) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.args(args).env_remove("MQMT_TOKEN");
    if let Some(ca) = tls_ca {
        cmd.args(["--tls-ca", ca]);
    }
    if let Some(f) = token_file {
        cmd.arg("--token-file").arg(f);
    }
    cmd.output().unwrap()
}

/// `mqmt download JOB --events DIR`, which must succeed.
fn download_events(serve: &Serve, job: &str, dir: &Path, token: Option<&Path>, ca: Option<&str>) {
    let out = mqmt_with(
        &[
            "download",
            "--server",
            &serve.url,
            job,
            "--events",
            dir.to_str().unwrap(),
        ],
        token,
        ca,
    );
    assert!(out.status.success(), "{}", text(&out));
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The tests' training settings: a short warm-up and few greedy tests,
/// and a smaller Q-network than the default (one hidden layer of 32, not
/// two of 128; 2 transitions of context into 8, not 8 into 32). These
/// tests are about the service, not about learning, and the small network
/// updates 2.4 times as fast.
const SETTINGS: &str = "learning_starts = 200\neval_every = 500\n\n[learner.model]\nhidden = [32]\ncontext_len = 2\ncontext_dim = 8\n\n[adapt]\neval_every = 50\n";

/// Submits a home-21 training job of `steps` steps with the tests'
/// settings; returns its id.
fn submit_home(serve: &Serve, dir: &Path, steps: u64) -> String {
    submit_home_with(serve, dir, steps, "")
}

/// [`submit_home`] with `extra` training settings.
fn submit_home_with(serve: &Serve, dir: &Path, steps: u64, extra: &str) -> String {
    submit_home_then(serve, dir, steps, extra, &[])
}

/// [`submit_home_with`], and `more` arguments to `mqmt submit`.
fn submit_home_then(serve: &Serve, dir: &Path, steps: u64, extra: &str, more: &[&str]) -> String {
    let config = dir.join("job.toml");
    std::fs::write(&config, format!("{extra}{SETTINGS}")).unwrap();
    let map = format!("{ROOT}/maps/home-21.map");
    let tasks = format!("{ROOT}/tasks/home-sequential-train.ltl");
    let steps = steps.to_string();
    let mut args = vec![
        "submit",
        "--server",
        &serve.url,
        "--map",
        &map,
        "--tasks",
        &tasks,
        "--steps",
        &steps,
        "--config",
        config.to_str().unwrap(),
    ];
    args.extend(more);
    let out = mqmt(&args, None);
    assert!(out.status.success(), "{}", text(&out));
    common::job_id(&out)
}

#[test]
fn a_job_runs_end_to_end_and_its_checkpoint_evaluates() {
    let dir = temp_dir("e2e");
    let token = dir.join("token");
    std::fs::write(&token, "s3cret-for-the-e2e\n").unwrap();
    // Over TLS (a self-signed test certificate), with a token.
    let cert = format!("{ROOT}/tests/tls/server.crt");
    let ca = format!("{ROOT}/tests/tls/ca.crt");
    let key = format!("{ROOT}/tests/tls/server.key");
    let serve = Serve::start_with(
        &dir,
        1,
        Some(&token),
        &[
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--workers-tls-ca",
            &ca,
        ],
    );
    let config = dir.join("job.toml");
    std::fs::write(&config, SETTINGS).unwrap();
    let map = format!("{ROOT}/maps/home-21.map");
    let tasks = format!("{ROOT}/tasks/home-sequential-train.ltl");
    let adapt_map = format!("{ROOT}/maps/home-25.map");
    let adapt_tasks = format!("{ROOT}/tasks/home-sequential-unseen.ltl");
    let out = mqmt_with(
        &[
            "submit",
            "--server",
            &serve.url,
            "--map",
            &map,
            "--tasks",
            &tasks,
            "--steps",
            "1000",
            "--adapt-map",
            &adapt_map,
            "--adapt-tasks",
            &adapt_tasks,
            "--adapt-steps",
            "100",
            "--config",
            config.to_str().unwrap(),
            "--name",
            "e2e",
        ],
        Some(&token),
        Some(&ca),
    );
    assert!(out.status.success(), "{}", text(&out));
    let stdout = String::from_utf8(out.stdout).unwrap();
    let job = stdout.lines().last().unwrap().to_string();
    assert!(job.starts_with("j-"), "{stdout}");
    // An actor crashes (killed as soon as it starts): the worker restarts
    // it and the job still succeeds.
    let killed = kill_an_actor_of(&job);
    let watched = dir.join("watched");
    let out = mqmt_with(
        &[
            "watch",
            "--server",
            &serve.url,
            &job,
            "--events",
            watched.to_str().unwrap(),
        ],
        Some(&token),
        Some(&ca),
    );
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(shown.contains("succeeded"), "{shown}");
    assert!(shown.contains("train (1000 steps)"), "{shown}");
    assert!(shown.contains("adapt (100 steps)"), "{shown}");
    let restarted = dir
        .join("data/work/worker-0")
        .join(&job)
        .join(format!("actor-{killed}.1.log"));
    assert!(restarted.exists(), "no restart of actor {killed}");
    // Every test, live in the learner's folder, as `watch --events` wrote
    // it and as `download --events` fetches it: TensorBoard reads the
    // same scalars as the CSVs hold.
    let learner_dir = dir.join("data/work/worker-0").join(&job).join("out");
    let learner_csv = learner_dir.join("train-metrics.csv");
    let fetched = dir.join("fetched");
    download_events(&serve, &job, &fetched, Some(&token), Some(&ca));
    for run in [&watched, &fetched] {
        assert_eq!(
            std::fs::read_to_string(run.join("metrics.csv")).unwrap(),
            std::fs::read_to_string(&learner_csv).unwrap(),
            "{}",
            run.display()
        );
        let said = common::tensorboard_agrees(
            run,
            &[
                ("train", &run.join("metrics.csv")),
                ("adapt", &run.join("adapt-metrics.csv")),
            ],
            false,
        );
        assert!(said.contains("adapt: "), "{said}");
    }
    common::tensorboard_agrees(
        &learner_dir,
        &[
            ("train", &learner_csv),
            ("adapt", &learner_dir.join("adapt-metrics.csv")),
        ],
        false,
    );
    // Version 1 is the trained model, version 2 the adapted one.
    let ck = dir.join("train.safetensors");
    let out = mqmt_with(
        &[
            "download",
            "--server",
            &serve.url,
            &job,
            "--version",
            "1",
            "--out",
            ck.to_str().unwrap(),
        ],
        Some(&token),
        Some(&ca),
    );
    assert!(out.status.success(), "{}", text(&out));
    let out = mqmt_with(
        &[
            "eval",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--map",
            &map,
            "--tasks",
            &tasks,
            "--json",
        ],
        None,
        None,
    );
    assert!(out.status.success(), "{}", text(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["tasks"].as_array().unwrap().len(), 12);
    let mean = report["mean_normalized"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&mean), "{mean}");
    let adapted = dir.join("adapt.safetensors");
    let out = mqmt_with(
        &[
            "download",
            "--server",
            &serve.url,
            &job,
            "--out",
            adapted.to_str().unwrap(),
        ],
        Some(&token),
        Some(&ca),
    );
    assert!(out.status.success(), "{}", text(&out));
    let out = mqmt_with(
        &[
            "eval",
            "--checkpoint",
            adapted.to_str().unwrap(),
            "--map",
            &adapt_map,
            "--tasks",
            &adapt_tasks,
            "--json",
        ],
        None,
        None,
    );
    assert!(out.status.success(), "{}", text(&out));
    // The job and its two checkpoints are in the listing, as JSON.
    let out = mqmt_with(
        &["jobs", "--server", &serve.url, "--json"],
        Some(&token),
        Some(&ca),
    );
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(jobs[0]["id"], job.as_str());
    assert_eq!(jobs[0]["state"], "succeeded");
    assert_eq!(jobs[0]["checkpoints"].as_array().unwrap().len(), 2);
    // A plain-text client cannot talk to the TLS server.
    let plain = serve.url.replace("https://", "http://");
    let out = mqmt(&["jobs", "--server", &plain], Some(&token));
    assert!(!out.status.success(), "{}", text(&out));
    // A bad submission: exit 2, naming the file and position.
    let bad = dir.join("bad.ltl");
    std::fs::write(&bad, "ok: F Kitchen\nbroken: F (Kitchen &\n").unwrap();
    let out = mqmt_with(
        &[
            "submit",
            "--server",
            &serve.url,
            "--map",
            &map,
            "--tasks",
            bad.to_str().unwrap(),
        ],
        Some(&token),
        Some(&ca),
    );
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("bad.ltl:2:"), "{}", text(&out));
    // The token is in no log, job file or database of the run (only in
    // the file that holds it).
    fn files(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                files(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut all = Vec::new();
    files(&dir, &mut all);
    assert!(
        all.iter().any(|p| p.ends_with("serve.log")),
        "no server log"
    );
    for p in all.iter().filter(|p| **p != token) {
        let bytes = std::fs::read(p).unwrap_or_default();
        assert!(
            !bytes
                .windows(b"s3cret-for-the-e2e".len())
                .any(|w| w == b"s3cret-for-the-e2e"),
            "the token is in {}",
            p.display()
        );
    }
}

/// A worker killed mid-job loses nothing: the coordinator puts the job
/// back in the queue, the restarted worker runs it again, and it succeeds.
#[test]
fn a_job_survives_its_worker_being_killed() {
    let dir = temp_dir("worker");
    let serve = Serve::start(&dir, 1, None);
    let job = submit_home(&serve, &dir, 600);
    // Once the job's actors run, kill the worker that started them.
    wait_for_process(
        |args| {
            args.get(1).map(String::as_str) == Some("actor")
                && args.iter().any(|a| a.contains(&job))
        },
        false,
    );
    let data = dir.join("data").display().to_string();
    wait_for_process(
        |args| {
            args.get(1).map(String::as_str) == Some("worker")
                && args.iter().any(|a| a.contains(&data))
        },
        true,
    );
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(shown.contains("queued (its worker went away)"), "{shown}");
}

/// `kill -9` of the coordinator (its local worker and the job's processes
/// go with it) and a new one on the same data directory: every job and
/// checkpoint is still listed with the same hash and downloads intact, the
/// running job goes back to the queue (its events say why) and succeeds,
/// and a checkpoint corrupted on disk is refused with a clear reason.
#[test]
fn a_coordinator_killed_and_restarted_keeps_every_job_and_checkpoint() {
    let dir = temp_dir("restart");
    let serve = Serve::start(&dir, 1, None);
    let done = submit_home(&serve, &dir, 600);
    let out = mqmt(&["watch", "--server", &serve.url, &done], None);
    assert!(out.status.success(), "{}", text(&out));
    let running = submit_home_with(&serve, &dir, 1500, "checkpoint_every = 200\n");
    let find = |jobs: &serde_json::Value, id: &str| {
        jobs.as_array()
            .unwrap()
            .iter()
            .find(|j| j["id"] == id)
            .cloned()
            .unwrap_or_else(|| panic!("{id} is gone: {jobs}"))
    };
    let start = Instant::now();
    let before = loop {
        let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
        let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        // Past its first checkpoint.
        let job = find(&jobs, &running);
        if job["updates"].as_u64().unwrap_or(0) > 250 && job["checkpoints"][0].is_object() {
            break jobs;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "{jobs}");
        std::thread::sleep(Duration::from_millis(100));
    };
    drop(serve); // kill -9, then waits for its children to go
    std::fs::remove_file(dir.join("addr")).unwrap();
    let serve = Serve::start(&dir, 1, None);
    let out = mqmt(&["watch", "--server", &serve.url, &running], None);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(shown.contains("the coordinator restarted"), "{shown}");
    // Its next run went on from the checkpoint the first uploaded.
    let resumed = shown
        .lines()
        .find_map(|l| l.split("resumed from the checkpoint at ").nth(1))
        .unwrap_or_else(|| panic!("never resumed: {shown}"));
    let at: u64 = resumed.split(' ').next().unwrap().parse().unwrap();
    assert!((200..1500).contains(&at), "{resumed}");
    let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
    let after: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(find(&after, &done), find(&before, &done));
    assert_eq!(find(&after, &running)["state"], "succeeded", "{after}");
    // The first job's checkpoint downloads intact (its sha256 checked).
    let ck = dir.join("done.safetensors");
    let out = mqmt(
        &[
            "download",
            "--server",
            &serve.url,
            &done,
            "--out",
            ck.to_str().unwrap(),
        ],
        None,
    );
    assert!(out.status.success(), "{}", text(&out));
    // Corrupted on disk: refused, with the reason, and the server goes on.
    let sha = find(&after, &done)["checkpoints"][0]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let blob = dir
        .join("data/checkpoints")
        .join(format!("{sha}.safetensors"));
    let mut bytes = std::fs::read(&blob).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&blob, &bytes).unwrap();
    let out = mqmt(
        &[
            "download",
            "--server",
            &serve.url,
            &done,
            "--out",
            dir.join("bad.safetensors").to_str().unwrap(),
        ],
        None,
    );
    assert!(!out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("corrupted on disk"), "{}", text(&out));
    assert!(!dir.join("bad.safetensors").exists());
    let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
    assert!(out.status.success(), "{}", text(&out));
}

/// The processes of `role` (`actor`, `replay`, `learner`) of `job`.
fn role_pids(role: &str, job: &str) -> Vec<i32> {
    common::processes(|a| {
        a.get(1).map(String::as_str) == Some(role) && a.iter().any(|x| x.contains(job))
    })
    .into_iter()
    .map(|(pid, _)| pid)
    .collect()
}

/// `kill -9` of the job's actors, replay shard and learner, each twice,
/// in a random order at random moments (the seed is printed): the job
/// succeeds; each shard or learner death is in its events with the
/// checkpoint the job went on from, which is never more than one
/// checkpoint interval behind the updates reported before the kill; each
/// actor death is in them too; and nothing of the killed processes is
/// left in shared memory.
#[test]
fn a_job_survives_its_actors_shard_and_learner_killed_at_random_moments() {
    const EVERY: u64 = 250;
    let dir = temp_dir("chaos");
    let serve = Serve::start(&dir, 1, None);
    // Six kills, each up to 2.8 s into the life of a process that takes
    // seconds to restart: the job is long enough that its processes are
    // still running at the last kill (a 4,000-step job once ended before
    // it on a loaded 2-core machine, leaving no learner to kill).
    let job = submit_home_with(
        &serve,
        &dir,
        12000,
        &format!("checkpoint_every = {EVERY}\n"),
    );
    let mut seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
        | 1;
    eprintln!("chaos seed {seed}");
    let mut random = move |n: u64| {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed % n
    };
    let mut kills = vec!["actor", "replay", "learner", "actor", "replay", "learner"];
    for i in (1..kills.len()).rev() {
        kills.swap(i, random(i as u64 + 1) as usize);
    }
    let updates = || -> u64 {
        let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
        let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        jobs.as_array()
            .and_then(|a| a.iter().find(|j| j["id"] == job.as_str()))
            .and_then(|j| j["updates"].as_u64())
            .unwrap_or(0)
    };
    let mut reported = Vec::new();
    // Killed already (a process dies a moment after its kill).
    let mut dead: Vec<i32> = Vec::new();
    let live = |role: &str, dead: &[i32]| -> Vec<i32> {
        role_pids(role, &job)
            .into_iter()
            .filter(|p| !dead.contains(p))
            .collect()
    };
    for role in &kills {
        // A moment into the life of the processes now running.
        let start = Instant::now();
        while live(role, &dead).is_empty() {
            assert!(
                start.elapsed() < Duration::from_secs(90),
                "no {role} of {job}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(300 + random(2500)));
        let before = updates();
        // The one running now (the worker may have replaced it meanwhile).
        let pid = loop {
            let pid = live(role, &dead).first().copied();
            let killed = pid.is_some_and(|pid| common::signal(pid, "-9"));
            match pid {
                Some(pid) if killed => break pid,
                Some(pid) => dead.push(pid),
                None => {}
            }
            assert!(
                start.elapsed() < Duration::from_secs(90),
                "no {role} to kill"
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        dead.push(pid);
        eprintln!("killed the {role} ({pid}) after {before} updates");
        if *role != "actor" {
            reported.push(before);
        }
    }
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    let went_on: Vec<&str> = shown
        .lines()
        .filter(|l| l.contains("; going on from "))
        .collect();
    assert_eq!(went_on.len(), 4, "{shown}");
    for line in &went_on {
        eprintln!("{line}");
    }
    for (line, before) in went_on.iter().zip(&reported) {
        let at = common::went_on_from(line).unwrap_or_else(|| panic!("from where? {line}"));
        assert!(
            before.saturating_sub(at) <= EVERY,
            "lost more than a checkpoint interval: {before} updates reported, went on from {at}: {line}"
        );
    }
    for dead in ["the learner exited with signal: 9", "the replay shard died"] {
        assert_eq!(
            went_on.iter().filter(|l| l.contains(dead)).count(),
            2,
            "{dead}: {shown}"
        );
    }
    assert!(
        shown
            .matches("exited with signal: 9 (SIGKILL); restarting")
            .count()
            >= 2,
        "{shown}"
    );
    // The learner's event files, from four runs of it, read as one run
    // that holds each test once: what its metrics CSV holds.
    let out = dir.join("data/work/worker-0").join(&job).join("out");
    let learner_csv = out.join("train-metrics.csv");
    common::tensorboard_agrees(&out, &[("train", &learner_csv)], false);
    // And from the job's events, where each learner that went on from a
    // checkpoint repeated the tests after it: the same, each step once.
    let fetched = dir.join("fetched");
    download_events(&serve, &job, &fetched, None, None);
    assert_eq!(
        std::fs::read_to_string(fetched.join("metrics.csv")).unwrap(),
        std::fs::read_to_string(&learner_csv).unwrap()
    );
    common::tensorboard_agrees(&fetched, &[("train", &fetched.join("metrics.csv"))], false);
    // The killed processes' nodes are gone from shared memory.
    let nodes: Vec<_> = std::fs::read_dir("/tmp/iceoryx2/nodes")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&serve.prefix) && n.ends_with(".node_monitor"))
                .collect()
        })
        .unwrap_or_default();
    assert!(nodes.is_empty(), "left in shared memory: {nodes:?}");
}

/// `kill -9` of the learner in the adaptation phase: the worker starts the
/// job again from its trained checkpoint, and the new learner goes
/// straight to adapting (no training again); the job succeeds with both
/// checkpoints.
#[test]
fn a_learner_killed_while_adapting_goes_on_from_the_trained_checkpoint() {
    let dir = temp_dir("adaptkill");
    let serve = Serve::start(&dir, 1, None);
    let (adapt_map, adapt_tasks) = (
        format!("{ROOT}/maps/home-25.map"),
        format!("{ROOT}/tasks/home-sequential-unseen.ltl"),
    );
    let job = submit_home_then(
        &serve,
        &dir,
        600,
        "",
        &[
            "--adapt-map",
            &adapt_map,
            "--adapt-tasks",
            &adapt_tasks,
            "--adapt-steps",
            "800",
        ],
    );
    // Once the trained checkpoint is in, the learner is adapting.
    let start = Instant::now();
    loop {
        let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
        let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        let trained = jobs.as_array().is_some_and(|a| {
            a.iter().any(|j| {
                j["id"] == job.as_str()
                    && j["checkpoints"]
                        .as_array()
                        .is_some_and(|c| c.iter().any(|c| c["env_steps"] == 600))
            })
        });
        if trained {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "never trained: {jobs}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let pids = role_pids("learner", &job);
    assert_eq!(pids.len(), 1, "{pids:?}");
    assert!(common::signal(pids[0], "-9"));
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(
        shown.contains("going on from the trained checkpoint: training was over"),
        "{shown}"
    );
    assert!(
        shown.contains("training was over: going on with the adaptation phase"),
        "{shown}"
    );
    let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let phases: Vec<&str> = jobs[0]["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["phase"].as_str().unwrap())
        .collect();
    assert_eq!(
        phases,
        ["train", "adapt"],
        "trained once, adapted once: {jobs}"
    );
}

/// Whether this test may mount (root), else `false` to skip it when
/// `MQMT_SKIP_ROOT=1` says so; a panic otherwise, saying why.
fn root_or_skip(what: &str) -> bool {
    if common::is_root() {
        return true;
    }
    if std::env::var("MQMT_SKIP_ROOT").is_ok_and(|v| v == "1") {
        eprintln!("skipped: not root, and MQMT_SKIP_ROOT=1");
        return false;
    }
    panic!("this test {what} and needs root (MQMT_SKIP_ROOT=1 skips it)");
}

/// A mount, undone on drop.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Watches `job` fail with `reason`, then checks that the coordinator
/// still serves: the job is listed, failed, and a new one is taken.
/// Returns what `watch` showed.
fn fails_and_serving_goes_on(serve: &Serve, dir: &Path, job: &str, reason: &str) -> String {
    let out = mqmt(&["watch", "--server", &serve.url, job], None);
    let shown = text(&out);
    assert!(!out.status.success(), "{shown}");
    assert!(shown.contains("failed"), "{shown}");
    assert!(shown.contains(reason), "{shown}");
    let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(jobs[0]["state"], "failed", "{jobs}");
    let again = submit_home(serve, dir, 600);
    assert_ne!(again, job);
    shown
}

/// A full disk fails the job with the reason (the file that could not be
/// written, "No space left on device") and the coordinator goes on
/// serving: its data directory on a 2 MB tmpfs, which cannot hold the
/// job's checkpoint (1.6 MB) beside the coordinator's 1 MB reserve; one
/// restart, which fails as the first did, then the job ends. Mounting
/// needs root, as CI has; without it the test fails, saying so, unless
/// `MQMT_SKIP_ROOT=1`.
#[test]
fn a_full_disk_fails_the_job_with_the_reason_and_the_coordinator_goes_on() {
    if !root_or_skip("mounts a tmpfs") {
        return;
    }
    let dir = temp_dir("full");
    // Where `Serve` keeps its data.
    let small = dir.join("data");
    std::fs::create_dir_all(&small).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
        .arg(&small)
        .status()
        .unwrap();
    assert!(mounted.success());
    let _mount = Mount(small.clone());
    let serve = Serve::start_with(&dir, 1, None, &["--max-restarts", "1"]);
    let job = submit_home(&serve, &dir, 600);
    let shown = fails_and_serving_goes_on(&serve, &dir, &job, "No space left on device");
    assert!(shown.contains("it died 2 times"), "{shown}");
    assert!(shown.contains("safetensors"), "{shown}");
    drop(serve);
}

/// A data directory whose checkpoint folder cannot be written (mounted
/// read-only under a running coordinator; needs root, as the full-disk
/// test) fails the job with the reason, and the coordinator goes on
/// serving.
#[test]
fn an_unwritable_data_directory_fails_the_job_with_the_reason_and_the_coordinator_goes_on() {
    if !root_or_skip("mounts a folder read-only") {
        return;
    }
    let dir = temp_dir("readonly");
    let serve = Serve::start(&dir, 1, None);
    let folder = dir.join("data/checkpoints");
    assert!(folder.is_dir());
    let bound = Command::new("mount")
        .arg("--bind")
        .arg(&folder)
        .arg(&folder)
        .status()
        .unwrap();
    assert!(bound.success());
    let _mount = Mount(folder.clone());
    let ro = Command::new("mount")
        .args(["-o", "remount,bind,ro"])
        .arg(&folder)
        .status()
        .unwrap();
    assert!(ro.success());
    let job = submit_home(&serve, &dir, 600);
    let shown = fails_and_serving_goes_on(&serve, &dir, &job, "Read-only file system");
    eprintln!(
        "{}",
        shown
            .lines()
            .filter(|l| l.contains("Read-only"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    // Not started again and again: the coordinator ended it.
    assert!(!shown.contains("going on from"), "{shown}");
    drop(serve);
}

/// SIGTERM (Kubernetes stopping a pod) drains instead of dying: the
/// worker asks its learner to stop, the learner uploads a checkpoint of
/// what it has learned, the job goes back to the queue, and the worker
/// that replaces it runs the job to the end.
#[test]
fn sigterm_drains_a_worker_and_its_learner_checkpoints_first() {
    let dir = temp_dir("sigterm");
    let serve = Serve::start(&dir, 1, None);
    let job = submit_home(&serve, &dir, 1500);
    // Once the learner is updating, SIGTERM the worker.
    let start = Instant::now();
    loop {
        let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
        let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        if jobs[0]["updates"].as_u64().unwrap_or(0) > 50 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "{jobs}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let data = dir.join("data").display().to_string();
    let pids: Vec<i32> = common::processes(|a| {
        a.get(1).map(String::as_str) == Some("worker") && a.iter().any(|x| x.contains(&data))
    })
    .into_iter()
    .map(|(pid, _)| pid)
    .collect();
    assert_eq!(pids.len(), 1, "{pids:?}");
    assert!(common::signal(pids[0], "-TERM"));
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(shown.contains("queued (its worker went away)"), "{shown}");
    let out = mqmt(&["jobs", "--server", &serve.url, "--json"], None);
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let checkpoints = jobs[0]["checkpoints"].as_array().unwrap();
    // The drained learner's checkpoint came first, from before the end;
    // the rerun's final one after it.
    assert_eq!(checkpoints.len(), 2, "{jobs}");
    assert_eq!(checkpoints[0]["phase"], "train");
    let drained = checkpoints[0]["env_steps"].as_u64().unwrap();
    assert!(drained > 0 && drained < 1500, "{jobs}");
    assert_eq!(checkpoints[1]["env_steps"].as_u64(), Some(1500), "{jobs}");
}

/// Waits for a process whose arguments satisfy `which`, and kills it when
/// `kill`; returns its arguments.
fn wait_for_process(which: impl Fn(&[String]) -> bool, kill: bool) -> Vec<String> {
    let start = Instant::now();
    loop {
        if let Some((pid, args)) = common::processes(&which).into_iter().next() {
            if kill {
                assert!(common::signal(pid, "-9"));
            }
            return args;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no such process");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// An actor that keeps crashing fails its job, with the reason.
#[test]
fn a_job_whose_actor_keeps_crashing_fails_with_the_reason() {
    let dir = temp_dir("crash");
    let serve = Serve::start_with(&dir, 1, None, &["--max-restarts", "0"]);
    let map = format!("{ROOT}/maps/home-21.map");
    let tasks = format!("{ROOT}/tasks/home-sequential-train.ltl");
    let out = mqmt(
        &[
            "submit", "--server", &serve.url, "--map", &map, "--tasks", &tasks, "--steps", "20000",
        ],
        None,
    );
    assert!(out.status.success(), "{}", text(&out));
    let job = common::job_id(&out);
    let killed = kill_an_actor_of(&job);
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    let shown = text(&out);
    assert_eq!(out.status.code(), Some(1), "{shown}");
    assert!(
        shown.contains(&format!("actor {killed} crashed 1 times")),
        "{shown}"
    );
    assert!(shown.contains("failed"), "{shown}");
}

/// Finds an actor process of `job` (by its command line) and kills it;
/// returns its index.
fn kill_an_actor_of(job: &str) -> u32 {
    let args = wait_for_process(
        |a| a.get(1).map(String::as_str) == Some("actor") && a.iter().any(|x| x.contains(job)),
        true,
    );
    let at = args.iter().position(|a| a == "--index").unwrap();
    args[at + 1].parse().unwrap()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A client interceptor that sends `token` when there is one.
fn bearer(
    token: Option<&str>,
) -> impl FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    let value: Option<tonic::metadata::MetadataValue<_>> =
        token.map(|t| format!("Bearer {t}").parse().unwrap());
    move |mut r: tonic::Request<()>| {
        if let Some(v) = &value {
            r.metadata_mut().insert("authorization", v.clone());
        }
        Ok(r)
    }
}

/// Calls every coordinator RPC on `ch`; returns each one's status code
/// (`Ok` as `Code::Ok`).
async fn coordinator_codes(ch: Channel, token: Option<&str>) -> Vec<(&'static str, tonic::Code)> {
    let mut c = CoordinatorClient::with_interceptor(ch, bearer(token));
    let code = |r: Result<tonic::Code, tonic::Status>| match r {
        Ok(c) => c,
        Err(s) => s.code(),
    };
    let id = "j-0000000000000000".to_string();
    let mut out = Vec::new();
    out.push((
        "SubmitJob",
        code(
            c.submit_job(SubmitJobRequest { spec: None })
                .await
                .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "GetJob",
        code(
            c.get_job(GetJobRequest { job_id: id.clone() })
                .await
                .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "ListJobs",
        code(
            c.list_jobs(ListJobsRequest { limit: 1 })
                .await
                .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "WatchJob",
        code(
            c.watch_job(WatchJobRequest {
                job_id: id.clone(),
                after_seq: 0,
                history_only: false,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "CancelJob",
        code(
            c.cancel_job(CancelJobRequest { job_id: id.clone() })
                .await
                .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "DownloadCheckpoint",
        code(
            c.download_checkpoint(DownloadCheckpointRequest {
                job_id: id.clone(),
                version: 0,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "RegisterWorker",
        code(
            c.register_worker(RegisterWorkerRequest {
                host: "t".into(),
                actor_slots: 1,
                role: WorkerRole::All as i32,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "Heartbeat",
        code(
            c.heartbeat(HeartbeatRequest {
                worker_id: "w-x".into(),
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "Assignments",
        code(
            c.assignments(AssignmentsRequest {
                worker_id: "w-x".into(),
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "Report",
        code(
            c.report(ReportRequest {
                job_id: id.clone(),
                kind: None,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "UploadCheckpoint",
        code(
            c.upload_checkpoint(tokio_stream::iter(Vec::<UploadCheckpointRequest>::new()))
                .await
                .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "Announce",
        code(
            c.announce(AnnounceRequest {
                job_id: id.clone(),
                worker_id: "w-x".into(),
                kind: "shard".into(),
                address: "127.0.0.1:1".into(),
                run: 0,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out.push((
        "Endpoints",
        code(
            c.endpoints(EndpointsRequest {
                job_id: id.clone(),
                worker_id: String::new(),
                run: 0,
            })
            .await
            .map(|_| tonic::Code::Ok),
        ),
    ));
    out
}

/// Health and reflection, on any of the servers.
async fn stock_codes(ch: Channel, token: Option<&str>) -> Vec<(&'static str, tonic::Code)> {
    let attach = bearer(token);
    let mut health =
        tonic_health::pb::health_client::HealthClient::with_interceptor(ch.clone(), attach.clone());
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::{ServerReflectionRequest, server_reflection_request};
    let mut refl = ServerReflectionClient::with_interceptor(ch, attach);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let r = match refl
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
    {
        Ok(mut s) => match s.get_mut().message().await {
            Ok(_) => tonic::Code::Ok,
            Err(e) => e.code(),
        },
        Err(e) => e.code(),
    };
    vec![
        (
            "Health.Check",
            h.map_or_else(|e| e.code(), |_| tonic::Code::Ok),
        ),
        ("ServerReflectionInfo", r),
    ]
}

async fn replay_codes(ch: Channel, token: Option<&str>) -> Vec<(&'static str, tonic::Code)> {
    let mut c = ReplayClient::with_interceptor(ch, bearer(token));
    let s = c.stats(ReplayStatsRequest {}).await;
    let n = c
        .sample(SampleRequest {
            newest: 1,
            ..SampleRequest::default()
        })
        .await;
    let i = c
        .insert(tokio_stream::iter(Vec::<InsertBatch>::new()))
        .await;
    vec![
        (
            "Replay.Stats",
            s.map_or_else(|e| e.code(), |_| tonic::Code::Ok),
        ),
        (
            "Replay.Sample",
            n.map_or_else(|e| e.code(), |_| tonic::Code::Ok),
        ),
        (
            "Replay.Insert",
            i.map_or_else(|e| e.code(), |_| tonic::Code::Ok),
        ),
    ]
}

async fn learner_codes(ch: Channel, token: Option<&str>) -> Vec<(&'static str, tonic::Code)> {
    let mut c = LearnerClient::with_interceptor(ch, bearer(token));
    let w = match c
        .watch_weights(WatchWeightsRequest { after_version: 0 })
        .await
    {
        // With the token, the first version of the weights arrives.
        Ok(mut s) => match s.get_mut().message().await {
            Ok(Some(chunk)) if chunk.version >= 1 && !chunk.data.is_empty() => tonic::Code::Ok,
            Ok(_) => tonic::Code::DataLoss,
            Err(e) => e.code(),
        },
        Err(e) => e.code(),
    };
    vec![("Learner.WatchWeights", w)]
}

fn all_refused(codes: &[(&str, tonic::Code)], how: &str) {
    for (rpc, code) in codes {
        assert_eq!(*code, tonic::Code::Unauthenticated, "{rpc} {how}");
    }
}

fn none_refused(codes: &[(&str, tonic::Code)]) {
    for (rpc, code) in codes {
        assert_ne!(*code, tonic::Code::Unauthenticated, "{rpc} with the token");
    }
}

#[test]
fn every_rpc_of_every_server_needs_the_token() {
    let dir = temp_dir("auth");
    let token_file = dir.join("token");
    let token = "right-token";
    std::fs::write(&token_file, format!("{token}\n")).unwrap();
    // A coordinator without workers: the job stays queued.
    let serve = Serve::start(&dir, 0, Some(&token_file));
    let rt = runtime();
    let coord = rt.block_on(async {
        tonic::transport::Endpoint::from_shared(serve.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap()
    });
    // A job, so that a learner has something to report to.
    let map_text = std::fs::read_to_string(format!("{ROOT}/maps/home-21.map")).unwrap();
    let tasks_text =
        std::fs::read_to_string(format!("{ROOT}/tasks/home-sequential-train.ltl")).unwrap();
    let spec = JobSpec {
        map_name: "home-21.map".into(),
        map_text,
        tasks_name: "home-sequential-train.ltl".into(),
        tasks_text,
        steps: 1000,
        ..JobSpec::default()
    };
    let job = rt.block_on(async {
        let mut c = CoordinatorClient::with_interceptor(coord.clone(), bearer(Some(token)));
        c.submit_job(SubmitJobRequest {
            spec: Some(spec.clone()),
        })
        .await
        .unwrap()
        .into_inner()
        .id
    });
    // A replay shard and a learner for it, as a worker would start them.
    let job_dir = dir.join("job");
    std::fs::create_dir_all(&job_dir).unwrap();
    use prost::Message;
    std::fs::write(job_dir.join("spec.pb"), spec.encode_to_vec()).unwrap();
    std::fs::write(job_dir.join("train.map"), &spec.map_text).unwrap();
    std::fs::write(job_dir.join("train.ltl"), &spec.tasks_text).unwrap();
    let start = |role: &[&str], ready: &Path| -> (Proc, String) {
        let mut child = Command::new(BIN)
            .args(role)
            .arg("--job-dir")
            .arg(&job_dir)
            .arg("--ready-file")
            .arg(ready)
            .arg("--token-file")
            .arg(&token_file)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let addr = wait_file(ready, &mut child);
        (Proc(child), format!("http://{addr}"))
    };
    let prefix = format!("{}job_", serve.prefix);
    let (_replay, replay_url) = start(
        &["replay", "--prefix", &prefix, "--service", "auth/test"],
        &dir.join("replay.addr"),
    );
    let (_learner, learner_url) = start(
        &[
            "learner",
            "--job",
            &job,
            "--server",
            &serve.url,
            "--replay",
            &replay_url,
        ],
        &dir.join("learner.addr"),
    );
    let connect = |url: &str| {
        rt.block_on(async {
            tonic::transport::Endpoint::from_shared(url.to_string())
                .unwrap()
                .connect()
                .await
                .unwrap()
        })
    };
    let (replay_ch, learner_ch) = (connect(&replay_url), connect(&learner_url));
    for (how, t) in [
        ("without a token", None),
        ("with a wrong token", Some("wrong")),
    ] {
        all_refused(&rt.block_on(coordinator_codes(coord.clone(), t)), how);
        all_refused(&rt.block_on(replay_codes(replay_ch.clone(), t)), how);
        all_refused(&rt.block_on(learner_codes(learner_ch.clone(), t)), how);
        for ch in [&coord, &replay_ch, &learner_ch] {
            all_refused(&rt.block_on(stock_codes(ch.clone(), t)), how);
        }
    }
    // Every RPC the proto declares was tried: the lists above are checked
    // against the service descriptors, so a new RPC cannot slip past.
    let mut tried: Vec<String> = rt
        .block_on(coordinator_codes(coord.clone(), None))
        .iter()
        .map(|(n, _)| format!("Coordinator.{n}"))
        .chain(
            rt.block_on(replay_codes(replay_ch.clone(), None))
                .iter()
                .chain(rt.block_on(learner_codes(learner_ch.clone(), None)).iter())
                .map(|(n, _)| n.to_string()),
        )
        .collect();
    tried.sort();
    let set =
        <prost_types::FileDescriptorSet as prost::Message>::decode(mqmt_proto::FILE_DESCRIPTOR_SET)
            .unwrap();
    let mut declared: Vec<String> = set
        .file
        .iter()
        .flat_map(|f| &f.service)
        .flat_map(|s| {
            s.method
                .iter()
                .map(move |m| format!("{}.{}", s.name(), m.name()))
        })
        .collect();
    declared.sort();
    assert_eq!(tried, declared);
    none_refused(&rt.block_on(coordinator_codes(coord.clone(), Some(token))));
    none_refused(&rt.block_on(replay_codes(replay_ch.clone(), Some(token))));
    let learner = rt.block_on(learner_codes(learner_ch.clone(), Some(token)));
    assert_eq!(learner[0].1, tonic::Code::Ok, "{learner:?}");
    for ch in [&coord, &replay_ch, &learner_ch] {
        let codes = rt.block_on(stock_codes(ch.clone(), Some(token)));
        assert!(
            codes.iter().all(|(_, c)| *c == tonic::Code::Ok),
            "{codes:?}"
        );
    }
    // Bad requests with the token are INVALID_ARGUMENT with a reason.
    let codes = rt.block_on(coordinator_codes(coord.clone(), Some(token)));
    let get = |name: &str| codes.iter().find(|(n, _)| *n == name).unwrap().1;
    assert_eq!(get("SubmitJob"), tonic::Code::InvalidArgument);
    assert_eq!(get("GetJob"), tonic::Code::NotFound);
    replay::shm::remove_shm(&prefix);
}

#[test]
fn a_python_client_generated_from_the_proto_works() {
    let dir = temp_dir("python");
    let serve = Serve::start(&dir, 0, None);
    let gen_dir = dir.join("gen");
    std::fs::create_dir_all(&gen_dir).unwrap();
    let out = Command::new("python3")
        .args(["-m", "grpc_tools.protoc", "-I"])
        .arg(format!("{ROOT}/proto"))
        .arg(format!("--python_out={}", gen_dir.display()))
        .arg(format!("--grpc_python_out={}", gen_dir.display()))
        .arg(format!("{ROOT}/proto/mqmt/v1/mqmt.proto"))
        .output()
        .expect("python3 with grpcio-tools (.ci/run installs it)");
    assert!(out.status.success(), "{}", text(&out));
    let map_text = std::fs::read_to_string(format!("{ROOT}/maps/home-21.map")).unwrap();
    let script = r#"
import sys, grpc
sys.path.insert(0, sys.argv[1])
from mqmt.v1 import mqmt_pb2 as pb, mqmt_pb2_grpc as rpc
stub = rpc.CoordinatorStub(grpc.insecure_channel(sys.argv[2].replace("http://", "")))
spec = pb.JobSpec(name="from-python", map_name="home-21.map", map_text=open(sys.argv[3]).read(),
                  tasks_name="t.ltl", tasks_text="serve: F(Kitchen & F Dinning_Room)\n", steps=500)
job = stub.SubmitJob(pb.SubmitJobRequest(spec=spec))
assert job.state == pb.JOB_STATE_QUEUED, job
listed = stub.ListJobs(pb.ListJobsRequest(limit=10))
assert [j.id for j in listed.jobs] == [job.id], listed
try:
    stub.SubmitJob(pb.SubmitJobRequest(spec=pb.JobSpec(map_text="x", tasks_text="bad: F (")))
    raise SystemExit("a bad spec was accepted")
except grpc.RpcError as e:
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
    print("refused:", e.details())
print(job.id)
"#;
    let map_path = format!("{ROOT}/maps/home-21.map");
    let _ = map_text;
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&gen_dir)
        .arg(&serve.url)
        .arg(&map_path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("j-"));
}

/// The last greedy test's mean normalised reward in a `metrics.csv`.
fn final_score(csv: &Path) -> f64 {
    last_value(csv, "mean_normalized")
}

/// The last row's value in `column` of a metrics CSV.
fn last_value(csv: &Path, column: &str) -> f64 {
    let text = std::fs::read_to_string(csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == column).unwrap();
    let last = text.lines().last().unwrap();
    last.split(',').nth(col).unwrap().parse().unwrap()
}

/// `mqmt train` on the local service computes what the in-process runner
/// does: at equal environment steps the two reach scores within 0.05, on a
/// setting where the untrained network (seed 0) scores far lower, so both
/// must really have learned.
#[test]
fn the_service_and_the_in_process_runner_reach_comparable_scores() {
    let dir = temp_dir("compare");
    let map = dir.join("room.map");
    std::fs::write(
        &map,
        "XXXXXXXXX\nXa......X\nX...A...X\nX.......X\nX......bX\nXXXXXXXXX\n",
    )
    .unwrap();
    let tasks = dir.join("room.ltl");
    std::fs::write(&tasks, "ab: F(a & F b)\nba: F(b & F a)\nb: F b\n").unwrap();
    // The planner's distances without routes, and unsigned weights: an
    // untrained network scores low, and 1,500 steps are enough to learn
    // (this compares the two runners; learning from sensor features is
    // tests/learning.rs's).
    let settings = "features = \"planner\"\nroutes = false\neval_every = 250\n[learner]\nlr = 1e-4\nadam_eps = 1.5e-4\n[learner.model]\nhead = \"gated\"\nhidden = [128, 128]\nsigned = false\n";
    let config = dir.join("room.toml");
    std::fs::write(&config, format!("learning_starts = 200\n{settings}")).unwrap();
    let untrained = dir.join("untrained.toml");
    std::fs::write(&untrained, format!("learning_starts = 100000\n{settings}")).unwrap();
    let (m, t) = (map.to_str().unwrap(), tasks.to_str().unwrap());
    // `mqmt train` on the room for `steps` with `config`, into `out`.
    let train = |extra: &[&str], steps: &str, config: &Path, out: &Path| {
        let output = Command::new(BIN)
            .arg("train")
            .args(extra)
            .args(["--map", m, "--tasks", t, "--steps", steps, "--config"])
            .arg(config)
            .arg("--out")
            .arg(out)
            .current_dir(&dir)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap();
        assert!(output.status.success(), "{}", text(&output));
    };
    let (before, inproc, service) = (
        dir.join("before"),
        dir.join("inprocess"),
        dir.join("service"),
    );
    train(&["--inprocess"], "250", &untrained, &before);
    train(&["--inprocess"], "1500", &config, &inproc);
    let adapt = ["--adapt-map", m, "--adapt-tasks", t, "--adapt-steps", "200"];
    train(
        &[&["--actors", "2"], &adapt[..]].concat(),
        "1500",
        &config,
        &service,
    );
    for f in [
        "checkpoint.safetensors",
        "metrics.csv",
        "curve.png",
        "report.md",
        "adapted.safetensors",
        "adapt-metrics.csv",
        "adapt-curve.png",
        "adapt-report.md",
    ] {
        assert!(service.join(f).exists(), "{f}");
    }
    let (zero, a, b) = (
        final_score(&before.join("metrics.csv")),
        final_score(&inproc.join("metrics.csv")),
        final_score(&service.join("metrics.csv")),
    );
    assert!(a - zero > 0.5, "in process: {zero} untrained → {a}");
    assert!((a - b).abs() <= 0.05, "in process {a}, service {b}");
    // The service's tests carry where training stood, as the in-process
    // runner's do: 1,300 updates after 200 steps of warm-up, a finite
    // loss, ε at its end value, a rate.
    let (updates, loss, epsilon, rate) = (
        last_value(&service.join("metrics.csv"), "updates"),
        last_value(&service.join("metrics.csv"), "loss"),
        last_value(&service.join("metrics.csv"), "epsilon"),
        last_value(&service.join("metrics.csv"), "updates_per_sec"),
    );
    assert!(
        updates >= 1000.0,
        "{updates} updates in the service's metrics"
    );
    assert!(loss.is_finite() && loss >= 0.0, "loss {loss}");
    assert!((0.0..1.0).contains(&epsilon), "ε {epsilon}");
    assert!(rate > 0.0, "{rate} updates/s");
    let report = std::fs::read_to_string(service.join("report.md")).unwrap();
    assert!(!report.contains("NaN"), "{report}");
    assert!(report.starts_with("# MQMT training run"), "{report}");
    assert!(report.contains("](curve.png)"), "{report}");
    // The adaptation's report is its own, with its own curve.
    let report = std::fs::read_to_string(service.join("adapt-report.md")).unwrap();
    assert!(report.starts_with("# MQMT adaptation run"), "{report}");
    assert!(report.contains("](adapt-curve.png)"), "{report}");
    // Adaptation counts its own updates, one per step after its warm-up.
    let adapt_updates = last_value(&service.join("adapt-metrics.csv"), "updates");
    assert!(
        (50.0..=200.0).contains(&adapt_updates),
        "{adapt_updates} adaptation updates in 200 steps"
    );
}

/// A port free now on loopback.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One sample of a scrape.
#[derive(Debug)]
struct Sample {
    name: String,
    labels: serde_json::Map<String, serde_json::Value>,
    value: f64,
}

/// `GET /metrics` at `addr`, parsed by the Python Prometheus client's
/// OpenMetrics parser (which refuses a malformed exposition).
fn scrape(addr: &str) -> Vec<Sample> {
    scrape_text(addr).1
}

/// [`scrape`], with the exposition's text.
fn scrape_text(addr: &str) -> (String, Vec<Sample>) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").unwrap();
    assert!(
        head.starts_with("HTTP/1.0 200") || head.starts_with("HTTP/1.1 200"),
        "{head}"
    );
    assert!(head.contains("application/openmetrics-text"), "{head}");
    let mut py = Command::new("python3")
        .arg(format!("{ROOT}/tests/py/prom_parse.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 with prometheus-client (.ci/run installs it)");
    py.stdin.take().unwrap().write_all(body.as_bytes()).unwrap();
    let out = py.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the parser refused the exposition: {}\n{body}",
        String::from_utf8_lossy(&out.stderr)
    );
    let samples = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            Sample {
                name: v["name"].as_str().unwrap().to_string(),
                labels: v["labels"].as_object().unwrap().clone(),
                value: v["value"].as_f64().unwrap(),
            }
        })
        .collect();
    (body.to_string(), samples)
}

/// The sum of `name`'s samples whose labels include `with`.
fn total(samples: &[Sample], name: &str, with: &[(&str, &str)]) -> f64 {
    samples
        .iter()
        .filter(|s| s.name == name)
        .filter(|s| {
            with.iter()
                .all(|(k, v)| s.labels.get(*k).and_then(|x| x.as_str()) == Some(*v))
        })
        .map(|s| s.value)
        .sum()
}

#[test]
fn a_job_on_the_local_service_exposes_prometheus_metrics() {
    let dir = temp_dir("metrics");
    let addr = format!("127.0.0.1:{}", free_port());
    let serve = Serve::start_with(&dir, 1, None, &["--metrics-listen", &addr]);
    let job = submit_home(&serve, &dir, 6000);
    let of_job = [("job_id", job.as_str())];
    let clock = Instant::now();
    let first = loop {
        let s = scrape(&addr);
        if total(&s, "mqmt_learner_updates_total", &of_job) > 0.0 {
            break s;
        }
        assert!(
            clock.elapsed() < Duration::from_secs(120),
            "no learner series: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    // The coordinator's, the worker's and every role's series, in one
    // exposition, with job and role labels.
    assert_eq!(total(&first, "mqmt_jobs", &[("state", "running")]), 1.0);
    assert_eq!(total(&first, "mqmt_coordinator_workers", &[]), 1.0);
    assert_eq!(
        total(&first, "mqmt_worker_jobs_running", &[("worker", "local-0")]),
        1.0
    );
    for role in ["learner", "replay", "actor"] {
        assert!(
            first.iter().any(
                |s| s.labels.get("role").and_then(|r| r.as_str()) == Some(role)
                    && s.labels.get("job_id").and_then(|j| j.as_str()) == Some(job.as_str())
            ),
            "no {role} series"
        );
    }
    std::thread::sleep(Duration::from_secs(3));
    let (exposition, second) = scrape_text(&addr);
    // Every series the Grafana dashboard plots is one the service exports.
    let dashboard = std::fs::read_to_string(format!("{ROOT}/deploy/grafana/mqmt.json")).unwrap();
    let mut plotted: Vec<&str> = dashboard
        .match_indices("mqmt_")
        .map(|(i, _)| {
            let rest = &dashboard[i..];
            let end = rest
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .unwrap_or(rest.len());
            &rest[..end]
        })
        .filter(|n| n.len() > "mqmt_".len() && *n != "mqmt_overview")
        .collect();
    plotted.sort();
    plotted.dedup();
    assert!(plotted.len() >= 10, "{plotted:?}");
    for name in plotted {
        let family = ["_total", "_bucket", "_count", "_sum"]
            .iter()
            .find_map(|s| name.strip_suffix(s))
            .unwrap_or(name);
        assert!(
            exposition.contains(&format!("# TYPE {family} ")),
            "the dashboard plots {name}, which no one exports"
        );
    }
    for name in [
        "mqmt_learner_updates_total",
        "mqmt_learner_batches_total",
        "mqmt_shard_transitions_in_total",
        "mqmt_shard_batches_served_total",
        "mqmt_actor_env_steps_total",
    ] {
        let (a, b) = (total(&first, name, &of_job), total(&second, name, &of_job));
        assert!(b > a, "{name} did not move: {a} then {b}");
    }
    assert!(total(&second, "mqmt_learner_weight_versions_total", &of_job) >= 1.0);
    assert!(total(&second, "mqmt_learner_broadcast_seconds_count", &of_job) >= 1.0);
    assert!(total(&second, "mqmt_shard_capacity", &of_job) > 0.0);
    let out = mqmt(&["watch", "--server", &serve.url, &job], None);
    assert!(out.status.success(), "{}", text(&out));
    // What the job's events say at its end, beside the last counts.
    let events = dir.join("events");
    download_events(&serve, &job, &events, None, None);
    let updates = last_value(&events.join("metrics.csv"), "updates");
    let clock = Instant::now();
    let last = loop {
        let s = scrape(&addr);
        if total(&s, "mqmt_jobs", &[("state", "succeeded")]) == 1.0
            && total(&s, "mqmt_learner_updates_total", &of_job) >= updates
        {
            break s;
        }
        assert!(
            clock.elapsed() < Duration::from_secs(8),
            "the end never showed: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(total(&last, "mqmt_jobs", &[("state", "running")]), 0.0);
    assert_eq!(total(&last, "mqmt_learner_updates_total", &of_job), updates);
    let inserted = total(&last, "mqmt_shard_transitions_in_total", &of_job);
    assert!(inserted >= 6000.0, "{inserted}");
    assert!(total(&last, "mqmt_actor_env_steps_total", &of_job) >= inserted);
}
