//! GNN_prog's pre-training: LTL2Action's LTLBootcamp, where a formula over
//! `props` propositions is the whole state and an action makes one of
//! them true. The graph network ([`net::Gnn`]) learns by double DQN to
//! finish formulas in their fewest steps; GNN_prog's Q-network then
//! starts from its weights.
//!
//! `pretrain` (about 85 lines) is the bootcamp's acting loop: ε-greedy
//! steps, the replay and the schedule of updates (`td_step`) in one
//! place, as the runner's loop is.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ltl::{Arena, FormulaId, Label, PropId};
use net::ops::{Linear, linear};
use net::{Adam, Gnn, GnnConfig};
use rand::{Rng, RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use world::{TreeShape, tree_row};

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
            let shape = TreeShape {
                nodes: self.gnn.nodes,
                props: self.gnn.props,
            };
            let row = tree_row(&self.arena, f, shape, &slot).ok()?;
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

/// Trains a graph network of shape `gnn` by double DQN in LTLBootcamp
/// for `gnn.pretrain_steps` steps (ε from 1 to 0.1 over the first half),
/// and tests it greedily on held-out formulas before and after.
pub fn pretrain(gnn: &GnnConfig, cfg: &PretrainConfig, seed: u64) -> Result<Pretrained> {
    gnn.validate().map_err(candle_core::Error::msg)?;
    let steps = gnn.pretrain_steps;
    let (online_vars, target_vars) = (VarMap::new(), VarMap::new());
    let (online, target) = (boot_net(gnn, &online_vars)?, boot_net(gnn, &target_vars)?);
    net::vars::seed(&online_vars, 0, seed)?;
    net::vars::copy(&online_vars, &target_vars)?;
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
    let mut replay: Vec<Step> = Vec::new();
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
        td_step(&mut camp, (&online, &target), &mut opt, &batch, cfg)?;
        updates += 1;
        if updates % cfg.target_sync.max(1) == 0 {
            net::vars::copy(&online_vars, &target_vars)?;
        }
    }
    let accuracy = accuracy(&mut camp, &online, &tests)?;
    let weights = net::vars::lock(&online_vars)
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

/// A bootcamp network over `vars`.
fn boot_net(gnn: &GnnConfig, vars: &VarMap) -> Result<BootNet> {
    BootNet::new(
        *gnn,
        VarBuilder::from_varmap(vars, DType::F32, &Device::Cpu),
    )
}

/// (state, action, reward, next state, done)
type Step = (FormulaId, usize, f32, FormulaId, bool);

/// One double-DQN step of `online` on `batch`: θ picks the next action,
/// θ⁻ (`target`) values it, the squared TD error's mean descends.
fn td_step(
    camp: &mut Bootcamp,
    (online, target): (&BootNet, &BootNet),
    opt: &mut Adam,
    batch: &[Step],
    cfg: &PretrainConfig,
) -> Result<()> {
    let device = Device::Cpu;
    let width = camp.gnn.dim();
    let mut s = Vec::with_capacity(batch.len() * width);
    let mut s2 = Vec::with_capacity(batch.len() * width);
    for &(a, _, _, b, done) in batch {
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
    Ok(())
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

    fn shape() -> TreeShape {
        TreeShape {
            nodes: cfg().nodes,
            props: cfg().props,
        }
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
            .flat_map(|&h| tree_row(&arena, h, shape(), &slot).unwrap())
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
