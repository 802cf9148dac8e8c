//! The gated head ([`Head::Gated`](crate::Head::Gated)): Q(s, a) = b +
//! Σ_p w_p · m_p(s, a) + Σ_pq w_pq · r_pq(s, a) (+ chains, + u_a), the
//! weights from an [`Mlp`] over the sub-task, the values m_p and r_pq read
//! from the observation or, for sensor features, learned by one small
//! network shared by every proposition ([`Sensed`]).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{ChainWeights, GateInputs, ModelConfig};
use crate::dims::{Dims, MoveValues, Sensed};
use crate::ops::{Linear, linear, sum_mid};
use crate::plain::Mlp;

/// The name of the gated head's residual layer, which starts at zero.
pub const RESIDUAL: &str = "q_residual";

/// The gated head's layers and the layout of the values it weighs.
#[derive(Clone, Debug)]
pub struct Gated {
    mlp: Mlp,
    moves: MoveValues,
    /// The per-action residual u_a (`residual`).
    residual: Option<Linear>,
    /// The learned per-proposition move values of a sensor observation.
    sensed: Option<[Linear; 2]>,
    signed: bool,
    chain_max: bool,
    chain_weights: ChainWeights,
    actions: usize,
}

impl Gated {
    /// The head over an MLP input of `width`, for observations whose
    /// per-move values `moves` lays out.
    pub fn new(
        width: usize,
        moves: MoveValues,
        dims: &Dims,
        cfg: &ModelConfig,
        vb: &VarBuilder,
    ) -> Result<Gated> {
        // A baseline and one weight per proposition (and pair, and chain
        // slot); the per-action residual is its own layer, zero at the
        // start.
        let outputs = 1 + moves.weights() + cfg.chain_outputs(moves.chains);
        let task_only = cfg.gate_inputs == GateInputs::Task;
        let mlp = Mlp::new(width, &cfg.hidden, outputs, task_only, vb)?;
        let last = cfg.hidden.last().copied().unwrap_or(width);
        let residual = cfg
            .residual
            .then(|| linear(last, dims.actions, vb.pp(RESIDUAL)))
            .transpose()?;
        let sensed = match moves.sensed {
            Some(t) => Some([
                linear(t.input(), t.hidden, vb.pp("sensed0"))?,
                linear(t.hidden, dims.actions, vb.pp("sensed1"))?,
            ]),
            None => None,
        };
        Ok(Gated {
            mlp,
            moves,
            residual,
            sensed,
            signed: cfg.signed,
            chain_max: cfg.chain_max,
            chain_weights: cfg.chain_weights,
            actions: dims.actions,
        })
    }

    /// Q-values (rows × actions) for rows `x` and each row's z.
    pub fn forward(&self, x: &Tensor, z: Option<&Tensor>, dims: &Dims) -> Result<Tensor> {
        let (h, features) = self.mlp.forward(x, z, dims)?;
        let m = self.moves;
        let values = self.move_values(x)?;
        // Only propositions that move the sub-task (gain ≠ 0) can matter:
        // its value depends on the cell only through the distances to
        // them.
        let mask = x
            .narrow(1, m.gains, m.props)?
            .ne(0f32)?
            .to_dtype(x.dtype())?;
        let mask = if self.signed {
            x.narrow(1, m.gains, m.props)?.sign()?
        } else {
            mask
        };
        let weights = (self.raw(h.narrow(1, 1, m.props)?)? * &mask)?.unsqueeze(2)?;
        let mut gated = sum_mid(&values.broadcast_mul(&weights)?)?;
        if let Some(routes) = m.routes {
            if let Some(terms) = self.route_terms(x, &h, routes)? {
                gated = (gated + terms)?;
            }
        }
        if m.chains > 0 {
            gated = self.with_chains(x, &h, gated, dims)?;
        }
        let q = gated.broadcast_add(&h.narrow(1, 0, 1)?)?;
        match &self.residual {
            Some(r) => q + r.forward(&features)?,
            None => Ok(q),
        }
    }

    /// A raw weight as the head uses it: softplus when signed
    /// (`relu(t) + ln(1 + e^−|t|)`, stable), else as it is.
    fn raw(&self, t: Tensor) -> Result<Tensor> {
        if self.signed {
            t.relu()? + (t.abs()?.neg()?.exp()? + 1.0)?.log()?
        } else {
            Ok(t)
        }
    }

    /// m_p(s, a) for every row, proposition and action (rows × props ×
    /// actions): learned from what the agent senses, or read from the
    /// observation's columns.
    fn move_values(&self, x: &Tensor) -> Result<Tensor> {
        let (m, rows, actions) = (self.moves, x.dim(0)?, self.actions);
        let (Some([l0, l1]), Some(t)) = (&self.sensed, m.sensed) else {
            return x
                .narrow(1, m.offset, m.props * m.stride)?
                .reshape((rows, m.props, m.stride))?
                .narrow(2, m.lead, actions);
        };
        sensed_values(x, (l0, l1), t, m.props, actions)
    }

    /// The route terms Σ_pq w_pq · r_pq(s, a) of every row (rows ×
    /// actions); `None` where no row has a pair that matters.
    ///
    /// Pair (p, q) matters when p moves the sub-task and q moves what p
    /// leaves: a handful of the P² pairs per row. Those are gathered
    /// (their route values and weights) rather than weighing every pair,
    /// which would cost P² · actions per row.
    fn route_terms(&self, x: &Tensor, h: &Tensor, routes: usize) -> Result<Option<Tensor>> {
        let (m, rows, actions) = (self.moves, x.dim(0)?, self.actions);
        let pairs = m.props * m.props;
        // One contiguous copy (a block per row) and a slice per row:
        // `to_vec2` on the narrowed view walks it element by element.
        let width = m.props + pairs;
        let flat = x
            .narrow(1, m.gains, width)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let gains: Vec<&[f32]> = flat.chunks_exact(width).collect();
        // Pairs in ascending k = p · props + q, only for p with g[p] ≠ 0.
        let active: Vec<Vec<u32>> = gains
            .iter()
            .map(|g| {
                (0..m.props)
                    .filter(|&p| g[p] != 0.0)
                    .flat_map(|p| p * m.props..(p + 1) * m.props)
                    .filter(|&k| g[m.props + k] != 0.0)
                    .map(|k| k as u32)
                    .collect()
            })
            .collect();
        let k = active.iter().map(Vec::len).max().unwrap_or(0);
        if k == 0 {
            return Ok(None);
        }
        let mut pair_idx = Vec::with_capacity(rows * k);
        let mut cols = Vec::with_capacity(rows * k * actions);
        let mut valid = Vec::with_capacity(rows * k);
        for (row, a) in active.iter().enumerate() {
            for slot in 0..k {
                let pair = a.get(slot).copied();
                let sign = match (pair, self.signed) {
                    (None, _) => 0.0,
                    (Some(_), false) => 1.0,
                    (Some(k), true) => {
                        let g = &gains[row];
                        let p = k as usize / m.props;
                        g[p].signum() * g[m.props + k as usize].signum()
                    }
                };
                valid.push(sign);
                let pair = pair.unwrap_or(0);
                pair_idx.push(pair);
                let base = (routes + pair as usize * actions) as u32;
                cols.extend((0..actions as u32).map(|j| base + j));
            }
        }
        let dev = x.device();
        let cols = Tensor::from_vec(cols, (rows, k * actions), dev)?;
        let pair_idx = Tensor::from_vec(pair_idx, (rows, k), dev)?;
        let valid = Tensor::from_vec(valid, (rows, k), dev)?.to_dtype(x.dtype())?;
        let values = x.gather(&cols, 1)?.reshape((rows, k, actions))?;
        let weights = (self.raw(
            h.narrow(1, 1 + m.props, pairs)?
                .contiguous()?
                .gather(&pair_idx, 1)?,
        )? * valid)?
            .unsqueeze(2)?;
        sum_mid(&values.broadcast_mul(&weights)?).map(Some)
    }

    /// `gated` with each row's three-goal chains: a row with chains weighs
    /// them alone, since the nearer goals' terms would pull towards the
    /// first goal nearest in one or two steps, which is what the third
    /// goal overrules (CHANGELOG.md: three-goal chains).
    fn with_chains(&self, x: &Tensor, h: &Tensor, gated: Tensor, dims: &Dims) -> Result<Tensor> {
        let (m, rows, actions) = (self.moves, x.dim(0)?, self.actions);
        // Each slot: [sign, value per action]; an empty slot's sign is 0,
        // so it adds nothing whatever its weight.
        let block = x
            .narrow(1, dims.obs + dims.enc, m.chains * (1 + actions))?
            .reshape((rows, m.chains, 1 + actions))?;
        let sign = block.narrow(2, 0, 1)?;
        let sign = if self.signed { sign } else { sign.abs()? };
        let values = block.narrow(2, 1, actions)?;
        let shallow = (1.0 - sum_mid(&sign.abs()?)?.clamp(0f32, 1f32)?)?;
        let gated = gated.broadcast_mul(&shallow)?;
        let at = 1 + m.weights();
        let weights = match self.chain_weights {
            ChainWeights::Slot => self
                .raw(h.narrow(1, at, m.chains)?)?
                .unsqueeze(2)?
                .broadcast_mul(&sign)?,
            ChainWeights::Shared => {
                // rows × 1 × 1 each: the weight of the chains that move
                // the task on (sign +1), and of those that fail it (−1).
                let w = self.raw(h.narrow(1, at, 2)?)?.unsqueeze(2)?;
                let on = sign.relu()?.broadcast_mul(&w.narrow(1, 0, 1)?)?;
                let fail = sign.neg()?.relu()?.broadcast_mul(&w.narrow(1, 1, 1)?)?;
                (on - fail)?
            }
        };
        let terms = values.broadcast_mul(&weights)?;
        if self.chain_max && self.signed {
            // Chains that move the task on are alternative orders of its
            // goals: a move is worth what the best one makes of it. Those
            // that fail it are penalties, and add up.
            let best = terms.relu()?.max(1)?;
            let penalties = sum_mid(&terms.minimum(0f32)?)?;
            (gated + best)? + penalties
        } else {
            gated + sum_mid(&terms)?
        }
    }
}

/// A sensor observation's m_p(s, ·) (rows × props × actions): the network
/// `l0`, `l1` over each proposition's [walls, channel, compass].
fn sensed_values(
    x: &Tensor,
    (l0, l1): (&Linear, &Linear),
    t: Sensed,
    props: usize,
    actions: usize,
) -> Result<Tensor> {
    let (rows, w, p) = (x.dim(0)?, t.window, props);
    let walls = x
        .narrow(1, 0, w)?
        .unsqueeze(1)?
        .broadcast_as((rows, p, w))?;
    let channels = x.narrow(1, w, p * w)?.reshape((rows, p, w))?;
    let compass = x
        .narrow(1, w + p * w, p * t.compass)?
        .reshape((rows, p, t.compass))?;
    let input = Tensor::cat(&[&walls, &channels, &compass], 2)?.reshape((rows * p, t.input()))?;
    l1.forward(&l0.forward(&input)?.relu()?)?
        .reshape((rows, p, actions))
}

#[cfg(test)]
mod tests {
    use crate::{ChainWeights, Dims, GateInputs, Head, ModelConfig, MoveValues, QNet, Sensed};
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    /// The Q-values of one input row, without a context.
    fn q_of(net: &QNet, x: Vec<f32>) -> Vec<f32> {
        let width = x.len();
        let x = Tensor::from_vec(x, (1, width), &Device::Cpu).unwrap();
        net.q(&x, None, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    #[test]
    fn the_gated_head_follows_the_moves_of_the_propositions_that_matter() {
        // Observation: two propositions' blocks [γ^d, m(up), m(right),
        // m(down), m(left)]; encoding: [g(φ), gain(p0), gain(p1)].
        let dims = Dims {
            obs: 10,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 11,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            residual: false,
            gate_inputs: GateInputs::Full,
            signed: false,
            chain_max: true,
            chain_weights: ChainWeights::Shared,
            sensed: false,
            film_hidden: 64,
            joint: vec![],
            gnn: None,
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // Baseline 0.5, both weights 1, whatever the input.
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((3, 13), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.5f32, 1.0, 1.0], &dev).unwrap(),
        )
        .unwrap();
        let m0 = [0.9f32, 0.81, 0.729, 0.81];
        let m1 = [0.5f32, 0.2, 0.3, 0.1];
        let row = |gains: [f32; 2]| {
            let mut x = vec![0.9];
            x.extend(m0);
            x.push(0.4);
            x.extend(m1);
            x.extend([0.9, gains[0], gains[1]]);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        // Only p0 moves the sub-task: Q = 0.5 + m0, p1's distances ignored.
        let want: Vec<f32> = m0.iter().map(|m| 0.5 + m).collect();
        assert!(close(&row([1.0, 0.0]), &want));
        // Both move it (a failing step counts too): Q = 0.5 + m0 + m1.
        let want: Vec<f32> = m0.iter().zip(m1).map(|(a, b)| 0.5 + a + b).collect();
        assert!(close(&row([1.0, -1.0]), &want));
    }

    #[test]
    fn sensed_move_values_are_one_network_over_each_propositions_view() {
        // A sensor observation of a 1-cell window: [wall, chan p0, chan
        // p1, compass p0 (2), compass p1 (2)]; encoding [g, gain(p0),
        // gain(p1)].
        let dims = Dims {
            obs: 7,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 0,
                lead: 0,
                gains: 8,
                routes: None,
                chains: 0,
                sensed: Some(Sensed {
                    window: 1,
                    compass: 2,
                    hidden: 8,
                }),
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![16],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            ..ModelConfig::default()
        };
        let vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // The MLP reads the task only; the trunk reads [wall, chan, compass].
        assert_eq!(QNet::input_width(&dims, &cfg), 3);
        let row = |p0: [f32; 3], p1: [f32; 3], gains: [f32; 2]| {
            let x = vec![
                0.0, p0[0], p1[0], p0[1], p0[2], p1[1], p1[2], 0.9, gains[0], gains[1],
            ];
            q_of(&net, x)
        };
        let (near, far) = ([1.0, 0.0, 0.0], [0.0, 0.5, -0.5]);
        // Only p0 moves the sub-task: what is sensed of p1 does not matter.
        assert_eq!(row(near, far, [1.0, 0.0]), row(near, near, [1.0, 0.0]));
        assert_ne!(row(near, far, [1.0, 0.0]), row(far, far, [1.0, 0.0]));
        // One network for both goals: [wall, channel, compass] → hidden →
        // a value per action.
        let data = vars.data().lock().unwrap();
        assert_eq!(data["sensed0.weight"].dims(), [8, 4]);
        assert_eq!(data["sensed1.weight"].dims(), [4, 8]);
    }

    #[test]
    fn route_weights_count_only_pairs_whose_both_goals_move_the_sub_task() {
        // Observation: two propositions' blocks of 5, then the four pairs'
        // route values; encoding: [g, gain(p0), gain(p1), gain(p, q) × 4].
        let dims = Dims {
            obs: 26,
            enc: 7,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 27,
                routes: Some(10),
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            residual: false,
            gate_inputs: GateInputs::Full,
            signed: false,
            chain_max: true,
            chain_weights: ChainWeights::Shared,
            sensed: false,
            film_hidden: 64,
            joint: vec![],
            gnn: None,
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // Baseline 0.5, every weight 1.
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((7, 17), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.5f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], &dev).unwrap(),
        )
        .unwrap();
        let route = |pair: usize| [0.1f32, 0.2, 0.3, 0.4].map(|v| v + pair as f32);
        let m0 = [0.9f32, 0.8, 0.7, 0.6];
        let q = |first: [f32; 2], second: [f32; 4]| {
            // p0's block carries m0, p1's zeros.
            let mut x = vec![0.5];
            x.extend(m0);
            x.extend([0.0; 5]);
            for pair in 0..4 {
                x.extend(route(pair));
            }
            x.push(0.9);
            x.extend(first);
            x.extend(second);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: [f32; 4]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        // p0 then p1: p0's distance and pair (0, 1) count, not (1, 0)
        // though it has a gain.
        let want: Vec<f32> = route(1).iter().zip(m0).map(|(r, m)| 0.5 + r + m).collect();
        assert!(close(
            &q([1.0, 0.0], [0.0, 2.0, 1.0, 0.0]),
            want.try_into().unwrap()
        ));
        // p1 (whose block is zeros) then p0.
        assert!(close(
            &q([0.0, 1.0], [0.0, 2.0, 1.0, 0.0]),
            route(2).map(|v| v + 0.5)
        ));
        // Nothing moves it: the baseline alone.
        assert!(close(&q([0.0, 0.0], [1.0, 1.0, 1.0, 1.0]), [0.5; 4]));
        // p0 finishes it: its own distance counts, no route.
        assert!(close(&q([1.0, 0.0], [0.0; 4]), m0.map(|v| v + 0.5)));
    }

    #[test]
    fn task_gated_weights_ignore_the_cell_but_its_distances() {
        // One proposition: window flags and γ^d (columns 0–1), the move
        // values (2–5); encoding [g, gain] (6–7).
        let dims = Dims {
            obs: 6,
            enc: 2,
            actions: 4,
            moves: Some(MoveValues {
                offset: 1,
                props: 1,
                stride: 5,
                lead: 1,
                gains: 7,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let q = |gate_inputs, rows: [[f32; 8]; 2]| {
            let cfg = ModelConfig {
                hidden: vec![8],
                context_len: 0,
                context_dim: 0,
                head: Head::Gated,
                residual: false,
                gate_inputs,
                signed: false,
                chain_max: true,
                chain_weights: ChainWeights::Shared,
                sensed: false,
                film_hidden: 64,
                joint: vec![],
                gnn: None,
            };
            let vars = VarMap::new();
            let dev = Device::Cpu;
            let net =
                QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            let x = Tensor::from_vec(rows.concat(), (2, 8), &dev).unwrap();
            net.q(&x, None, None).unwrap().to_vec2::<f32>().unwrap()
        };
        let here = [1.0, 0.9, 0.81, 0.729, 0.81, 0.9, 0.9, 1.0];
        // Another cell (other walls, farther) with the same move values.
        let there = [0.0, 0.5, 0.81, 0.729, 0.81, 0.9, 0.9, 1.0];
        let task = q(GateInputs::Task, [here, there]);
        assert_eq!(task[0], task[1]);
        let full = q(GateInputs::Full, [here, there]);
        assert_ne!(full[0], full[1]);
    }

    #[test]
    fn chain_slots_weigh_the_best_chain_and_empty_ones_nothing() {
        // One proposition's block of 5, encoding [g, gain], then two chain
        // slots of [sign, value per action].
        let dims = Dims {
            obs: 5,
            enc: 2,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 1,
                stride: 5,
                lead: 1,
                gains: 6,
                routes: None,
                chains: 2,
                sensed: None,
            }),
        };
        assert_eq!(dims.width(), 17);
        let q = |signed: bool, chain_weights: ChainWeights, slots: [f32; 10]| {
            let cfg = ModelConfig {
                hidden: vec![],
                context_len: 0,
                context_dim: 0,
                signed,
                chain_weights,
                head: Head::Gated,
                ..ModelConfig::default()
            };
            let mut vars = VarMap::new();
            let dev = Device::Cpu;
            let net =
                QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            // Baseline 0.5, the proposition's weight 0, then 2 and 3: the
            // slots' weights, or the shared ones (moving the task on,
            // failing it).
            vars.set_one(
                "q_out.weight",
                Tensor::zeros((4, 2), DType::F32, &dev).unwrap(),
            )
            .unwrap();
            vars.set_one(
                "q_out.bias",
                Tensor::new(&[0.5f32, 0.0, 2.0, 3.0], &dev).unwrap(),
            )
            .unwrap();
            let mut x = vec![0.9, 0.1, 0.2, 0.3, 0.4, 0.9, 1.0];
            x.extend(slots);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        let c = [0.9f32, 0.8, 0.7, 0.6];
        // Slot 0 holds a chain, which replaces the proposition's term;
        // slot 1 is empty (sign 0) whatever it holds.
        let mut slots = [0.0; 10];
        slots[0] = 1.0;
        slots[1..5].copy_from_slice(&c);
        slots[6..10].copy_from_slice(&[5.0; 4]);
        let want: Vec<f32> = c.iter().map(|v| 0.5 + 2.0 * v).collect();
        for w in [ChainWeights::Slot, ChainWeights::Shared] {
            assert!(close(&q(false, w, slots), &want));
        }
        // Signed: softplus of the weight, times the chain's sign; a chain
        // that fails the task takes slot 0's weight, or the shared weight
        // of failing chains.
        let softplus = |v: f32| (1.0 + v.exp()).ln();
        slots[0] = -1.0;
        let m = [0.1f32, 0.2, 0.3, 0.4];
        for (w, fail) in [(ChainWeights::Slot, 2.0), (ChainWeights::Shared, 3.0)] {
            let want: Vec<f32> = c.iter().map(|v| 0.5 - softplus(fail) * v).collect();
            assert!(close(&q(true, w, slots), &want), "{:?}", q(true, w, slots));
            // No chain in the row: the proposition's term alone.
            let want: Vec<f32> = m.iter().map(|m| 0.5 + softplus(0.0) * m).collect();
            assert!(close(&q(true, w, [0.0; 10]), &want));
        }
        // Two chains that move the task on: the better one per action, not
        // their sum; with shared weights, the one whose route is better.
        let d = [0.5f32, 0.95, 0.1, 0.7];
        let mut slots = [0.0; 10];
        slots[0] = 1.0;
        slots[1..5].copy_from_slice(&c);
        slots[5] = 1.0;
        slots[6..10].copy_from_slice(&d);
        let want: Vec<f32> = c
            .iter()
            .zip(d)
            .map(|(a, b)| 0.5 + (softplus(2.0) * a).max(softplus(3.0) * b))
            .collect();
        let got = q(true, ChainWeights::Slot, slots);
        assert!(close(&got, &want), "{got:?}");
        let want: Vec<f32> = c
            .iter()
            .zip(d)
            .map(|(a, b)| 0.5 + softplus(2.0) * a.max(b))
            .collect();
        let got = q(true, ChainWeights::Shared, slots);
        assert!(close(&got, &want), "{got:?}");
    }

    #[test]
    fn signed_weights_follow_the_gains_whatever_the_network_says() {
        // Two propositions' blocks of 5; encoding [g, gain(p0), gain(p1)].
        let dims = Dims {
            obs: 10,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 11,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            ..ModelConfig::default()
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // The network asks for weights −3 (p0) and +2 (p1).
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((3, 3), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.0f32, -3.0, 2.0], &dev).unwrap(),
        )
        .unwrap();
        let m0 = [0.9f32, 0.81, 0.729, 0.81];
        let m1 = [0.5f32, 0.2, 0.3, 0.1];
        let q = |gains: [f32; 2]| {
            let mut x = vec![0.9];
            x.extend(m0);
            x.push(0.4);
            x.extend(m1);
            x.extend([0.9, gains[0], gains[1]]);
            q_of(&net, x)
        };
        let softplus = |v: f32| (1.0 + v.exp()).ln();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        // p0 moves the task on: its weight is softplus(−3) > 0, not −3.
        let want: Vec<f32> = m0.iter().map(|m| softplus(-3.0) * m).collect();
        assert!(close(&q([1.0, 0.0]), &want));
        // p1 fails the task: its weight is −softplus(2) < 0.
        let want: Vec<f32> = m1.iter().map(|m| -softplus(2.0) * m).collect();
        assert!(close(&q([0.0, -1.0]), &want));
    }
}
