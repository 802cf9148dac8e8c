//! How fast one replay shard takes transitions in from its actors over
//! iceoryx2: P publisher threads (each with its own iceoryx2 node, as an
//! actor process has) send M transitions each as fast as they can; one
//! receiver drains them into a `Shard`, as `mqmt replay` does.
//!
//!     cargo run --release -p replay --example ingest -- [P] [M]
//!
//! Prints transitions per second into the shard and the bytes per second
//! that is on the wire (28 bytes a transition). The figure in
//! docs/scaling.md comes from here.

use std::time::{Duration, Instant};

use replay::Transition;
use replay::shard::{Limiter, Ratio, Shard};
use replay::shm::{Backpressure, Channel, Receiver, Sender, remove_shm};

fn main() {
    let args: Vec<u64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("counts are whole numbers"))
        .collect();
    let publishers = args.first().copied().unwrap_or(2) as u32;
    let each = args.get(1).copied().unwrap_or(2_000_000);
    let prefix = format!("mqmtingest{}_", std::process::id());
    let channel = Channel {
        prefix: prefix.clone(),
        service: "bench/ingest".into(),
    };
    let total = each * publishers as u64;
    // No learner: nothing is ever due, so the limiter never holds inserts.
    let mut shard = Shard::new(
        1 << 20,
        Limiter {
            learning_starts: u64::MAX / 2,
            ratio: Ratio::every(1),
            max_lead: 1,
            total,
        },
    );
    let rx = Receiver::new(&channel).expect("a receiver");
    let start = Instant::now();
    let senders: Vec<_> = (0..publishers)
        .map(|p| {
            let channel = channel.clone();
            std::thread::spawn(move || {
                let mut tx = Sender::new(&channel, p, Backpressure::Block, Duration::from_secs(60))
                    .expect("a sender");
                for i in 0..each {
                    tx.push(Transition::numbered(i)).expect("sending");
                }
                tx.flush().expect("flushing");
            })
        })
        .collect();
    while shard.stats().inserted < total {
        let took = rx
            .drain(|b| {
                shard.insert_wire(b);
            })
            .expect("draining");
        if took == 0 {
            std::thread::yield_now();
        }
        assert!(start.elapsed() < Duration::from_secs(600), "stalled");
    }
    let secs = start.elapsed().as_secs_f64();
    for s in senders {
        s.join().expect("a sender thread");
    }
    let s = shard.stats();
    assert_eq!(s.duplicates + s.lost, 0, "{s:?}");
    let rate = total as f64 / secs;
    println!(
        "{publishers} publishers x {each}: {total} transitions in {secs:.2} s: {rate:.0} transitions/s into one shard ({:.1} MB/s of 28-byte transitions)",
        rate * 28.0 / 1e6
    );
    remove_shm(&prefix);
}
