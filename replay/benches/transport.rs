//! A shard's ingest over iceoryx2, with criterion's statistics: one
//! publisher thread (its own iceoryx2 node, as an actor process has) sends
//! 65,536 transitions per iteration; the receiver drains them into a
//! `Shard`, as `mqmt replay` does. `mqmt bench` measures the same path
//! between processes, next to gRPC.

#![allow(missing_docs)]

use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use replay::Transition;
use replay::shard::{Limiter, Ratio, Shard};
use replay::shm::{Backpressure, Channel, Receiver, Sender, remove_shm};

const PER_ITER: u64 = 65_536;

fn ingest(c: &mut Criterion) {
    let prefix = format!("mqmtcrit{}_", std::process::id());
    let channel = Channel {
        prefix: prefix.clone(),
        service: "bench/criterion".into(),
    };
    let rx = Receiver::new(&channel).unwrap();
    let mut shard = Shard::new(
        1 << 20,
        Limiter {
            learning_starts: u64::MAX / 2,
            ratio: Ratio::every(1),
            max_lead: 1,
            total: u64::MAX / 4,
        },
    );
    // The publisher runs for the whole benchmark, one burst per request.
    let (go, bursts) = std::sync::mpsc::channel::<u64>();
    let publisher = {
        let channel = channel.clone();
        std::thread::spawn(move || {
            let mut tx =
                Sender::new(&channel, 0, Backpressure::Block, Duration::from_secs(60)).unwrap();
            let mut next = 0u64;
            while let Ok(n) = bursts.recv() {
                for _ in 0..n {
                    tx.push(Transition::numbered(next)).unwrap();
                    next += 1;
                }
                tx.flush().unwrap();
            }
        })
    };
    let mut group = c.benchmark_group("shard_ingest");
    group.throughput(Throughput::Elements(PER_ITER));
    group.bench_function("iceoryx2_1_publisher", |b| {
        b.iter(|| {
            let target = shard.stats().inserted + PER_ITER;
            go.send(PER_ITER).unwrap();
            while shard.stats().inserted < target {
                let took = rx
                    .drain(|batch| {
                        shard.insert_wire(batch);
                    })
                    .unwrap();
                if took == 0 {
                    std::thread::yield_now();
                }
            }
        })
    });
    group.finish();
    drop(go);
    publisher.join().unwrap();
    assert_eq!(shard.stats().duplicates + shard.stats().lost, 0);
    remove_shm(&prefix);
}

criterion_group!(benches, ingest);
criterion_main!(benches);
