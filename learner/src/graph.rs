//! GNN_prog's task input (the paper's fourth baseline, after LTL2Action,
//! Vaezipoor et al. 2021): the progressed formula's syntax tree, embedded
//! by a relational graph network whose root state conditions the
//! Q-network in place of the [gains encoding](crate::encoding), and
//! pre-trained on LTL2Action's LTLBootcamp ([`pretrain`]), where an action
//! makes one proposition true and the formula is the whole state.
//!
//! A formula's tree is written into a flat row, so that it travels through
//! the replay and the batch like any encoding: node i at `3 · i` is
//! `[type, parent, relation]`, the root first (parent −1), unused nodes of
//! type −1. Types are `true`, `false`, `X`, `U`, `∧`, `∨`, then a
//! proposition and a negated proposition per slot of the feature layout
//! (by position, so that what the bootcamp teaches about its k-th
//! proposition holds for the map's k-th). Relations: `U`'s left operand,
//! its right one, any other operand.

use std::collections::{HashMap, VecDeque};

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ltl::{Arena, FormulaId, Label, Node, PropId};
use rand::{Rng, RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::ops::{Linear, linear};

/// Operator types before the propositions' (`true`, `false`, `X`, `U`,
/// `∧`, `∨`).
const OPS: usize = 6;

/// Edge relations: `U`'s left operand, its right one, any other operand.
const RELATIONS: usize = 3;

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
    /// LTLBootcamp steps before the network is used ([`pretrain`]).
    /// Default 50,000.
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
        OPS + 2 * self.props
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

/// Writes `f`'s syntax tree as a row of `cfg`'s layout; `slot` gives a
/// proposition's place in the feature layout. Shared sub-formulas are
/// written once per occurrence (a tree, as LTL2Action's parser builds
/// it). Fails when the tree has more than `cfg.nodes` nodes or names a
/// proposition without a slot.
pub fn tree_row(
    arena: &Arena,
    f: FormulaId,
    cfg: &GnnConfig,
    slot: &dyn Fn(PropId) -> Option<usize>,
) -> std::result::Result<Vec<f32>, String> {
    let mut row = vec![-1.0f32; cfg.dim()];
    let mut queue = VecDeque::from([(f, -1.0f32, 0.0f32)]);
    let mut n = 0;
    let prop = |p: PropId, negated: bool| -> std::result::Result<usize, String> {
        match slot(p) {
            Some(k) if k < cfg.props => Ok(OPS + k + if negated { cfg.props } else { 0 }),
            _ => Err(format!(
                "proposition {} has no slot among the graph network's {}",
                arena.prop_name(p),
                cfg.props
            )),
        }
    };
    while let Some((g, parent, relation)) = queue.pop_front() {
        if n == cfg.nodes {
            return Err(format!(
                "the formula has more than the graph network's {} nodes",
                cfg.nodes
            ));
        }
        let me = n as f32;
        let (kind, children): (usize, Vec<(FormulaId, usize)>) = match arena.node(g) {
            Node::True => (0, vec![]),
            Node::False => (1, vec![]),
            Node::Next(a) => (2, vec![(*a, 2)]),
            Node::Until(a, b) => (3, vec![(*a, 0), (*b, 1)]),
            Node::And(fs) => (4, fs.iter().map(|&a| (a, 2)).collect()),
            Node::Or(fs) => (5, fs.iter().map(|&a| (a, 2)).collect()),
            Node::Prop(p) => (prop(*p, false)?, vec![]),
            Node::NotProp(p) => (prop(*p, true)?, vec![]),
        };
        row[3 * n..3 * n + 3].copy_from_slice(&[kind as f32, parent, relation]);
        for (child, r) in children {
            queue.push_back((child, me, r as f32));
        }
        n += 1;
    }
    Ok(row)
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

/// The bootcamp's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// Formulas of the held-out test. Default 200.
    pub tests: usize,
    /// Adam's learning rate. Default 1e-3.
    pub lr: f64,
    /// Transitions per update. Default 32.
    pub batch_size: usize,
    /// Updates between copies of θ to θ⁻. Default 200.
    pub target_sync: u64,
    /// The discount. Default 0.9.
    pub gamma: f64,
    /// The most conjuncts of a sampled formula. Default 3.
    pub max_conjuncts: usize,
    /// The longest sequence of goals in a conjunct. Default 4.
    pub max_goals: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            tests: 200,
            lr: 1e-3,
            batch_size: 32,
            target_sync: 200,
            gamma: 0.9,
            max_conjuncts: 3,
            max_goals: 4,
        }
    }
}

/// What the bootcamp left.
pub struct Pretrained {
    /// The graph network's weights, named as under a Q-network's `gnn`.
    pub weights: HashMap<String, Tensor>,
    /// The share of held-out formulas the greedy policy finished in their
    /// fewest steps, before training and after.
    pub floor: f64,
    /// See `floor`.
    pub accuracy: f64,
}

/// LTLBootcamp: a formula over `cfg.props` propositions `p0, p1, …` is the
/// state; an action makes one of them true; reward 1 when the formula
/// progresses to true, −1 to false.
struct Bootcamp {
    arena: Arena,
    props: Vec<PropId>,
    rows: HashMap<FormulaId, Vec<f32>>,
    gnn: GnnConfig,
}

impl Bootcamp {
    fn new(gnn: GnnConfig) -> Bootcamp {
        let mut arena = Arena::new();
        let props = (0..gnn.props)
            .map(|k| arena.intern_prop(&format!("p{k}")).expect("a valid name"))
            .collect();
        Bootcamp {
            arena,
            props,
            rows: HashMap::new(),
            gnn,
        }
    }

    /// A conjunction of 1..=`max_conjuncts` sequences `F(a ∧ F(b ∧ …))` of
    /// 1..=`max_goals` goals (no goal twice in a row), that fits the
    /// network's trees.
    fn sample(&mut self, rng: &mut impl Rng, cfg: &PretrainConfig) -> FormulaId {
        loop {
            let conjuncts = rng.random_range(1..=cfg.max_conjuncts.max(1));
            let mut parts = Vec::new();
            for _ in 0..conjuncts {
                let goals = rng.random_range(1..=cfg.max_goals.max(1));
                let mut seq: Vec<PropId> = Vec::new();
                while seq.len() < goals {
                    let p = self.props[rng.random_range(0..self.props.len())];
                    if seq.last() != Some(&p) {
                        seq.push(p);
                    }
                }
                let mut f = self.arena.prop(*seq.last().expect("a goal"));
                f = self.arena.eventually(f);
                for &p in seq.iter().rev().skip(1) {
                    let a = self.arena.prop(p);
                    let both = self.arena.and([a, f]);
                    f = self.arena.eventually(both);
                }
                parts.push(f);
            }
            let f = self.arena.and(parts);
            if self.row(f).is_some() {
                return f;
            }
        }
    }

    /// `f`'s tree row (`None` when it does not fit).
    fn row(&mut self, f: FormulaId) -> Option<&[f32]> {
        if !self.rows.contains_key(&f) {
            let props = &self.props;
            let slot = |p: PropId| props.iter().position(|&q| q == p);
            let row = tree_row(&self.arena, f, &self.gnn, &slot).ok()?;
            self.rows.insert(f, row);
        }
        self.rows.get(&f).map(Vec::as_slice)
    }

    fn step(&mut self, f: FormulaId, action: usize) -> FormulaId {
        self.arena.prog(Label::single(self.props[action]), f)
    }

    /// The fewest actions that make `f` true (breadth-first over its
    /// progressions; `None` beyond `limit`).
    fn fewest(&mut self, f: FormulaId, limit: usize) -> Option<usize> {
        let mut frontier = vec![f];
        let mut seen = std::collections::HashSet::from([f]);
        for depth in 0..=limit {
            if frontier.contains(&FormulaId::TRUE) {
                return Some(depth);
            }
            let mut next = Vec::new();
            for g in frontier {
                for a in 0..self.props.len() {
                    let h = self.step(g, a);
                    if h != FormulaId::FALSE && seen.insert(h) {
                        next.push(h);
                    }
                }
            }
            frontier = next;
        }
        None
    }
}

/// The bootcamp's Q-network: the graph network, then one Q per
/// proposition.
struct BootNet {
    gnn: Gnn,
    head: [Linear; 2],
}

impl BootNet {
    fn new(cfg: GnnConfig, vb: VarBuilder) -> Result<BootNet> {
        Ok(BootNet {
            gnn: Gnn::new(cfg, vb.pp("gnn"))?,
            head: [
                linear(cfg.hidden, 64, vb.pp("boot0"))?,
                linear(64, cfg.props, vb.pp("boot1"))?,
            ],
        })
    }

    fn q(&self, rows: &Tensor) -> Result<Tensor> {
        let h = self.gnn.forward(rows)?;
        self.head[1].forward(&self.head[0].forward(&h)?.relu()?)
    }
}

fn greedy(net: &BootNet, row: &[f32]) -> Result<usize> {
    let q = net
        .q(&Tensor::from_slice(row, (1, row.len()), &Device::Cpu)?)?
        .squeeze(0)?
        .to_vec1::<f32>()?;
    Ok((0..q.len())
        .max_by(|&a, &b| q[a].total_cmp(&q[b]))
        .unwrap_or(0))
}

/// The share of `tests` the greedy policy finishes in their fewest steps.
fn accuracy(camp: &mut Bootcamp, net: &BootNet, tests: &[(FormulaId, usize)]) -> Result<f64> {
    let mut hits = 0;
    for &(f0, fewest) in tests {
        let mut f = f0;
        for _ in 0..fewest {
            let row = camp.row(f).expect("a progressed tree fits").to_vec();
            f = camp.step(f, greedy(net, &row)?);
            if f == FormulaId::TRUE || f == FormulaId::FALSE {
                break;
            }
        }
        hits += usize::from(f == FormulaId::TRUE);
    }
    Ok(hits as f64 / tests.len().max(1) as f64)
}

/// Copies every variable of `from` into `to`, by name.
fn copy_vars(from: &VarMap, to: &VarMap) -> Result<()> {
    let src = from.data().lock().expect("var map lock");
    let dst = to.data().lock().expect("var map lock");
    for (name, var) in dst.iter() {
        if let Some(s) = src.get(name) {
            var.set(s.as_tensor())?;
        }
    }
    Ok(())
}

/// Trains a graph network of shape `gnn` by double DQN in LTLBootcamp
/// for `gnn.pretrain_steps` steps (ε from 1 to 0.1 over the first half),
/// and tests it greedily on held-out formulas before and after.
pub fn pretrain(gnn: &GnnConfig, cfg: &PretrainConfig, seed: u64) -> Result<Pretrained> {
    gnn.validate().map_err(candle_core::Error::msg)?;
    let steps = gnn.pretrain_steps;
    let device = Device::Cpu;
    let (online_vars, target_vars) = (VarMap::new(), VarMap::new());
    let online = BootNet::new(
        *gnn,
        VarBuilder::from_varmap(&online_vars, DType::F32, &device),
    )?;
    let target = BootNet::new(
        *gnn,
        VarBuilder::from_varmap(&target_vars, DType::F32, &device),
    )?;
    crate::update::seed_vars(&online_vars, 0, seed)?;
    copy_vars(&online_vars, &target_vars)?;
    let mut opt = Adam::new(
        &online_vars,
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut camp = Bootcamp::new(*gnn);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed ^ 0xB007);
    let mut test_rng = rand::rngs::SmallRng::seed_from_u64(seed ^ 0x7E57);
    let tests: Vec<(FormulaId, usize)> = (0..cfg.tests)
        .map(|_| {
            let f = camp.sample(&mut test_rng, cfg);
            let fewest = camp.fewest(f, 4 * cfg.max_goals * cfg.max_conjuncts);
            (f, fewest.expect("a sampled formula can be satisfied"))
        })
        .collect();
    let floor = accuracy(&mut camp, &online, &tests)?;
    // (state, action, reward, next state, done)
    let mut replay: Vec<(FormulaId, usize, f32, FormulaId, bool)> = Vec::new();
    let capacity = 50_000;
    let mut f = camp.sample(&mut rng, cfg);
    let mut length = 0;
    let cap = 2 * cfg.max_goals * cfg.max_conjuncts;
    let (mut updates, start) = (0u64, 500u64.min(steps / 4));
    for step in 0..steps {
        let eps = (1.0 - 0.9 * step as f64 / (steps as f64 / 2.0).max(1.0)).max(0.1);
        let action = if rng.random::<f64>() < eps {
            rng.random_range(0..gnn.props)
        } else {
            let row = camp.row(f).expect("a tree that fits").to_vec();
            greedy(&online, &row)?
        };
        let next = camp.step(f, action);
        let done = next == FormulaId::TRUE || next == FormulaId::FALSE;
        let reward = match next {
            FormulaId::TRUE => 1.0,
            FormulaId::FALSE => -1.0,
            _ => 0.0,
        };
        let item = (f, action, reward, next, done);
        if replay.len() < capacity {
            replay.push(item);
        } else {
            replay[step as usize % capacity] = item;
        }
        length += 1;
        f = if done || length >= cap {
            length = 0;
            camp.sample(&mut rng, cfg)
        } else {
            next
        };
        if step < start {
            continue;
        }
        let batch: Vec<_> = (0..cfg.batch_size)
            .map(|_| replay[rng.random_range(0..replay.len())])
            .collect();
        let width = gnn.dim();
        let mut s = Vec::with_capacity(batch.len() * width);
        let mut s2 = Vec::with_capacity(batch.len() * width);
        for &(a, _, _, b, done) in &batch {
            s.extend_from_slice(camp.row(a).expect("stored trees fit"));
            // A terminal state's value is not read; any row will do.
            let b = if done { a } else { b };
            s2.extend_from_slice(camp.row(b).expect("stored trees fit"));
        }
        let n = batch.len();
        let s2 = Tensor::from_vec(s2, (n, width), &device)?;
        s.extend(s2.flatten_all()?.to_vec1::<f32>()?);
        // One pass of θ over s and s' together.
        let both = online.q(&Tensor::from_vec(s, (2 * n, width), &device)?)?;
        // Double DQN: θ picks the next action, θ⁻ values it.
        let best = both.narrow(0, n, n)?.argmax(D::Minus1)?.unsqueeze(1)?;
        let next_q = target.q(&s2)?.gather(&best, 1)?.squeeze(1)?.detach();
        let next_q = next_q.to_vec1::<f32>()?;
        let y: Vec<f32> = batch
            .iter()
            .zip(&next_q)
            .map(
                |(&(_, _, r, _, done), &q)| {
                    if done { r } else { r + cfg.gamma as f32 * q }
                },
            )
            .collect();
        let actions: Vec<u32> = batch.iter().map(|t| t.1 as u32).collect();
        let actions = Tensor::from_vec(actions, (n, 1), &device)?;
        let q = both.narrow(0, 0, n)?.gather(&actions, 1)?.squeeze(1)?;
        let y = Tensor::from_vec(y, n, &device)?;
        let loss = (q - y)?.sqr()?.mean_all()?;
        opt.backward_step(&loss)?;
        updates += 1;
        if updates % cfg.target_sync.max(1) == 0 {
            copy_vars(&online_vars, &target_vars)?;
        }
    }
    let accuracy = accuracy(&mut camp, &online, &tests)?;
    let weights = online_vars
        .data()
        .lock()
        .expect("var map lock")
        .iter()
        .filter(|(name, _)| name.starts_with("gnn."))
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().detach().copy()?)))
        .collect::<Result<_>>()?;
    Ok(Pretrained {
        weights,
        floor,
        accuracy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> GnnConfig {
        GnnConfig {
            props: 4,
            ..Default::default()
        }
    }

    #[test]
    fn a_tree_row_lists_nodes_breadth_first_with_their_parents() {
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(a & F b)").unwrap();
        let (a, b) = (arena.find_prop("a").unwrap(), arena.find_prop("b").unwrap());
        let slot = |p: PropId| [a, b].iter().position(|&q| q == p);
        let row = tree_row(&arena, f, &cfg(), &slot).unwrap();
        // U(true, ∧(a, U(true, b))): U; true, ∧; a, U; true, b.
        let nodes: Vec<[f32; 3]> = row
            .chunks(3)
            .take_while(|n| n[0] >= 0.0)
            .map(|n| [n[0], n[1], n[2]])
            .collect();
        assert_eq!(nodes.len(), 7, "{nodes:?}");
        assert_eq!(nodes[0], [3.0, -1.0, 0.0]);
        assert_eq!(nodes[1], [0.0, 0.0, 0.0]);
        assert_eq!(nodes[2], [4.0, 0.0, 1.0]);
        // The ∧'s operands are sorted by id; a (slot 0) is type 6.
        assert!(nodes[3..5].contains(&[6.0, 2.0, 2.0]), "{nodes:?}");
        assert!(nodes.contains(&[7.0, 4.0, 1.0]), "{nodes:?}");
    }

    #[test]
    fn a_tree_too_big_or_with_an_unknown_proposition_is_refused() {
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(a & F(b & F(a & F b)))").unwrap();
        let a = arena.find_prop("a").unwrap();
        let small = GnnConfig { nodes: 5, ..cfg() };
        let slot = |p: PropId| (p == a).then_some(0);
        assert!(
            tree_row(&arena, f, &small, &slot)
                .unwrap_err()
                .contains("5 nodes")
        );
        assert!(
            tree_row(&arena, f, &cfg(), &slot)
                .unwrap_err()
                .contains("proposition b")
        );
    }

    #[test]
    fn the_network_tells_formulas_apart_and_ignores_padding() {
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(a & F b)").unwrap();
        let g = ltl::parse(&mut arena, "F(b & F a)").unwrap();
        let (a, b) = (arena.find_prop("a").unwrap(), arena.find_prop("b").unwrap());
        let slot = |p: PropId| [a, b].iter().position(|&q| q == p);
        let vars = VarMap::new();
        let gnn = Gnn::new(
            cfg(),
            VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let rows: Vec<f32> = [f, g, f]
            .iter()
            .flat_map(|&h| tree_row(&arena, h, &cfg(), &slot).unwrap())
            .collect();
        let e = gnn
            .forward(&Tensor::from_vec(rows, (3, cfg().dim()), &Device::Cpu).unwrap())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let d = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(a, b)| (a - b).abs()).sum::<f32>();
        assert!(d(&e[0], &e[1]) > 1e-4, "the order of the goals changes it");
        assert_eq!(d(&e[0], &e[2]), 0.0);
    }

    #[test]
    fn the_bootcamp_teaches_the_network_to_finish_formulas_in_their_fewest_steps() {
        let gnn = GnnConfig {
            props: 4,
            pretrain_steps: 3_000,
            ..Default::default()
        };
        let cfg = PretrainConfig {
            tests: 100,
            max_conjuncts: 2,
            max_goals: 3,
            ..Default::default()
        };
        let p = pretrain(&gnn, &cfg, 0).unwrap();
        assert!(p.floor < 0.5, "untrained: {}", p.floor);
        assert!(p.accuracy >= 0.9, "{} from {}", p.accuracy, p.floor);
        assert!(p.weights.keys().all(|k| k.starts_with("gnn.")));
    }
}
