//! Three hosts on one machine, built from Linux network namespaces joined
//! by veth pairs to a bridge: host A runs the coordinator and a learner
//! worker, hosts B and C each run a rollout worker (a replay shard and two
//! actors). A job submitted to A completes over real TCP between the
//! namespaces; the learner samples both shards; the learner's weights reach
//! all four actors. Mid-job host B's shard is killed: the learner goes on
//! with C, B's worker starts the shard again on the same port, B's actors'
//! publishers find it, and the learner reconnects. C's actors run as a
//! pod's actor containers would: processes of their own following the
//! slots C's worker publishes (`mqmt actor --follow`). Two thirds in, the
//! learner is killed: its worker starts it again from its newest
//! checkpoint. A second job's learner worker is then killed: the job is
//! requeued, and its next run, on a second learner worker with new shards,
//! goes on from the checkpoint the first run uploaded.
//!
//! Needs root (`ip netns`), as CI has. Without it the test fails, saying so,
//! unless `MQMT_SKIP_NETNS=1` asks to skip it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_mqmt");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The namespaces and the processes in them, torn down on drop (a failed
/// assertion included).
struct Net {
    tag: String,
    hosts: Vec<String>,
    procs: Vec<Child>,
}

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().expect("running ip");
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Net {
    /// Hosts `a`, `b`, `c` at 10.231.0.1–3, on a bridge in a fourth
    /// namespace (nothing touches the machine's own network).
    fn build() -> Net {
        remove_stale();
        let tag = format!("mqmt{}", std::process::id());
        let mut net = Net {
            tag: tag.clone(),
            hosts: Vec::new(),
            procs: Vec::new(),
        };
        let switch = format!("{tag}-sw");
        ip(&["netns", "add", &switch]);
        net.hosts.push(switch.clone());
        ip(&["-n", &switch, "link", "add", "br0", "type", "bridge"]);
        ip(&["-n", &switch, "link", "set", "br0", "up"]);
        for (i, h) in ["a", "b", "c"].iter().enumerate() {
            let ns = net.ns(h);
            ip(&["netns", "add", &ns]);
            net.hosts.push(ns.clone());
            let port = format!("p{h}");
            ip(&[
                "link", "add", "eth0", "netns", &ns, "type", "veth", "peer", "name", &port,
                "netns", &switch,
            ]);
            ip(&["-n", &switch, "link", "set", &port, "master", "br0"]);
            ip(&["-n", &switch, "link", "set", &port, "up"]);
            let addr = format!("10.231.0.{}/24", i + 1);
            ip(&["-n", &ns, "addr", "add", &addr, "dev", "eth0"]);
            ip(&["-n", &ns, "link", "set", "eth0", "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
        }
        net
    }

    fn ns(&self, host: &str) -> String {
        format!("{}-{host}", self.tag)
    }

    fn command(&self, host: &str, args: &[&str]) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.ns(host), BIN])
            .args(args)
            .env_remove("MQMT_TOKEN");
        cmd
    }

    fn spawn(&mut self, host: &str, args: &[&str], log: &Path) {
        let file = std::fs::File::create(log).unwrap();
        let child = self
            .command(host, args)
            .stdin(Stdio::null())
            .stdout(file.try_clone().unwrap())
            .stderr(file)
            .spawn()
            .unwrap();
        self.procs.push(child);
    }

    fn run(&self, host: &str, args: &[&str]) -> Output {
        self.command(host, args).output().unwrap()
    }
}

/// Namespaces left by an earlier run of this test that was killed before
/// it could clean up (its process is gone).
fn remove_stale() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(pid) = name
            .strip_prefix("mqmt")
            .and_then(|r| r.split('-').next())
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = Command::new("ip").args(["netns", "del", name]).status();
        }
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for p in &mut self.procs {
            let _ = p.kill();
            let _ = p.wait();
        }
        // The roles' children exit with their parents.
        std::thread::sleep(Duration::from_millis(1500));
        for ns in &self.hosts {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        for h in ["b", "c"] {
            replay::shm::remove_shm(&format!("{}{h}_", self.tag));
        }
    }
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn job_state(net: &Net, server: &str) -> serde_json::Value {
    let out = net.run("a", &["jobs", "--server", server, "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    jobs[0].clone()
}

/// Lines of a file (empty when it is missing).
fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn a_job_runs_across_three_hosts_and_survives_its_shard_learner_and_worker_dying() {
    if !common::is_root() {
        if std::env::var("MQMT_SKIP_NETNS").is_ok_and(|v| v == "1") {
            eprintln!("skipped: not root, and MQMT_SKIP_NETNS=1");
            return;
        }
        panic!("this test builds network namespaces and needs root (MQMT_SKIP_NETNS=1 skips it)");
    }
    let dir = std::env::temp_dir().join(format!("mqmt-hosts-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let work = |h: &str| -> PathBuf { dir.join(format!("work-{h}")) };
    let mut net = Net::build();
    let server = "http://10.231.0.1:50051";
    let data = dir.join("data").display().to_string();
    net.spawn(
        "a",
        &[
            "serve",
            "--listen",
            "10.231.0.1:50051",
            "--data",
            &data,
            "--local-workers",
            "0",
            // The hosts are namespaces of this machine: no token here.
            "--insecure",
        ],
        &dir.join("serve.log"),
    );
    // A learner worker on host A, as `name`, its learner on `port`.
    let learner_worker = |net: &mut Net, name: &str, port: &str| {
        let work = work(name).display().to_string();
        let host = format!("host-{name}");
        net.spawn(
            "a",
            &[
                "worker",
                "--role",
                "learner",
                "--server",
                server,
                "--advertise",
                "10.231.0.1",
                "--insecure",
                "--learner-port",
                port,
                "--work",
                &work,
                "--host",
                &host,
            ],
            &dir.join(format!("worker-{name}.log")),
        );
    };
    learner_worker(&mut net, "a", "0");
    // Host C's actors run as containers of a pod would: processes of their
    // own that follow the slots its worker publishes.
    let slots = dir.join("slots-c").display().to_string();
    for slot in ["0", "1"] {
        net.spawn(
            "c",
            &["actor", "--follow", &slots, "--slot", slot],
            &dir.join(format!("follower-{slot}.log")),
        );
    }
    for (h, addr) in [("b", "10.231.0.2"), ("c", "10.231.0.3")] {
        let prefix = format!("{}{h}_", net.tag);
        let mut args = vec![];
        if h == "c" {
            args = vec!["--external-actors", &slots];
        }
        net.spawn(
            h,
            &[
                "worker",
                "--role",
                "rollout",
                "--server",
                server,
                "--advertise",
                addr,
                "--insecure",
                "--shard-port",
                "50061",
                "--actors",
                "2",
                "--prefix",
                &prefix,
                "--work",
                &work(h).display().to_string(),
                "--host",
                &format!("host-{h}"),
            ]
            .into_iter()
            .chain(args)
            .collect::<Vec<_>>(),
            &dir.join(format!("worker-{h}.log")),
        );
    }
    let config = dir.join("job.toml");
    // One update per 4 steps keeps the test short on CI's two cores.
    std::fs::write(
        &config,
        "learning_starts = 400\ntrain_every = 4\neval_every = 1000\ncheckpoint_every = 100\n",
    )
    .unwrap();
    let map = format!("{ROOT}/maps/home-21.map");
    let tasks = format!("{ROOT}/tasks/home-sequential-train.ltl");
    // The coordinator may still be starting.
    let submit = [
        "submit",
        "--server",
        server,
        "--map",
        &map,
        "--tasks",
        &tasks,
        "--steps",
        "4000",
        "--rollout-hosts",
        "2",
        "--config",
        config.to_str().unwrap(),
    ];
    let start = Instant::now();
    let out = loop {
        let out = net.run("a", &submit);
        if out.status.success() || start.elapsed() > Duration::from_secs(30) {
            break out;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(out.status.success(), "{}", text(&out));
    let job = common::job_id(&out);
    // Waits until the job has taken `steps` transitions in.
    let reach = |steps: u64, what: &str| {
        let start = Instant::now();
        loop {
            let j = job_state(&net, server);
            assert!(
                j["state"] == "running" || j["state"] == "queued",
                "the job ended before {what}: {j}"
            );
            if j["env_steps"].as_u64().unwrap_or(0) >= steps {
                return j;
            }
            assert!(
                start.elapsed() < Duration::from_secs(300),
                "the job is not progressing: {j}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    // A third of the way in, kill host B's shard.
    let b_work = work("b").display().to_string();
    reach(1500, "the shard was killed");
    let shard = common::processes(|a| {
        a.get(1).map(String::as_str) == Some("replay") && a.iter().any(|x| x.contains(&b_work))
    });
    assert_eq!(shard.len(), 1, "host B's shard: {shard:?}");
    assert!(common::signal(shard[0].0, "-9"));
    // Two thirds of the way in, kill the learner on host A.
    let before = reach(2700, "the learner was killed")["updates"]
        .as_u64()
        .unwrap_or(0);
    let learner = common::processes(|a| {
        a.get(1).map(String::as_str) == Some("learner") && a.iter().any(|x| x.contains(&job))
    });
    assert_eq!(learner.len(), 1, "the learner: {learner:?}");
    assert!(common::signal(learner[0].0, "-9"));
    let out = net.run("a", &["watch", "--server", server, &job]);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    assert!(shown.contains("succeeded"), "{shown}");
    // The learner sampled both shards, over the namespaces' network.
    for addr in ["10.231.0.2:50061", "10.231.0.3:50061"] {
        let line = shown
            .lines()
            .find(|l| l.contains("learner: sampled") && l.contains(addr))
            .unwrap_or_else(|| panic!("no sampling from {addr}: {shown}"));
        let batches: u64 = line
            .split("sampled ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap();
        assert!(batches > 50, "{line}");
    }
    // B's worker said what happened and started the shard again, and its
    // actors' transitions reached the new one.
    assert!(
        shown.contains("rollout 0 (host-b): its replay shard died")
            || shown.contains("rollout 1 (host-b): its replay shard died"),
        "{shown}"
    );
    let b_job = work("b").join(&job);
    assert!(b_job.join("replay.1.log").exists(), "no second shard on B");
    // A's worker started the learner again from its newest checkpoint, at
    // most one checkpoint interval (100 updates) behind, on the same port:
    // the actors' weight streams found it, and the shards gave back the
    // batches it had not used.
    let went_on = shown
        .lines()
        .find(|l| l.contains("the learner exited with signal: 9"))
        .unwrap_or_else(|| panic!("no learner death in the events: {shown}"));
    let at = common::went_on_from(went_on)
        .filter(|&u| u > 0)
        .unwrap_or_else(|| panic!("not from a checkpoint: {went_on}"));
    assert!(
        before.saturating_sub(at) <= 100,
        "{before} updates, went on from {at}: {went_on}"
    );
    assert!(
        shown.contains("learner: resumed from the checkpoint at"),
        "{shown}"
    );
    for line in shown
        .lines()
        .filter(|l| l.contains("learner") || l.contains("died"))
    {
        eprintln!("{line}");
    }
    // The rollout hosts report their shards' counts as they leave the
    // finished job: read the history again until B's is there.
    let start = Instant::now();
    let took: u64 = loop {
        let out = net.run("a", &["watch", "--server", server, &job]);
        let shown = text(&out);
        let took = shown
            .lines()
            .find(|l| l.contains("(host-b): its replay shard took in"))
            .and_then(|l| l.split("took in ").nth(1))
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok());
        if let Some(n) = took {
            break n;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no count from B's second shard: {shown}"
        );
        std::thread::sleep(Duration::from_millis(300));
    };
    assert!(took > 0, "B's actors never reached the restarted shard");
    // The weights reached all four actors, and kept coming.
    for h in ["b", "c"] {
        for i in 0..2 {
            let applied = lines(&work(h).join(&job).join(format!("actor-{i}.latency")));
            assert!(
                applied.len() >= 2,
                "host {h} actor {i} applied {} weight versions",
                applied.len()
            );
        }
    }
    let j = job_state(&net, server);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert!(j["env_steps"].as_u64().unwrap_or(0) >= 4000, "{j}");
    // A second job, whose learner's worker is killed once it has uploaded
    // a checkpoint: the coordinator requeues the job, a second learner
    // worker takes its next run, which goes on from that checkpoint with
    // the rollout hosts' new shards, and the job succeeds.
    learner_worker(&mut net, "a2", "50071");
    let out = net.run("a", &submit);
    assert!(out.status.success(), "{}", text(&out));
    let second = common::job_id(&out);
    let start = Instant::now();
    loop {
        let j = job_state(&net, server);
        assert_eq!(j["id"], second.as_str(), "{j}");
        assert_eq!(j["state"], "running", "{j}");
        if j["env_steps"].as_u64().unwrap_or(0) >= 2000 && j["checkpoints"][0].is_object() {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "{j}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let learner = common::processes(|a| {
        a.get(1).map(String::as_str) == Some("learner") && a.iter().any(|x| x.contains(&second))
    });
    assert_eq!(learner.len(), 1, "the learner: {learner:?}");
    let stat = std::fs::read_to_string(format!("/proc/{}/stat", learner[0].0)).unwrap();
    let worker = stat
        .rsplit(')')
        .next()
        .and_then(|r| r.split_whitespace().nth(1))
        .unwrap()
        .to_string();
    assert!(common::signal(&worker, "-9"));
    let out = net.run("a", &["watch", "--server", server, &second]);
    let shown = text(&out);
    assert!(out.status.success(), "{shown}");
    for line in shown
        .lines()
        .filter(|l| l.contains("queued") || l.contains("learner:"))
    {
        eprintln!("{line}");
    }
    // Its assignment stream broke ("went away"), or its heartbeats
    // stopped ("was lost"), whichever the coordinator saw first.
    assert!(shown.contains("queued (its worker w"), "{shown}");
    assert!(
        shown.contains("learner: resumed from the checkpoint at"),
        "{shown}"
    );
    let j = job_state(&net, server);
    assert_eq!(j["state"], "succeeded", "{j}");
    assert!(j["env_steps"].as_u64().unwrap_or(0) >= 4000, "{j}");
    drop(net);
    // Nothing is left behind.
    let left = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let tag = format!("mqmt{}", std::process::id());
    assert!(
        !String::from_utf8_lossy(&left.stdout).contains(&tag),
        "namespaces left behind"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
