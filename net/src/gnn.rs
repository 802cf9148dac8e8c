//! The relational graph network over a formula's syntax tree ([`Gnn`]):
//! GNN_prog's task input (the paper's fourth baseline, after LTL2Action,
//! Vaezipoor et al. 2021), whose root state conditions the FiLM head's
//! task network in place of the gains encoding.
//!
//! A formula's tree arrives as a flat row, so that it travels through the
//! replay and the batch like any encoding: node i at `3 · i` is `[type,
//! parent, relation]`, the root first (parent −1), unused nodes of type
//! −1. Types are the [`OPERATORS`] (`true`, `false`, `X`, `U`, `∧`, `∨`),
//! then a proposition and a negated proposition per slot of the feature
//! layout. Relations ([`RELATIONS`]): `U`'s left operand, its right one,
//! any other operand. The world's `encoding::tree_row` writes such rows.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::ops::{Linear, linear};

/// Operator types before the propositions' (`true`, `false`, `X`, `U`,
/// `∧`, `∨`).
pub const OPERATORS: usize = 6;

/// Edge relations: `U`'s left operand, its right one, any other operand.
pub const RELATIONS: usize = 3;

/// The graph network's shape and the trees it reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GnnConfig {
    /// The most nodes a tree may have. Default 32 (a four-goal sequence
    /// has 15, the home world's three-part interleaving 22).
    pub nodes: usize,
    /// Proposition slots (the feature layout's first `props`). Default
    /// 16; the experiment harness gives GNN_prog one per proposition of
    /// the layout when it is left at that.
    pub props: usize,
    /// Each node's state. Default 32 (LTL2Action's).
    pub hidden: usize,
    /// LTLBootcamp steps before the network is used (the learner's
    /// `pretrain`). Default 50,000.
    pub pretrain_steps: u64,
}

impl Default for GnnConfig {
    fn default() -> Self {
        GnnConfig {
            nodes: 32,
            props: 16,
            hidden: 32,
            pretrain_steps: 50_000,
        }
    }
}

impl GnnConfig {
    /// Node types.
    pub fn types(&self) -> usize {
        OPERATORS + 2 * self.props
    }

    /// A tree's row length.
    pub fn dim(&self) -> usize {
        3 * self.nodes
    }

    /// Refuses shapes that cannot run.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=256).contains(&self.nodes) {
            return Err("gnn.nodes must lie in 1..=256".into());
        }
        if !(1..=64).contains(&self.props) {
            return Err("gnn.props must lie in 1..=64".into());
        }
        if !(1..=1024).contains(&self.hidden) {
            return Err("gnn.hidden must lie in 1..=1024".into());
        }
        Ok(())
    }
}

/// The relational graph network over a formula's tree, messages flowing
/// from operands to their operator: a node's state is `tanh(W_t x +
/// Σ_r W_r · mean of its r-operands' states)`, x its type, computed in one
/// sweep from the deepest nodes to the root, whose state embeds the
/// formula. (LTL2Action's R-GCN passes messages along the same edges for
/// 8 rounds with shared weights; after enough rounds its root is likewise
/// a function of the whole tree. One sweep computes each node once.)
#[derive(Clone, Debug)]
pub struct Gnn {
    cfg: GnnConfig,
    /// W_t, over the node's type.
    types: Linear,
    /// Every relation's W_r, side by side (hidden → relations · hidden).
    relations: Linear,
}

impl Gnn {
    /// Builds its layers under `vb`.
    pub fn new(cfg: GnnConfig, vb: VarBuilder) -> Result<Gnn> {
        let (t, h) = (cfg.types(), cfg.hidden);
        Ok(Gnn {
            cfg,
            types: linear(t, h, vb.pp("types"))?,
            relations: linear(h, RELATIONS * h, vb.pp("relations"))?,
        })
    }

    /// The embedding (rows × hidden) of each tree in `rows` (rows ×
    /// [`GnnConfig::dim`]).
    pub fn forward(&self, rows: &Tensor) -> Result<Tensor> {
        let (types, hidden) = (self.cfg.types(), self.cfg.hidden);
        let rows = rows.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        // Each node's (level, place in its level); a level's nodes in
        // order. Rows list parents before their operands (breadth first).
        let mut levels: Vec<Vec<(usize, usize)>> = Vec::new();
        let mut place = vec![vec![(0usize, 0usize); self.cfg.nodes]; rows.len()];
        for (b, row) in rows.iter().enumerate() {
            if row.first().is_none_or(|&k| k < 0.0) {
                candle_core::bail!("a tree row with no root");
            }
            for i in 0..self.cfg.nodes {
                let (kind, parent) = (row[3 * i], row[3 * i + 1]);
                if kind < 0.0 {
                    break;
                }
                let level = if parent < 0.0 {
                    0
                } else {
                    place[b][parent as usize].0 + 1
                };
                if levels.len() <= level {
                    levels.push(Vec::new());
                }
                place[b][i] = (level, levels[level].len());
                levels[level].push((b, i));
            }
        }
        let device = Device::Cpu;
        let mut below: Option<Tensor> = None;
        for d in (0..levels.len()).rev() {
            let m = levels[d].len();
            let mut x = vec![0.0f32; m * types];
            for (k, &(b, i)) in levels[d].iter().enumerate() {
                x[k * types + rows[b][3 * i] as usize] = 1.0;
            }
            let mut h = self
                .types
                .forward(&Tensor::from_vec(x, (m, types), &device)?)?;
            if let Some(child) = &below {
                // Operand k of relation r, parent p: [p, r · mc + k], the
                // mean over p's r-operands.
                let mc = levels[d + 1].len();
                let mut gather = vec![0.0f32; m * RELATIONS * mc];
                let mut counts = vec![[0u32; RELATIONS]; m];
                for (k, &(b, i)) in levels[d + 1].iter().enumerate() {
                    let (parent, r) = (rows[b][3 * i + 1] as usize, rows[b][3 * i + 2] as usize);
                    let p = place[b][parent].1;
                    gather[(p * RELATIONS + r) * mc + k] = 1.0;
                    counts[p][r] += 1;
                }
                for (p, c) in counts.iter().enumerate() {
                    for (r, &n) in c.iter().enumerate() {
                        if n > 1 {
                            let at = (p * RELATIONS + r) * mc;
                            for v in &mut gather[at..at + mc] {
                                *v /= n as f32;
                            }
                        }
                    }
                }
                let gather = Tensor::from_vec(gather, (m, RELATIONS * mc), &device)?;
                // (mc, r · hidden) → (r · mc, hidden), relation-major.
                let messages = self
                    .relations
                    .forward(child)?
                    .reshape((mc, RELATIONS, hidden))?
                    .transpose(0, 1)?
                    .reshape((RELATIONS * mc, hidden))?;
                h = (h + gather.matmul(&messages)?)?;
            }
            below = Some(h.tanh()?);
        }
        // Level 0 holds the roots, in row order.
        below.ok_or_else(|| candle_core::Error::msg("no trees"))
    }
}
