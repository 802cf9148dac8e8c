//! Reward shaping from the sub-task graph (Alg. 1 and eq. 2).
//!
//! Value iteration over the sub-tasks alone, one step per progression edge
//! and reward 1 on reaching `true`, gives v*(φ); the potential is
//! Ω(φ) = −v*(φ) with Ω(true) = 0, and the shaped reward of a step from φ
//! to φ' is R̃ = r + γΩ(φ') − Ω(φ), which is (γ − 1)Ω(φ) when φ does not
//! progress. Being potential-based, it leaves optimal policies unchanged.

use crate::alphabet::LabelId;
use crate::subtasks::{SubtaskId, Subtasks};

/// Potentials for every class of a [`Subtasks`] set.
#[derive(Clone, Debug, PartialEq)]
pub struct Shaping {
    gamma: f64,
    values: Vec<f64>,
    shaped: bool,
}

impl Shaping {
    /// Runs Alg. 1 to convergence (changes below 1e-12, at most 10,000
    /// sweeps) with discount `gamma` in (0, 1).
    pub fn new(subtasks: &Subtasks, gamma: f64) -> Self {
        assert!(gamma > 0.0 && gamma < 1.0, "gamma must lie in (0, 1)");
        let n = subtasks.num_classes();
        let labels = subtasks.alphabet().len();
        let mut values = vec![0.0; n];
        for _ in 0..10_000 {
            let mut change: f64 = 0.0;
            for s in subtasks.ids() {
                let best = (0..labels)
                    .map(|l| {
                        let next = subtasks.step(s, LabelId(l as u16));
                        let reward = if next == SubtaskId::TRUE { 1.0 } else { 0.0 };
                        reward + gamma * values[next.index()]
                    })
                    .fold(0.0, f64::max);
                change = change.max((best - values[s.index()]).abs());
                values[s.index()] = best;
            }
            if change < 1e-12 {
                break;
            }
        }
        Shaping {
            gamma,
            values,
            shaped: true,
        }
    }

    /// The same values with the potentials switched off (`false`): Ω = 0,
    /// so R̃ is the base reward r (the no-shaping ablation). v* stays
    /// available to whatever else reads it.
    pub fn with_potentials(mut self, on: bool) -> Self {
        self.shaped = on;
        self
    }

    /// Whether the potentials are on.
    pub fn is_shaped(&self) -> bool {
        self.shaped
    }

    /// The discount the values were computed with.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// v*(s); 0 for `true` and `false`.
    pub fn value(&self, s: SubtaskId) -> f64 {
        self.values[s.index()]
    }

    /// Ω(s) = −v*(s), and Ω(true) = 0 (0 everywhere with the potentials
    /// off).
    pub fn potential(&self, s: SubtaskId) -> f64 {
        if self.shaped {
            -self.values[s.index()]
        } else {
            0.0
        }
    }

    /// The base reward: 1 on reaching `true`.
    pub fn base_reward(from: SubtaskId, to: SubtaskId) -> f64 {
        if to == SubtaskId::TRUE && from != SubtaskId::TRUE {
            1.0
        } else {
            0.0
        }
    }

    /// The shaped reward R̃ = r + γΩ(to) − Ω(from) of eq. 2.
    pub fn reward(&self, from: SubtaskId, to: SubtaskId) -> f64 {
        Self::base_reward(from, to) + self.gamma * self.potential(to) - self.potential(from)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Alphabet, Arena, parse, print};

    #[test]
    fn the_worked_example_of_the_brief() {
        let mut ar = Arena::new();
        let task = parse(&mut ar, "F(a & F b)").unwrap();
        let alphabet = Alphabet::singletons(ar.props().collect::<Vec<_>>());
        let st = Subtasks::build(&mut ar, &[task], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let root = st.roots()[0];
        let fb = st
            .ids()
            .find(|&s| print(&ar, st.formula(s)) == "F b")
            .unwrap();
        assert!((sh.value(fb) - 1.0).abs() < 1e-12);
        assert!((sh.value(root) - 0.9).abs() < 1e-12);
        // Progressing F(a & F b) to F b: 0 + 0.9 * (-1) - (-0.9) = 0.
        assert!(sh.reward(root, fb).abs() < 1e-12);
        // Finishing: 1 + 0 - (-1) = 2.
        assert!((sh.reward(fb, SubtaskId::TRUE) - 2.0).abs() < 1e-12);
        // Standing still: (γ - 1)Ω(φ) = (-0.1)(-0.9) = 0.09.
        assert!((sh.reward(root, root) - 0.09).abs() < 1e-12);
    }
}
