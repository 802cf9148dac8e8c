//! The labels an environment can produce.

use crate::error::{Error, Result};
use crate::formula::{Label, PropId};

/// The most propositions a power-set alphabet may range over (2^15 labels
/// still fit a [`LabelId`]).
pub const MAX_POWERSET_PROPS: usize = 15;

/// A label's index in an [`Alphabet`]; what an environment stores per cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LabelId(pub u16);

impl LabelId {
    /// The id as an index.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// An ordered set of distinct labels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Alphabet {
    labels: Vec<Label>,
}

impl Alphabet {
    /// The given labels, deduplicated, in first-seen order.
    pub fn from_labels(labels: impl IntoIterator<Item = Label>) -> Result<Self> {
        let mut out: Vec<Label> = Vec::new();
        for l in labels {
            if !out.contains(&l) {
                out.push(l);
            }
        }
        if out.is_empty() {
            return Err(Error::Alphabet(
                "an alphabet needs at least one label".into(),
            ));
        }
        if out.len() > u16::MAX as usize {
            return Err(Error::Alphabet(format!("{} labels is too many", out.len())));
        }
        Ok(Alphabet { labels: out })
    }

    /// The empty label and one label per proposition: a grid world where a
    /// cell carries at most one proposition.
    pub fn singletons(props: impl IntoIterator<Item = PropId>) -> Self {
        let labels = std::iter::once(Label::EMPTY).chain(props.into_iter().map(Label::single));
        Self::from_labels(labels).expect("at least the empty label")
    }

    /// Every subset of `props` (2^n labels).
    pub fn powerset(props: impl IntoIterator<Item = PropId>) -> Result<Self> {
        let props: Vec<PropId> = props.into_iter().collect();
        if props.len() > MAX_POWERSET_PROPS {
            return Err(Error::Alphabet(format!(
                "a power-set alphabet over {} propositions is too large (at most {MAX_POWERSET_PROPS})",
                props.len()
            )));
        }
        let labels = (0u32..1 << props.len()).map(|mask| {
            Label(
                props
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| mask >> i & 1 == 1)
                    .fold(0, |acc, (_, p)| acc | Label::single(*p).0),
            )
        });
        Self::from_labels(labels)
    }

    /// How many labels there are.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Never true: an alphabet has at least one label.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// The label behind an id.
    pub fn label(&self, id: LabelId) -> Label {
        self.labels[id.index()]
    }

    /// The id of a label, if it is in the alphabet.
    pub fn id_of(&self, label: Label) -> Option<LabelId> {
        self.labels
            .iter()
            .position(|&l| l == label)
            .map(|i| LabelId(i as u16))
    }

    /// Every (id, label) pair, in order.
    pub fn iter(&self) -> impl Iterator<Item = (LabelId, Label)> + '_ {
        self.labels
            .iter()
            .enumerate()
            .map(|(i, &l)| (LabelId(i as u16), l))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn powerset_has_two_to_the_n_labels() {
        let a = Alphabet::powerset([PropId(0), PropId(3), PropId(5)]).unwrap();
        assert_eq!(a.len(), 8);
        assert_eq!(a.id_of(Label(0b101001)), Some(LabelId(7)));
    }

    #[test]
    fn singletons_start_with_the_empty_label() {
        let a = Alphabet::singletons([PropId(2), PropId(1), PropId(2)]);
        assert_eq!(a.len(), 3);
        assert_eq!(a.label(LabelId(0)), Label::EMPTY);
        assert_eq!(a.label(LabelId(1)), Label(0b100));
    }
}
