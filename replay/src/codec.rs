//! The shard's gRPC messages and the replay's own types: sampled batches
//! ([`SampleBatch`]) and inserted ones ([`InsertBatch`]), each checked on
//! the way in.

use mqmt_proto::v1::{InsertBatch, SampleBatch};

use crate::{BadLinks, Snapshot, Transition};

/// Why a message cannot be transitions.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// A sampled batch whose columns are not one length, or whose sampled
    /// rows or values lie outside them.
    #[error("a sampled batch whose columns disagree")]
    SampleColumns,
    /// A sampled batch whose episode links are broken.
    #[error("a sampled batch: {0}")]
    SampleLinks(#[from] BadLinks),
    /// An insert batch whose columns are not one length.
    #[error("an insert batch whose columns disagree")]
    InsertColumns,
    /// An insert batch longer than the most one message may carry.
    #[error("an insert batch of more than 65,536 transitions")]
    InsertTooLong,
    /// A value wider than its field.
    #[error("an insert batch's {field} over {max}")]
    TooWide {
        /// The field.
        field: &'static str,
        /// Its largest value.
        max: u32,
    },
}

/// A snapshot (cells, links) as the wire's columns.
pub fn to_batch(snap: &Snapshot, sampled: Vec<usize>, inserted: u64, instance: u64) -> SampleBatch {
    let col = |f: fn(&Transition) -> u32| snap.items.iter().map(f).collect::<Vec<u32>>();
    SampleBatch {
        cell: col(|t| t.cell),
        next_cell: col(|t| t.next_cell),
        action: col(|t| u32::from(t.action)),
        next_label: col(|t| u32::from(t.next_label)),
        reward: snap.items.iter().map(|t| t.reward).collect(),
        subtask: col(|t| t.subtask),
        root: col(|t| t.root),
        terminal: snap.items.iter().map(Transition::terminal).collect(),
        prev: snap.prev.clone(),
        sampled: sampled.into_iter().map(|r| r as u32).collect(),
        inserted,
        instance,
    }
}

/// The wire's columns as a snapshot, checked. The wire carries no episode
/// numbers or ends (the links stand for them): they read back as 0.
pub fn from_batch(b: &SampleBatch) -> Result<(Snapshot, Vec<usize>), Error> {
    let n = b.cell.len();
    let lens = [
        b.next_cell.len(),
        b.action.len(),
        b.next_label.len(),
        b.reward.len(),
        b.subtask.len(),
        b.root.len(),
        b.terminal.len(),
        b.prev.len(),
    ];
    if lens.iter().any(|&l| l != n)
        || b.sampled.iter().any(|&r| r as usize >= n)
        || b.action.iter().any(|&a| a > u8::MAX as u32)
        || b.next_label.iter().any(|&l| l > u16::MAX as u32)
    {
        return Err(Error::SampleColumns);
    }
    let items = (0..n)
        .map(|i| Transition {
            episode: 0,
            cell: b.cell[i],
            next_cell: b.next_cell[i],
            subtask: b.subtask[i],
            root: b.root[i],
            reward: b.reward[i],
            next_label: b.next_label[i] as u16,
            action: b.action[i] as u8,
            flags: Transition::flags(b.terminal[i], false),
        })
        .collect();
    let snap = Snapshot {
        items,
        prev: b.prev.clone(),
    };
    snap.check()?;
    Ok((snap, b.sampled.iter().map(|&r| r as usize).collect()))
}

/// Numbered transitions in a gRPC batch, checked.
pub fn unpack(b: &InsertBatch) -> Result<Vec<(u64, Transition)>, Error> {
    let n = b.seq.len();
    let lens = [
        b.episode.len(),
        b.cell.len(),
        b.next_cell.len(),
        b.subtask.len(),
        b.root.len(),
        b.reward.len(),
        b.next_label.len(),
        b.action.len(),
        b.flags.len(),
    ];
    if lens.iter().any(|&l| l != n) {
        return Err(Error::InsertColumns);
    }
    if n > 65_536 {
        return Err(Error::InsertTooLong);
    }
    (0..n)
        .map(|i| {
            let t = Transition {
                // An actor's episodes are told apart by their low 32 bits.
                episode: b.episode[i] as u32,
                cell: b.cell[i],
                next_cell: b.next_cell[i],
                subtask: b.subtask[i],
                root: b.root[i],
                reward: b.reward[i],
                next_label: u16::try_from(b.next_label[i]).map_err(|_| Error::TooWide {
                    field: "next_label",
                    max: u16::MAX.into(),
                })?,
                action: u8::try_from(b.action[i]).map_err(|_| Error::TooWide {
                    field: "action",
                    max: u8::MAX.into(),
                })?,
                flags: (b.flags[i] & 3) as u8,
            };
            Ok((b.seq[i], t))
        })
        .collect()
}

/// Numbered transitions as a gRPC batch.
pub fn pack(actor: u32, sent: &[(u64, Transition)]) -> InsertBatch {
    let col = |f: fn(&Transition) -> u32| sent.iter().map(|(_, t)| f(t)).collect::<Vec<u32>>();
    InsertBatch {
        actor,
        seq: sent.iter().map(|&(seq, _)| seq).collect(),
        episode: sent.iter().map(|(_, t)| u64::from(t.episode)).collect(),
        cell: col(|t| t.cell),
        next_cell: col(|t| t.next_cell),
        subtask: col(|t| t.subtask),
        root: col(|t| t.root),
        reward: sent.iter().map(|(_, t)| t.reward).collect(),
        next_label: col(|t| u32::from(t.next_label)),
        action: col(|t| u32::from(t.action)),
        flags: col(|t| u32::from(t.flags)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snapshot(n: usize) -> Snapshot {
        let items = (0..n as u32)
            .map(|i| Transition {
                episode: 0,
                cell: i * 3,
                next_cell: i * 3 + 3,
                subtask: i * 3 + 2,
                root: i * 3 + 1,
                reward: i as f32 * 0.5 - 1.0,
                next_label: (i % 7) as u16,
                action: (i % 4) as u8,
                flags: Transition::flags(i % 5 == 0, false),
            })
            .collect();
        Snapshot {
            items,
            prev: (0..n as i64).map(|i| i - 1).collect(),
        }
    }

    #[test]
    fn a_sampled_batch_reads_back_as_it_was_written() {
        let snap = snapshot(6);
        let b = to_batch(&snap, vec![5, 0, 2], 99, 7);
        assert_eq!((b.inserted, b.instance), (99, 7));
        let (back, rows) = from_batch(&b).unwrap();
        assert_eq!(back, snap);
        assert_eq!(rows, vec![5, 0, 2]);
    }

    #[test]
    fn a_sampled_batch_whose_columns_disagree_is_refused() {
        let good = to_batch(&snapshot(4), vec![0, 3], 4, 1);
        let mut short = good.clone();
        short.reward.pop();
        let mut out_of_range = good.clone();
        out_of_range.sampled.push(4);
        let mut wide_action = good.clone();
        wide_action.action[0] = 256;
        let mut wide_label = good.clone();
        wide_label.next_label[1] = 65_536;
        let mut forward_link = good;
        forward_link.prev[1] = 2;
        for b in [short, out_of_range, wide_action, wide_label, forward_link] {
            assert!(from_batch(&b).is_err());
        }
    }

    #[test]
    fn inserted_transitions_read_back_as_they_were_packed() {
        let sent: Vec<(u64, Transition)> = (0..120).map(|i| (i, Transition::numbered(i))).collect();
        let b = pack(3, &sent);
        assert_eq!(b.actor, 3);
        assert_eq!(unpack(&b).unwrap(), sent);
    }

    #[test]
    fn an_insert_batch_that_cannot_be_transitions_is_refused() {
        let sent: Vec<(u64, Transition)> = (0..4).map(|i| (i, Transition::numbered(i))).collect();
        let mut short = pack(0, &sent);
        short.flags.pop();
        let mut action = pack(0, &sent);
        action.action[2] = 300;
        let mut label = pack(0, &sent);
        label.next_label[0] = 70_000;
        for b in [short, action, label] {
            assert!(unpack(&b).is_err());
        }
        let many: Vec<(u64, Transition)> =
            (0..65_537).map(|i| (i, Transition::numbered(i))).collect();
        assert_eq!(unpack(&pack(0, &many)), Err(Error::InsertTooLong));
    }
}
