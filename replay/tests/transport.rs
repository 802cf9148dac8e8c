//! The actor → shard transport across real processes and real iceoryx2
//! shared memory: two actor processes publish numbered transitions, and the
//! shard receives every one exactly once, in order per actor, though its
//! queue is far smaller than what is sent and it drains slowly at first
//! (so the actors block and resume).
//!
//! The actors are this test binary run again as children (the
//! `publisher_child` test, which does nothing unless its environment says
//! so).

use std::process::Command;
use std::time::{Duration, Instant};

use replay::Transition;
use replay::shard::{Limiter, Ratio, Shard};
use replay::shm::{Backpressure, Channel, Receiver, Sender, cleanup_dead, remove_shm};

const N: u64 = 20_000;

fn sent(i: u64, actor: u32) -> Transition {
    Transition {
        episode: (i / 9) as u32,
        cell: i as u32,
        next_cell: actor,
        next_label: (i % 3) as u16,
        action: (i % 4) as u8,
        reward: i as f32,
        flags: Transition::flags(false, i % 9 == 8),
        ..Transition::default()
    }
}

#[test]
fn publisher_child() {
    let (Ok(prefix), Ok(actor)) = (
        std::env::var("MQMT_TEST_PREFIX"),
        std::env::var("MQMT_TEST_ACTOR"),
    ) else {
        return;
    };
    let actor: u32 = actor.parse().unwrap();
    let channel = Channel {
        prefix,
        service: "test/processes".into(),
    };
    let mut tx = Sender::new(
        &channel,
        actor,
        Backpressure::Block,
        Duration::from_secs(30),
    )
    .unwrap();
    for i in 0..N {
        tx.push(sent(i, actor)).unwrap();
    }
    tx.flush().unwrap();
}

/// Holds a shard's receiver and an actor's sender until killed (for
/// [`a_killed_process_leaves_nothing_once_cleaned_up`]).
#[test]
fn holder_child() {
    let Ok(prefix) = std::env::var("MQMT_TEST_HOLD") else {
        return;
    };
    let channel = Channel {
        prefix,
        service: "test/killed".into(),
    };
    let _rx = Receiver::new(&channel).unwrap();
    let mut tx = Sender::new(&channel, 0, Backpressure::Drop, Duration::from_secs(1)).unwrap();
    tx.push(sent(0, 0)).unwrap();
    tx.flush().unwrap();
    println!("holding");
    std::thread::sleep(Duration::from_secs(120));
}

/// Files of iceoryx2 under `prefix`, in `/dev/shm` and under its root
/// directory.
fn files_of(prefix: &str) -> Vec<String> {
    fn walk(dir: &std::path::Path, prefix: &str, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            if path.is_dir() {
                walk(&path, prefix, out);
            } else if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(path.display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(std::path::Path::new("/dev/shm"), prefix, &mut out);
    walk(std::path::Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out.sort();
    out
}

/// A process holding both ends of a service, `kill -9`ed, leaves its
/// node and the service behind; cleaning up the dead removes them, and a
/// new shard and actor meet on the same service name.
#[test]
fn a_killed_process_leaves_nothing_once_cleaned_up() {
    use std::io::BufRead;
    let prefix = format!("mqmtkill{}_", std::process::id());
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(&exe)
        .args([
            "--exact",
            "holder_child",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env("MQMT_TEST_HOLD", &prefix)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    assert!(
        lines.any(|l| l.is_ok_and(|l| l.contains("holding"))),
        "the child never held the service"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    let left = files_of(&prefix);
    assert!(
        left.iter().any(|f| f.contains("node")) && left.iter().any(|f| f.contains("service")),
        "a killed process leaves its node and service: {left:?}"
    );
    // The shard's node and the actor's.
    assert_eq!(cleanup_dead(&prefix).unwrap(), 2, "{left:?}");
    let after = files_of(&prefix);
    assert!(
        after
            .iter()
            .all(|f| !f.contains("node_monitor") && !f.contains(".service")),
        "left after cleaning up: {after:?} (before: {left:?})"
    );
    // The same service again, from scratch.
    let channel = Channel {
        prefix: prefix.clone(),
        service: "test/killed".into(),
    };
    let rx = Receiver::new(&channel).unwrap();
    let mut tx = Sender::new(&channel, 1, Backpressure::Block, Duration::from_secs(5)).unwrap();
    tx.push(sent(1, 1)).unwrap();
    tx.flush().unwrap();
    let mut got = 0;
    let start = Instant::now();
    while got == 0 && start.elapsed() < Duration::from_secs(5) {
        got = rx.drain(|_| {}).unwrap();
    }
    assert_eq!(got, 1);
    drop((tx, rx));
    assert_eq!(
        cleanup_dead(&prefix).unwrap(),
        0,
        "nothing dead once closed"
    );
    remove_shm(&prefix);
}

#[test]
fn two_actor_processes_arrive_exactly_once_in_order() {
    let prefix = format!("mqmtit{}_", std::process::id());
    let channel = Channel {
        prefix: prefix.clone(),
        service: "test/processes".into(),
    };
    let rx = Receiver::new(&channel).unwrap();
    let exe = std::env::current_exe().unwrap();
    let mut children: Vec<_> = (0..2)
        .map(|actor| {
            Command::new(&exe)
                .args([
                    "--exact",
                    "publisher_child",
                    "--nocapture",
                    "--test-threads",
                    "1",
                ])
                .env("MQMT_TEST_PREFIX", &prefix)
                .env("MQMT_TEST_ACTOR", actor.to_string())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut shard = Shard::new(
        (2 * N) as usize,
        Limiter {
            learning_starts: 1,
            ratio: Ratio::every(1),
            max_lead: u64::MAX / 4,
            total: 2 * N,
        },
    );
    let mut next = [0u64; 2];
    let start = Instant::now();
    while next.iter().any(|&n| n < N) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "stalled at {next:?}"
        );
        let got = rx
            .drain(|b| {
                for (seq, t) in b.transitions() {
                    let a = b.actor as usize;
                    // In order, and each exactly once.
                    assert_eq!(seq, next[a], "actor {a}");
                    assert_eq!(t, sent(next[a], b.actor));
                    next[a] += 1;
                    assert!(shard.insert(b.actor, seq, &t));
                }
            })
            .unwrap();
        if start.elapsed() < Duration::from_millis(500) {
            // A slow shard at first: the actors must wait, not drop.
            std::thread::sleep(Duration::from_millis(20));
        } else if got == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    for c in &mut children {
        assert!(c.wait().unwrap().success());
    }
    let s = shard.stats();
    assert_eq!((s.inserted, s.duplicates, s.lost), (2 * N, 0, 0));
    // Nothing more arrives.
    assert_eq!(rx.drain(|_| {}).unwrap(), 0);
    drop(rx);
    remove_shm(&prefix);
}
