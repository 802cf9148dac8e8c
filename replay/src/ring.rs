//! The replay ring and the snapshots taken out of it.

use rand::RngExt;
use rustc_hash::FxHashMap as HashMap;

use crate::{Store, Transition};

const NONE: u64 = u64::MAX;

/// A snapshot with a link per transition missing, or a link to one not
/// before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the replay snapshot's links do not agree")]
pub struct BadLinks;

/// A fixed-capacity ring of transitions; the oldest is overwritten.
#[derive(Clone, Debug)]
pub struct Ring {
    capacity: usize,
    items: Vec<Transition>,
    /// The sequence number held by each slot.
    seq: Vec<u64>,
    /// The sequence number of the same episode's previous transition.
    prev: Vec<u64>,
    /// Episodes still being written: their last sequence number (but for
    /// `hot`'s).
    open: HashMap<u64, u64>,
    /// The episode written last and its last sequence number, if it is
    /// still open: an actor's batch continues one episode for many
    /// transitions, so most pushes touch no map.
    hot: Option<(u64, u64)>,
    next_seq: u64,
    /// The slot `next_seq` goes to (`next_seq % capacity`, kept rather
    /// than divided for on every push).
    next_slot: usize,
}

impl Ring {
    /// An empty ring of `capacity` transitions.
    pub fn new(capacity: usize) -> Ring {
        assert!(capacity > 0, "a ring needs room for one transition");
        Ring {
            capacity,
            items: vec![Transition::default(); capacity],
            seq: vec![NONE; capacity],
            prev: vec![NONE; capacity],
            open: HashMap::default(),
            hot: None,
            next_seq: 0,
            next_slot: 0,
        }
    }

    /// How many transitions it holds.
    pub fn len(&self) -> usize {
        (self.next_seq as usize).min(self.capacity)
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.next_seq == 0
    }

    /// The most it holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions pushed since creation (the next sequence number).
    pub fn pushed(&self) -> u64 {
        self.next_seq
    }

    /// Stores a transition of episode `t.episode`, overwriting the oldest
    /// when full; returns its sequence number.
    #[inline]
    pub fn push(&mut self, t: &Transition) -> u64 {
        self.push_keyed(t, u64::from(t.episode), t.last())
    }

    /// [`Ring::push`] into the episode keyed `episode`, which ends with it
    /// when `last`.
    #[inline]
    pub(crate) fn push_keyed(&mut self, t: &Transition, episode: u64, last: bool) -> u64 {
        let seq = self.next_seq;
        self.next_seq += 1;
        let slot = self.next_slot;
        self.next_slot = if slot + 1 == self.capacity {
            0
        } else {
            slot + 1
        };
        self.items[slot] = *t;
        self.seq[slot] = seq;
        self.prev[slot] = self.link(episode, last, seq);
        seq
    }

    /// The sequence number before `seq` in its `episode` (or [`NONE`]),
    /// noting `seq` as the episode's newest unless it is the `last`.
    #[inline]
    fn link(&mut self, episode: u64, last: bool, seq: u64) -> u64 {
        let prev = match self.hot {
            Some((hot, newest)) if hot == episode => newest,
            _ => {
                if let Some((hot, newest)) = self.hot.take() {
                    self.open.insert(hot, newest);
                }
                self.open.remove(&episode).unwrap_or(NONE)
            }
        };
        self.hot = (!last).then_some((episode, seq));
        prev
    }

    /// [`Ring::push`] for each of `ts`, episodes keyed
    /// `episode_base | t.episode`, copied over each stretch of slots that
    /// does not wrap: one transition at a time was half of a shard's
    /// intake.
    pub fn extend(&mut self, ts: &[Transition], episode_base: u64) {
        let mut ts = ts;
        while !ts.is_empty() {
            let from = self.next_slot;
            let n = ts.len().min(self.capacity - from);
            let (run, rest) = ts.split_at(n);
            let to = from + n;
            let seq0 = self.next_seq;
            self.items[from..to].copy_from_slice(run);
            for (i, t) in run.iter().enumerate() {
                let seq = seq0 + i as u64;
                self.seq[from + i] = seq;
                let episode = episode_base | u64::from(t.episode);
                self.prev[from + i] = self.link(episode, t.last(), seq);
            }
            self.next_seq += n as u64;
            self.next_slot = if to == self.capacity { 0 } else { to };
            ts = rest;
        }
    }

    /// The slot holding sequence number `seq`, if it is still stored.
    pub fn slot_of(&self, seq: u64) -> Option<usize> {
        let slot = (seq % self.capacity as u64) as usize;
        (seq != NONE && self.seq[slot] == seq).then_some(slot)
    }

    /// `n` slots drawn uniformly (with replacement) from what is stored.
    pub fn sample(&self, rng: &mut impl rand::Rng, n: usize, out: &mut Vec<usize>) {
        out.clear();
        let len = self.len();
        if len == 0 {
            return;
        }
        out.extend((0..n).map(|_| rng.random_range(0..len)));
    }

    /// The sequence number in a slot.
    pub fn seq(&self, slot: usize) -> u64 {
        self.seq[slot]
    }

    /// The newest `n` transitions (or all it holds), oldest first, with
    /// their episode links: what a checkpoint keeps of the training replay.
    pub fn snapshot(&self, n: usize) -> Snapshot {
        let n = n.min(self.len());
        let first = self.next_seq - n as u64;
        let mut out = Snapshot::with_capacity(n);
        for seq in first..self.next_seq {
            let slot = self
                .slot_of(seq)
                .expect("the newest transitions are stored");
            let prev = self.prev[slot];
            let prev = if prev != NONE && prev >= first {
                (prev - first) as i64
            } else {
                -1
            };
            out.items.push(self.items[slot]);
            out.prev.push(prev);
        }
        out
    }

    /// The transitions in `slots` together with up to `history` earlier
    /// ones of each's episode (the context the update rebuilds), as a
    /// snapshot in the order they were stored, and each of `slots`' index
    /// in it: the snapshot gives the same histories, so a learner in
    /// another process lays out the same batch.
    pub fn gather(&self, slots: &[usize], history: usize) -> (Snapshot, Vec<usize>) {
        let mut needed: Vec<u64> = Vec::with_capacity(slots.len() * (history + 1));
        for &slot in slots {
            needed.push(self.seq[slot]);
            needed.extend(self.history(slot, history).map(|s| self.seq[s]));
        }
        needed.sort_unstable();
        needed.dedup();
        let row_of = |seq: u64| needed.binary_search(&seq).ok();
        let mut out = Snapshot::with_capacity(needed.len());
        for &seq in &needed {
            let slot = self.slot_of(seq).expect("a gathered transition is stored");
            let prev = self.prev[slot];
            let prev = match self.slot_of(prev) {
                Some(_) => row_of(prev).map_or(-1, |r| r as i64),
                None => -1,
            };
            out.items.push(self.items[slot]);
            out.prev.push(prev);
        }
        let rows = slots
            .iter()
            .map(|&s| row_of(self.seq[s]).expect("a sampled transition is gathered"))
            .collect();
        (out, rows)
    }

    /// A ring holding a snapshot's transitions, with the same histories;
    /// `keep` picks which to hold (by index), and a history stops at one
    /// left out. Fails on a snapshot whose links are not to earlier rows.
    pub fn from_snapshot(snap: &Snapshot, keep: impl Fn(usize) -> bool) -> Result<Ring, BadLinks> {
        Ring::restore(snap, snap.len().max(1), keep)
    }

    /// [`Ring::from_snapshot`] into a ring of `capacity` (the newest
    /// transitions when it is smaller than the snapshot): a replay taken
    /// back from a checkpoint, to go on filling.
    pub fn restore(
        snap: &Snapshot,
        capacity: usize,
        keep: impl Fn(usize) -> bool,
    ) -> Result<Ring, BadLinks> {
        snap.check()?;
        let n = snap.len();
        // An episode per chain of links: a transition continues the episode
        // of its predecessor, and one whose successor is missing ends it.
        let mut has_next = vec![false; n];
        for &p in &snap.prev {
            if p >= 0 {
                has_next[p as usize] = true;
            }
        }
        let mut episode = vec![0u64; n];
        let mut ring = Ring::new(capacity.max(1));
        let mut next_episode = 0;
        for i in 0..n {
            let p = snap.prev[i];
            episode[i] = if p >= 0 && keep(p as usize) {
                episode[p as usize]
            } else {
                next_episode += 1;
                next_episode
            };
            if !keep(i) {
                continue;
            }
            ring.push_keyed(&snap.items[i], episode[i], !has_next[i]);
        }
        Ok(ring)
    }
}

impl Store for Ring {
    #[inline]
    fn get(&self, slot: usize) -> &Transition {
        &self.items[slot]
    }

    #[inline]
    fn prev(&self, slot: usize) -> Option<usize> {
        self.slot_of(self.prev[slot])
    }
}

/// Transitions taken out of a ring in order, with each one's predecessor
/// in the same episode (an index into these, or −1).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    /// The transitions.
    pub items: Vec<Transition>,
    /// The previous transition of the same episode, or −1.
    pub prev: Vec<i64>,
}

impl Snapshot {
    /// An empty snapshot with room for `n`.
    pub fn with_capacity(n: usize) -> Snapshot {
        Snapshot {
            items: Vec::with_capacity(n),
            prev: Vec::with_capacity(n),
        }
    }

    /// How many transitions it holds.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Refuses a snapshot with a link per transition missing, or a link to
    /// one not before it.
    pub fn check(&self) -> Result<(), BadLinks> {
        if self.prev.len() != self.items.len()
            || self.prev.iter().enumerate().any(|(i, &p)| p >= i as i64)
        {
            return Err(BadLinks);
        }
        Ok(())
    }
}

impl Store for Snapshot {
    #[inline]
    fn get(&self, slot: usize) -> &Transition {
        &self.items[slot]
    }

    #[inline]
    fn prev(&self, slot: usize) -> Option<usize> {
        usize::try_from(self.prev[slot]).ok()
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use proptest::prelude::*;
    use rand::SeedableRng;

    use super::*;

    /// The plain reference: every transition ever pushed, the newest
    /// `capacity` of them alive.
    #[derive(Default)]
    struct Model {
        alive: VecDeque<(u64, u32, u8, u32)>,
        all: Vec<(u32, bool)>,
    }

    fn numbered(i: usize, episode: u32, last: bool, action: u8) -> Transition {
        Transition {
            episode,
            cell: i as u32,
            next_cell: 1000 + i as u32,
            action,
            next_label: action as u16,
            reward: -(i as f32),
            flags: Transition::flags(false, last),
            ..Transition::default()
        }
    }

    proptest! {
        #[test]
        fn the_ring_matches_a_deque(
            capacity in 1usize..12,
            ops in prop::collection::vec((0u32..4, any::<bool>(), any::<u8>()), 0..80),
            h in 0usize..6,
        ) {
            let mut ring = Ring::new(capacity);
            let mut model = Model::default();
            for (i, &(episode, last, action)) in ops.iter().enumerate() {
                let seq = ring.push(&numbered(i, episode, last, action));
                prop_assert_eq!(seq, i as u64);
                model.alive.push_back((seq, episode, action, i as u32));
                model.all.push((episode, last));
                if model.alive.len() > capacity {
                    model.alive.pop_front();
                }
            }
            prop_assert_eq!(ring.len(), model.alive.len());
            for &(seq, episode, action, i) in &model.alive {
                let slot = ring.slot_of(seq).expect("alive transitions are stored");
                prop_assert_eq!(ring.get(slot).action, action);
                prop_assert_eq!(ring.get(slot).cell, i);
                prop_assert_eq!(ring.get(slot).next_cell, 1000 + i);
                prop_assert_eq!(ring.get(slot).reward, -(i as f32));
                // The history: earlier pushes of the same episode since it
                // last ended, newest first, while still alive.
                let mut want = Vec::new();
                for j in (0..seq as usize).rev() {
                    let (e, ended) = model.all[j];
                    if e != episode {
                        continue;
                    }
                    if ended || want.len() == h || model.alive.front().is_none_or(|f| (j as u64) < f.0) {
                        break;
                    }
                    want.push(ring.slot_of(j as u64).unwrap());
                }
                let got: Vec<usize> = ring.history(slot, h).collect();
                prop_assert_eq!(got, want);
            }
            for seq in 0..model.alive.front().map_or(0, |f| f.0) {
                prop_assert!(ring.slot_of(seq).is_none());
            }
        }
    }

    proptest! {
        /// A gathered sample gives every sampled transition the same
        /// record and the same history, directly and rebuilt in another
        /// ring: what lets a learner in another process lay out the same
        /// batch.
        #[test]
        fn a_gathered_sample_keeps_its_histories(
            capacity in 1usize..12,
            ops in prop::collection::vec((0u32..4, any::<bool>()), 1..60),
            h in 0usize..5,
            seed in any::<u64>(),
        ) {
            let mut ring = Ring::new(capacity);
            for (i, &(episode, last)) in ops.iter().enumerate() {
                ring.push(&numbered(i, episode, last, (i % 4) as u8));
            }
            let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
            let mut slots = Vec::new();
            ring.sample(&mut rng, 6, &mut slots);
            let (snap, rows) = ring.gather(&slots, h);
            let copy = Ring::from_snapshot(&snap, |_| true).unwrap();
            for (&slot, &row) in slots.iter().zip(&rows) {
                prop_assert_eq!(snap.get(row), ring.get(slot));
                prop_assert_eq!(copy.get(row).cell, ring.get(slot).cell);
                let want: Vec<u32> = ring.history(slot, h).map(|s| ring.get(s).cell).collect();
                let got: Vec<u32> = snap.history(row, h).map(|s| snap.get(s).cell).collect();
                prop_assert_eq!(&got, &want);
                let got: Vec<u32> = copy.history(row, h).map(|s| copy.get(s).cell).collect();
                prop_assert_eq!(got, want);
            }
        }
    }

    #[test]
    fn a_snapshot_keeps_the_newest_transitions_and_their_histories() {
        let mut ring = Ring::new(10);
        // Episodes of 3 interleaved with a second writer's episode 100.
        for i in 0..14u32 {
            let episode = if i % 2 == 0 { i / 6 } else { 100 };
            ring.push(&numbered(i as usize, episode, i % 6 == 4, (i % 4) as u8));
        }
        let snap = ring.snapshot(6);
        assert_eq!(snap.len(), 6);
        let cells: Vec<u32> = snap.items.iter().map(|t| t.cell).collect();
        assert_eq!(cells, [8, 9, 10, 11, 12, 13]);
        let back = Ring::from_snapshot(&snap, |_| true).unwrap();
        let history = |r: &Ring, cell: u32| -> Vec<u32> {
            let slot = (0..r.len()).find(|&s| r.get(s).cell == cell).unwrap();
            r.history(slot, 5).map(|s| r.get(s).cell).collect()
        };
        for cell in [10, 12, 13] {
            // Within the snapshot, histories are the original ring's, cut
            // where the snapshot starts.
            let want: Vec<u32> = history(&ring, cell)
                .into_iter()
                .filter(|&x| x >= 8)
                .collect();
            assert_eq!(history(&back, cell), want, "history of {cell}");
        }
        // Leaving one out cuts the histories through it.
        let cut = Ring::from_snapshot(&snap, |i| i != 3).unwrap();
        assert_eq!(cut.len(), 5);
        assert_eq!(history(&cut, 13), Vec::<u32>::new());
        let mut bad = snap.clone();
        bad.prev[0] = 2;
        assert!(Ring::from_snapshot(&bad, |_| true).is_err());
    }

    #[test]
    fn sampling_is_uniform_over_what_is_stored() {
        let mut ring = Ring::new(8);
        for i in 0..5 {
            ring.push(&numbered(i, i as u32, true, 0));
        }
        let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
        let mut out = Vec::new();
        ring.sample(&mut rng, 50_000, &mut out);
        let mut counts = [0usize; 8];
        for &s in &out {
            counts[s] += 1;
        }
        assert!(counts[5..].iter().all(|&c| c == 0));
        for &c in &counts[..5] {
            assert!((c as f64 / 10_000.0 - 1.0).abs() < 0.05, "{counts:?}");
        }
    }
}
