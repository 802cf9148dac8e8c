//! A replay shard: the [`Ring`] of the in-process runner, fed by many
//! actors, with a rate limiter that keeps the in-process runner's ratio of
//! updates to environment steps whatever the speeds (as Reverb's
//! sample-to-insert limiter does).
//!
//! The in-process runner makes its first update after `learning_starts`
//! environment steps, then updates at the replay ratio: `batches` every
//! `per` steps ([`Ratio`], Reverb's samples per insert). The shard
//! lets the learner sample exactly that many batches for what it has
//! inserted ([`Limiter::due`]), and stops taking transitions once the
//! learner is more than `max_lead` batches behind, so the actors block
//! (their shared-memory queue fills) rather than run ahead.

use rustc_hash::FxHashMap as HashMap;

use rand::SeedableRng;

use crate::{BadLinks, Ring, Snapshot, Transition};

/// Why a replay cannot be taken back into a shard.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResumeError {
    /// Its links are broken.
    #[error(transparent)]
    Links(#[from] BadLinks),
    /// It holds more than the run had taken in.
    #[error("the replay to resume from holds {held} transitions, more than the {inserted} taken")]
    MoreThanTaken {
        /// Transitions it holds.
        held: usize,
        /// Transitions the run had taken in.
        inserted: u64,
    },
}

/// Batches per transition as a fraction: `batches` every `per`
/// transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ratio {
    /// Batches...
    pub batches: u64,
    /// ...per this many transitions.
    pub per: u64,
}

impl Ratio {
    /// One batch every `steps` transitions.
    pub fn every(steps: u64) -> Ratio {
        Ratio {
            batches: 1,
            per: steps.max(1),
        }
    }

    /// `batches` per `per`, in lowest terms.
    pub fn new(batches: u64, per: u64) -> Ratio {
        let (mut a, mut b) = (batches, per.max(1));
        while b != 0 {
            (a, b) = (b, a % b);
        }
        let g = a.max(1);
        Ratio {
            batches: batches / g,
            per: per.max(1) / g,
        }
    }

    /// Batches per transition.
    pub fn value(&self) -> f64 {
        self.batches as f64 / self.per.max(1) as f64
    }
}

/// The update schedule a shard enforces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limiter {
    /// Transitions before the first batch.
    pub learning_starts: u64,
    /// Batches per transition after that: the replay ratio.
    pub ratio: Ratio,
    /// Batches the learner may fall behind before inserts wait.
    pub max_lead: u64,
    /// The run's length: transitions beyond it are refused.
    pub total: u64,
}

impl Limiter {
    /// Batches due after `inserted` transitions: the in-process runner's
    /// update count at that step.
    pub fn due(&self, inserted: u64) -> u64 {
        if inserted < self.learning_starts.max(1) {
            0
        } else {
            (inserted - self.learning_starts.max(1) + 1) * self.ratio.batches
                / self.ratio.per.max(1)
        }
    }

    /// Whether one more transition may go in, `sampled` batches served.
    pub fn may_insert(&self, inserted: u64, sampled: u64) -> bool {
        inserted < self.total && self.due(inserted + 1) <= sampled + self.max_lead
    }

    /// Whether one more batch may be served.
    pub fn may_sample(&self, inserted: u64, sampled: u64) -> bool {
        sampled < self.due(inserted)
    }
}

/// What a shard has seen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    /// Transitions stored.
    pub inserted: u64,
    /// Batches served.
    pub sampled: u64,
    /// Transitions refused: past the run's length.
    pub dropped: u64,
    /// Transitions that arrived twice (the second is ignored).
    pub duplicates: u64,
    /// Transitions an actor numbered but that never arrived.
    pub lost: u64,
}

/// A replay shard.
pub struct Shard {
    ring: Ring,
    limiter: Limiter,
    stats: Stats,
    /// Per actor: the next sequence number expected.
    next: HashMap<u32, u64>,
}

impl Shard {
    /// An empty shard of `capacity` transitions.
    pub fn new(capacity: usize, limiter: Limiter) -> Shard {
        Shard {
            ring: Ring::new(capacity),
            limiter,
            stats: Stats::default(),
            next: HashMap::default(),
        }
    }

    /// A shard that goes on from a checkpoint: `snap` (cells and links,
    /// oldest first) back in its ring, `inserted` transitions counted as
    /// taken and `sampled` batches as served, so that the limiter's
    /// schedule continues where the run stopped.
    pub fn resume(
        capacity: usize,
        limiter: Limiter,
        snap: &Snapshot,
        inserted: u64,
        sampled: u64,
    ) -> Result<Shard, ResumeError> {
        if (snap.len() as u64) > inserted {
            return Err(ResumeError::MoreThanTaken {
                held: snap.len(),
                inserted,
            });
        }
        Ok(Shard {
            ring: Ring::restore(snap, capacity, |_| true)?,
            limiter,
            stats: Stats {
                inserted,
                sampled,
                ..Stats::default()
            },
            next: HashMap::default(),
        })
    }

    /// A learner says it has used only `used` of the batches served (it
    /// went on from a checkpoint, or its stream broke with batches in
    /// flight): they count as not served, so that many are due again.
    /// Never counts more as served; returns how many were given back.
    pub fn rewind(&mut self, used: u64) -> u64 {
        let back = self.stats.sampled.saturating_sub(used);
        self.stats.sampled -= back;
        back
    }

    /// Batches due for what has been taken in.
    pub fn due(&self) -> u64 {
        self.limiter.due(self.stats.inserted)
    }

    /// The counters.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// The ring (cells only).
    pub fn ring(&self) -> &Ring {
        &self.ring
    }

    /// Whether the limiter takes one more transition now.
    pub fn may_insert(&self) -> bool {
        self.limiter
            .may_insert(self.stats.inserted, self.stats.sampled)
    }

    /// Whether a batch is due now.
    pub fn may_sample(&self) -> bool {
        self.limiter
            .may_sample(self.stats.inserted, self.stats.sampled)
    }

    /// Whether every transition of the run is in (what comes after is
    /// dropped).
    pub fn full(&self) -> bool {
        self.stats.inserted >= self.limiter.total
    }

    /// Whether every transition of the run is in and every batch served.
    pub fn finished(&self) -> bool {
        self.stats.inserted >= self.limiter.total
            && self.stats.sampled >= self.limiter.due(self.limiter.total)
    }

    /// Stores `t` from `actor`. A transition seen before (a repeat, or
    /// older than the newest from its actor; a restarted actor sends under
    /// a new id) is a duplicate, one past the run's length is dropped, and
    /// a gap in an actor's numbers (batches it dropped) is counted as lost;
    /// returns whether it was stored.
    pub fn insert(&mut self, actor: u32, seq: u64, t: &Transition) -> bool {
        self.insert_all(actor, std::iter::once((seq, *t))) == 1
    }

    /// [`Shard::insert`] for each of `actor`'s numbered transitions `ts`, in
    /// order, looking the actor up once; returns how many were stored.
    pub fn insert_all(
        &mut self,
        actor: u32,
        ts: impl IntoIterator<Item = (u64, Transition)>,
    ) -> usize {
        let next = self.next.entry(actor).or_insert(0);
        let mut expect = *next;
        let mut stored = 0;
        for (seq, t) in ts {
            if seq < expect {
                self.stats.duplicates += 1;
                continue;
            }
            if self.stats.inserted >= self.limiter.total {
                self.stats.dropped += 1;
                continue;
            }
            self.stats.lost += seq - expect;
            expect = seq + 1;
            // Episodes are numbered per actor.
            self.ring
                .push_keyed(&t, u64::from(actor) << 40 | u64::from(t.episode), t.last());
            self.stats.inserted += 1;
            stored += 1;
        }
        *next = expect;
        stored
    }

    /// [`Shard::insert_all`] for a batch from the wire, in one stretch:
    /// its numbers follow one another, so what repeats, what is lost and
    /// what is past the run's length are counted once for the batch.
    pub fn insert_wire(&mut self, b: &crate::shm::WireBatch) -> usize {
        let items = &b.items[..(b.len as usize).min(crate::shm::BATCH)];
        let next = self.next.entry(b.actor).or_insert(0);
        let expect = *next;
        // Repeats: numbers below the one expected next.
        let repeats = expect.saturating_sub(b.first_seq).min(items.len() as u64) as usize;
        let fresh = &items[repeats..];
        let room = self.limiter.total.saturating_sub(self.stats.inserted);
        let stored = fresh.len().min(usize::try_from(room).unwrap_or(usize::MAX));
        self.stats.duplicates += repeats as u64;
        self.stats.dropped += (fresh.len() - stored) as u64;
        if stored > 0 {
            let first = b.first_seq + repeats as u64;
            self.stats.lost += first - expect;
            *next = first + stored as u64;
            // Episodes are numbered per actor.
            self.ring.extend(&fresh[..stored], u64::from(b.actor) << 40);
            self.stats.inserted += stored as u64;
        }
        stored
    }

    /// Samples a batch of `n` transitions with `history` steps of context
    /// each (see [`Ring::gather`]); `None` when no batch is due.
    pub fn sample(
        &mut self,
        rng: &mut rand::rngs::SmallRng,
        n: usize,
        history: usize,
    ) -> Option<(Snapshot, Vec<usize>)> {
        if !self.may_sample() || self.ring.is_empty() {
            return None;
        }
        let mut slots = Vec::with_capacity(n);
        self.ring.sample(rng, n, &mut slots);
        self.stats.sampled += 1;
        Some(self.ring.gather(&slots, history))
    }

    /// The newest `n` transitions with their links (the D_meta sample a
    /// checkpoint keeps).
    pub fn newest(&self, n: usize) -> Snapshot {
        self.ring.snapshot(n)
    }
}

/// A sampler's random source for stream `seed`.
pub fn sampler(seed: u64) -> rand::rngs::SmallRng {
    rand::rngs::SmallRng::seed_from_u64(seed ^ 0x5A3D)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Store;
    use crate::shm::{BATCH, WireBatch};
    use proptest::prelude::*;

    proptest! {
        /// A batch from the wire goes in as its transitions one by one
        /// would: the same ring (fields, numbers and episode links, across
        /// its wrap), the same counts of repeats, gaps and transitions
        /// past the run's length.
        #[test]
        fn a_wire_batch_goes_in_as_its_transitions_would(
            capacity in 1usize..40,
            total in 0u64..200,
            batches in prop::collection::vec((0u32..2, 0u64..5, 1usize..=BATCH, any::<u64>()), 0..12),
        ) {
            let limiter = Limiter { learning_starts: u64::MAX / 2, ratio: Ratio::every(1), max_lead: 1, total };
            let (mut by_one, mut by_batch) = (Shard::new(capacity, limiter), Shard::new(capacity, limiter));
            let mut sent = [0u64; 2];
            for (actor, back, len, bits) in batches {
                // Start up to 4 before where the actor got to (repeats)
                // or up to 4 after it (a gap).
                let first = (sent[actor as usize] + (bits % 5)).saturating_sub(back);
                let mut b = WireBatch::empty(actor);
                b.first_seq = first;
                b.len = len as u32;
                for (i, w) in b.items[..len].iter_mut().enumerate() {
                    let seq = first + i as u64;
                    *w = Transition {
                        episode: (seq / 7) as u32,
                        cell: seq as u32,
                        next_cell: (bits >> (i % 60)) as u32 & 0xff,
                        next_label: (bits >> 3) as u16,
                        action: (seq % 4) as u8,
                        reward: seq as f32 * 0.5,
                        subtask: actor,
                        root: (bits & 3) as u32,
                        flags: Transition::flags(bits >> (i % 64) & 1 == 1, seq % 7 == 6),
                    };
                }
                sent[actor as usize] = sent[actor as usize].max(first + len as u64);
                let one = by_one.insert_all(actor, b.transitions());
                prop_assert_eq!(by_batch.insert_wire(&b), one);
            }
            prop_assert_eq!(by_batch.stats(), by_one.stats());
            prop_assert_eq!(by_batch.ring().pushed(), by_one.ring().pushed());
            prop_assert_eq!(by_batch.newest(capacity), by_one.newest(capacity));
        }
    }

    fn sent(seq: u64) -> Transition {
        Transition {
            episode: (seq / 10) as u32,
            cell: seq as u32,
            next_cell: seq as u32 + 1,
            flags: Transition::flags(false, seq % 10 == 9),
            ..Transition::default()
        }
    }

    /// The limiter's schedule is the in-process runner's: its loop makes
    /// an update after every `every` steps once `learning_starts`
    /// have been taken.
    #[test]
    fn the_schedule_is_the_in_process_runners() {
        for (starts, every) in [(1000, 1), (5, 3), (0, 2), (1, 1)] {
            let l = Limiter {
                learning_starts: starts,
                ratio: Ratio::every(every),
                max_lead: 4,
                total: 5000,
            };
            let (mut owed, mut updates) = (0u64, 0u64);
            for step in 1..=3000u64 {
                if step >= starts {
                    owed += 1;
                    while owed >= every {
                        owed -= every;
                        updates += 1;
                    }
                }
                assert_eq!(
                    l.due(step),
                    updates,
                    "starts {starts} every {every} step {step}"
                );
            }
        }
    }

    /// At a ratio of b batches per p transitions, ⌊n · b / p⌋ are due
    /// after n transitions past the start: two a step, one every two, and
    /// three every four, exactly.
    #[test]
    fn a_replay_ratio_serves_its_batches_per_transition() {
        for (b, p) in [(2, 1), (1, 2), (3, 4), (1000, 1000), (500, 1000)] {
            let l = Limiter {
                learning_starts: 10,
                ratio: Ratio::new(b, p),
                max_lead: 4,
                total: 5000,
            };
            assert_eq!(l.due(9), 0);
            for n in [10u64, 11, 13, 1009] {
                assert_eq!(l.due(n), (n - 9) * b / p, "{b}/{p} at {n}");
            }
        }
        assert_eq!(Ratio::new(500, 1000), Ratio::new(1, 2));
        assert_eq!(Ratio::new(1000, 3000), Ratio::every(3));
        assert_eq!(Ratio::new(3, 4).value(), 0.75);
    }

    #[test]
    fn a_resumed_shard_holds_the_replay_and_goes_on_with_the_schedule() {
        let l = Limiter {
            learning_starts: 10,
            ratio: Ratio::every(1),
            max_lead: 3,
            total: 100,
        };
        let mut shard = Shard::new(40, l);
        for seq in 0..25 {
            shard.insert(2, seq, &sent(seq));
        }
        let snap = shard.newest(40);
        // 25 in, 12 batches served before the checkpoint.
        let mut back = Shard::resume(40, l, &snap, 25, 12).unwrap();
        assert_eq!(back.newest(40), snap, "the same transitions and links");
        let ring = back.ring();
        let last = ring.slot_of(24).unwrap();
        assert_eq!(
            ring.history(last, 9).count(),
            4,
            "an episode's history survives (seq 20..=24)"
        );
        // due(25) = 16: four more batches, then inserts wait on the lead.
        let mut rng = sampler(1);
        let served = std::iter::from_fn(|| back.sample(&mut rng, 4, 0)).count();
        assert_eq!(served, 4);
        assert_eq!(back.stats().inserted, 25);
        // A learner that used only 14 gets the other 2 again, and never
        // more than were served.
        assert_eq!(back.rewind(14), 2);
        assert_eq!(back.rewind(20), 0);
        assert_eq!(back.stats().sampled, 14);
        assert_eq!(back.due(), 16);
        assert_eq!(
            std::iter::from_fn(|| back.sample(&mut rng, 4, 0)).count(),
            2
        );
        // A restarted actor (new wire id) continues the count.
        assert!(back.insert(1 << 16 | 2, 0, &sent(0)));
        assert_eq!(back.stats().inserted, 26);
        assert_eq!(back.stats().lost, 0);
        // A snapshot of more than was taken, or with broken links, is
        // refused.
        let mut bad_links = snap.clone();
        bad_links.prev[3] = 7;
        assert!(Shard::resume(40, l, &bad_links, 25, 12).is_err());
        assert!(Shard::resume(40, l, &snap, 5, 0).is_err());
    }

    #[test]
    fn inserts_wait_for_a_slow_learner_and_stop_at_the_end() {
        let l = Limiter {
            learning_starts: 10,
            ratio: Ratio::every(1),
            max_lead: 3,
            total: 20,
        };
        let mut shard = Shard::new(100, l);
        let mut seq = 0;
        while shard.may_insert() {
            assert!(shard.insert(7, seq, &sent(seq)));
            seq += 1;
        }
        // Ten to start, then three batches' lead.
        assert_eq!(shard.stats().inserted, 12);
        let mut rng = sampler(1);
        let mut served = 0;
        while let Some((snap, rows)) = shard.sample(&mut rng, 4, 2) {
            assert_eq!(rows.len(), 4);
            assert!(!snap.is_empty());
            served += 1;
        }
        assert_eq!(served, 3);
        for _round in 0..100 {
            while shard.may_insert() {
                shard.insert(7, seq, &sent(seq));
                seq += 1;
            }
            while shard.sample(&mut rng, 4, 2).is_some() {}
        }
        assert_eq!(shard.stats().inserted, 20);
        assert_eq!(shard.stats().sampled, l.due(20));
        assert!(shard.finished());
        assert!(!shard.insert(7, seq, &sent(seq)), "past the run's length");
    }

    #[test]
    fn repeats_are_ignored_and_gaps_counted() {
        let l = Limiter {
            learning_starts: 1,
            ratio: Ratio::every(1),
            max_lead: 100,
            total: 100,
        };
        let mut shard = Shard::new(10, l);
        assert!(shard.insert(0, 0, &sent(0)));
        assert!(!shard.insert(0, 0, &sent(0)));
        assert!(shard.insert(0, 3, &sent(3)));
        assert!(!shard.insert(0, 2, &sent(2)));
        assert!(shard.insert(1, 0, &sent(0)));
        assert!(shard.insert(1, 1, &sent(1)));
        let s = shard.stats();
        assert_eq!((s.inserted, s.duplicates, s.lost, s.dropped), (4, 2, 2, 0));
    }
}
