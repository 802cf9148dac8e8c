//! The simultaneous sub-task double-DQN update (eq. 2, eq. 4, Alg. 2
//! lines 1–19).
//!
//! Every sampled transition (s, a, s', L(s')) updates every sub-task φ̃ (or
//! a random subset) as if it were the one being solved: φ̃' =
//! table\[φ̃\]\[L(s')\], R̃ from eq. 2, and the target
//! y = R̃ + γ Q_φ̃'(s', argmax_a' Q_φ̃'(s', a', z'; θ), z'; θ⁻), or y = R̃
//! when φ̃' is true or false or s' is a dead end. All (transition,
//! sub-task) pairs go through one batched forward.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{ParamsAdamW, VarBuilder, VarMap};
use ltl::SubtaskId;
use rand::{Rng, RngExt, SeedableRng};
use replay::{Ring, Store};

use crate::batch::Tables;
pub use job::LearnerConfig;
use job::checkpoint::RESUME_UPDATES;
use net::{
    Adam, Batch, ContextShape, Dims, Extra, Factored, Groups, Head, QNet, save_vars, vars_bytes,
};

/// Each variable's gradient, by name.
pub type Gradients = HashMap<String, Vec<f32>>;

/// The learner: θ, θ⁻, the optimiser and the update.
pub struct Learner {
    cfg: LearnerConfig,
    dims: Dims,
    device: Device,
    online_vars: VarMap,
    online: QNet,
    target_vars: VarMap,
    target: QNet,
    opt: Adam,
    rng: rand::rngs::SmallRng,
    updates: u64,
    /// The hand-written factored update, for the networks it covers
    /// (`None`: candle's autograd).
    factored: Option<Factored>,
    /// Counts writes of θ⁻, so that the factored update knows when its
    /// copies of θ⁻'s weights are stale.
    target_epoch: u64,
}

impl Learner {
    /// A fresh learner; `seed` fixes the initial weights and the sampling.
    pub fn new(dims: Dims, cfg: LearnerConfig, seed: u64) -> Result<Learner> {
        let device = Device::Cpu;
        let online_vars = VarMap::new();
        let online = QNet::new(
            dims,
            &cfg.model,
            VarBuilder::from_varmap(&online_vars, DType::F32, &device),
        )?;
        net::vars::seed(&online_vars, cfg.model.context_dim, seed)?;
        let target_vars = VarMap::new();
        let target = QNet::new(
            dims,
            &cfg.model,
            VarBuilder::from_varmap(&target_vars, DType::F32, &device),
        )?;
        let opt = Adam::new(
            &online_vars,
            ParamsAdamW {
                lr: cfg.lr,
                eps: cfg.adam_eps,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let factored = cfg
            .factored
            .then(|| Factored::new(dims, &cfg.model, &online_vars, &target_vars))
            .flatten();
        let mut learner = Learner {
            cfg,
            dims,
            device,
            online_vars,
            online,
            target_vars,
            target,
            opt,
            rng: rand::rngs::SmallRng::seed_from_u64(seed ^ 0x5EED),
            updates: 0,
            factored,
            target_epoch: 0,
        };
        learner.sync_target()?;
        Ok(learner)
    }

    /// The settings.
    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    /// The input sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Changes Adam's learning rate from here on.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.opt.set_learning_rate(lr);
        self.cfg.lr = lr;
    }

    /// How this network's context sequences are laid out.
    pub fn context_shape(&self) -> ContextShape {
        self.dims.context_shape(self.cfg.model.context_len)
    }

    /// The online network's variables (for saving and broadcasting).
    pub fn vars(&self) -> &VarMap {
        &self.online_vars
    }

    /// Copies θ into θ⁻.
    pub fn sync_target(&mut self) -> Result<()> {
        net::vars::copy(&self.online_vars, &self.target_vars)?;
        self.target_epoch += 1;
        Ok(())
    }

    fn tensor(&self, data: &[f32], shape: (usize, usize)) -> Result<Tensor> {
        Tensor::from_slice(data, shape, &self.device)
    }

    fn contexts(&self, net: &QNet, seq: &[f32], transitions: usize) -> Result<Option<Tensor>> {
        if !self.cfg.model.has_context() {
            return Ok(None);
        }
        let h = self.cfg.model.context_len;
        let seq = Tensor::from_slice(
            seq,
            (transitions, h, self.dims.context_step()),
            &self.device,
        )?;
        net.context(&seq)
    }

    /// Whether this learner's batches are laid out per transition
    /// ([`Batch::compact`]): under the `film` head.
    pub fn lays_out_compact(&self) -> bool {
        self.cfg.model.head == Head::Film
    }

    /// The input rows of a batch (`next`: of s'), as a tensor.
    fn inputs(&self, b: &Batch, next: bool) -> Result<Tensor> {
        let data = if next { &b.next_x } else { &b.x };
        if b.compact {
            if !self.lays_out_compact() {
                candle_core::bail!("a compact batch needs the film head");
            }
            return self.tensor(data, (b.transitions, self.dims.obs));
        }
        self.tensor(data, (b.rows, self.dims.width()))
    }

    /// How a batch's rows share work (`next`: those of `next_x`).
    fn groups(&self, b: &Batch, next: bool) -> Result<Groups> {
        let first = if b.compact {
            None
        } else {
            let mut first = Vec::with_capacity(b.transitions);
            for (row, &t) in b.transition.iter().enumerate() {
                if t as usize == first.len() {
                    first.push(row as u32);
                }
            }
            Some(Tensor::from_vec(first, b.transitions, &self.device)?)
        };
        let classes = if self.lays_out_compact() {
            let enc = self.dims.enc;
            let n = b.encodings.len().checked_div(enc).unwrap_or(0);
            let class = if next { &b.next_class } else { &b.class };
            Some((
                self.tensor(&b.encodings, (n, enc))?,
                Tensor::from_slice(class, b.rows, &self.device)?,
            ))
        } else {
            None
        };
        Ok(Groups {
            first,
            transition: Tensor::from_slice(&b.transition, b.rows, &self.device)?,
            classes,
        })
    }

    /// The double-DQN targets y of a batch (no gradient).
    pub fn targets(&self, b: &Batch) -> Result<Tensor> {
        let next_x = self.inputs(b, true)?;
        let groups = self.groups(b, true)?;
        let z_online = self.contexts(&self.online, &b.next_context, b.transitions)?;
        let z_target = self.contexts(&self.target, &b.next_context, b.transitions)?;
        let best = self
            .online
            .q(&next_x, z_online.as_ref(), Some(&groups))?
            .argmax_keepdim(1)?;
        let q_next = self
            .target
            .q(&next_x, z_target.as_ref(), Some(&groups))?
            .gather(&best, 1)?
            .squeeze(1)?;
        let reward = Tensor::from_slice(&b.reward, b.rows, &self.device)?;
        let bootstrap = Tensor::from_slice(&b.bootstrap, b.rows, &self.device)?;
        let y = (reward + (q_next * bootstrap)?.affine(self.cfg.gamma, 0.0)?)?;
        if !self.cfg.bound_targets || b.low.is_empty() {
            return Ok(y.detach());
        }
        let low = Tensor::from_slice(&b.low, b.rows, &self.device)?;
        let high = Tensor::from_slice(&b.high, b.rows, &self.device)?;
        Ok(y.maximum(&low)?.minimum(&high)?.detach())
    }

    /// The Huber TD loss of every row of a batch (with gradient).
    fn row_losses(&self, b: &Batch) -> Result<Tensor> {
        let y = self.targets(b)?;
        let x = self.inputs(b, false)?;
        let groups = self.groups(b, false)?;
        let z = self.contexts(&self.online, &b.context, b.transitions)?;
        let action = Tensor::from_slice(&b.action, (b.rows, 1), &self.device)?;
        let q = self
            .online
            .q(&x, z.as_ref(), Some(&groups))?
            .gather(&action, 1)?
            .squeeze(1)?;
        huber(&(q - y)?, self.cfg.huber)
    }

    /// One gradient step on `loss`, then the target sync when it is due.
    fn descend(&mut self, loss: &Tensor) -> Result<f32> {
        self.opt.backward_step(loss)?;
        self.updates += 1;
        if self.updates % self.cfg.target_sync.max(1) == 0 {
            self.sync_target()?;
        }
        loss.to_scalar::<f32>()
    }

    /// One gradient step on a batch; returns the loss.
    pub fn step(&mut self, b: &Batch) -> Result<f32> {
        if self.cfg.lr_decay > 0 {
            let t = self.updates.saturating_sub(self.cfg.lr_decay_after) as f64
                / self.cfg.lr_decay as f64;
            self.opt.set_learning_rate(self.cfg.lr / (1.0 + t));
        }
        if let Some(loss) = self.factored_loss(b)? {
            let f = self.factored.as_ref().expect("the factored update ran");
            self.opt.step_with(f.names(), f.grads())?;
            self.updates += 1;
            if self.updates % self.cfg.target_sync.max(1) == 0 {
                self.sync_target()?;
            }
            return Ok(loss);
        }
        let loss = self.row_losses(b)?.mean_all()?;
        self.descend(&loss)
    }

    /// The factored update's loss of `b`, its gradients left in the
    /// factored state; `None` where it does not cover the network or batch.
    fn factored_loss(&mut self, b: &Batch) -> Result<Option<f32>> {
        let Some(f) = self.factored.as_mut().filter(|_| b.compact) else {
            return Ok(None);
        };
        f.loss_and_grads(
            b,
            self.cfg.gamma as f32,
            self.cfg.huber,
            self.cfg.bound_targets,
            self.target_epoch,
        )
        .map(Some)
    }

    /// Whether [`Learner::step`] takes the hand-written factored update
    /// ([`net::factored`]) for compact batches.
    pub fn is_factored(&self) -> bool {
        self.factored.is_some()
    }

    /// The mean TD loss of `b` and its gradient by each of θ's variables
    /// by candle's autograd, as `step` would descend it without the
    /// factored update. For tests and checks.
    pub fn autograd_loss_and_grads(&self, b: &Batch) -> Result<(f32, Gradients)> {
        let loss = self.row_losses(b)?.mean_all()?;
        let grads = loss.backward()?;
        let mut out = HashMap::new();
        for (name, var) in net::vars::lock(&self.online_vars).iter() {
            if let Some(g) = grads.get(var) {
                out.insert(name.clone(), g.flatten_all()?.to_vec1::<f32>()?);
            }
        }
        Ok((loss.to_scalar::<f32>()?, out))
    }

    /// The mean TD loss of `b` and its gradients by the factored update
    /// (`None` where the network or the batch is not one it covers).
    pub fn factored_loss_and_grads(&mut self, b: &Batch) -> Result<Option<(f32, Gradients)>> {
        let Some(loss) = self.factored_loss(b)? else {
            return Ok(None);
        };
        let f = self.factored.as_ref().expect("the factored update ran");
        let grads = f
            .names()
            .iter()
            .cloned()
            .zip(f.grads().iter().cloned())
            .collect();
        Ok(Some((loss, grads)))
    }

    /// One adaptation step (eq. 6): the TD loss on the new data (if any),
    /// plus the β-weighted TD loss on old data (`betas`, one per
    /// transition of `meta`), plus η ‖θ − θ_meta‖² towards `anchor`.
    /// Returns the loss.
    pub fn adapt_step(
        &mut self,
        new: Option<&Batch>,
        meta: Option<(&Batch, &[f32])>,
        anchor: Option<(&HashMap<String, Tensor>, f64)>,
    ) -> Result<f32> {
        // A constant rate, whatever training's schedule left Adam at.
        self.opt.set_learning_rate(self.cfg.lr);
        let mut loss = match new {
            Some(new) => self.row_losses(new)?.mean_all()?,
            None => Tensor::zeros((), DType::F32, &self.device)?,
        };
        if let Some((b, betas)) = meta {
            let per_row: Vec<f32> = b.transition.iter().map(|&t| betas[t as usize]).collect();
            let w = Tensor::from_vec(per_row, b.rows, &self.device)?;
            loss = (loss + (self.row_losses(b)? * w)?.mean_all()?)?;
        }
        if let Some((theta, eta)) = anchor.filter(|(_, eta)| *eta > 0.0) {
            let mut prox = Tensor::zeros((), DType::F32, &self.device)?;
            for (name, var) in net::vars::lock(&self.online_vars).iter() {
                let Some(t) = theta.get(name) else {
                    candle_core::bail!("the anchor has no tensor '{name}'");
                };
                prox = (prox + (var.as_tensor() - t)?.sqr()?.sum_all()?)?;
            }
            loss = (loss + prox.affine(eta, 0.0)?)?;
        }
        self.descend(&loss)
    }

    /// A copy of θ, detached: the anchor of the proximal term.
    pub fn weights(&self) -> Result<HashMap<String, Tensor>> {
        net::vars::snapshot(&self.online_vars)
    }

    /// The context z of each of `n` sequences laid out as [`context_seq`](crate::context_seq)
    /// writes them (n × context_dim, row-major); `None` without a context.
    pub fn context_features(&self, seq: &[f32], n: usize) -> Result<Option<Vec<f32>>> {
        self.contexts(&self.online, seq, n)?
            .map(|z| z.flatten_all()?.to_vec1::<f32>())
            .transpose()
    }

    /// Samples a batch from `ring` against every sub-task, or a random
    /// subset; `None` while the ring is empty.
    pub fn sample_batch(&mut self, ring: &Ring, tables: &Tables<'_>) -> Option<Batch> {
        if ring.is_empty() {
            return None;
        }
        let mut slots = Vec::new();
        ring.sample(&mut self.rng, self.cfg.batch_size, &mut slots);
        Some(self.batch_on(ring, &slots, tables))
    }

    /// Lays out `slots` of `ring` against every sub-task or a random subset
    /// (drawn here): the batch of one update. A learner fed by a replay
    /// shard calls this on the shard's sample.
    pub fn batch_on(&mut self, ring: &impl Store, slots: &[usize], tables: &Tables<'_>) -> Batch {
        let all: Vec<SubtaskId> = tables.subtasks.ids().collect();
        let chosen = choose(&mut self.rng, all, self.cfg.subtasks_per_batch);
        let tables = Tables {
            compact: self.lays_out_compact(),
            ..*tables
        };
        crate::batch::lay_out(
            ring,
            slots,
            self.cfg.relabel,
            &chosen,
            &tables,
            self.context_shape(),
        )
    }

    /// Samples a batch from `ring` and takes one gradient step. `None`
    /// while the ring is empty.
    pub fn update(&mut self, ring: &Ring, tables: &Tables<'_>) -> Result<Option<f32>> {
        if ring.is_empty() {
            return Ok(None);
        }
        let mut slots = Vec::new();
        ring.sample(&mut self.rng, self.cfg.batch_size, &mut slots);
        let batch = self.batch_for_step(ring, &slots, tables);
        self.step(&batch).map(Some)
    }

    /// [`Learner::batch_on`] for [`Learner::step`] alone: under the
    /// factored update, without the dense context windows it does not read
    /// (candle's paths, adaptation among them, need [`Learner::batch_on`]'s).
    pub fn batch_for_step(
        &mut self,
        ring: &impl Store,
        slots: &[usize],
        tables: &Tables<'_>,
    ) -> Batch {
        let tables = Tables {
            dense_context: tables.dense_context && !self.is_factored(),
            ..*tables
        };
        self.batch_on(ring, slots, &tables)
    }

    /// Q-values (rows × actions, row-major) of the online network for rows
    /// of observation ⊕ encoding, with a context sequence per row when the
    /// network has one.
    pub fn q_values(&self, x: &[f32], rows: usize, context: &[f32]) -> Result<Vec<f32>> {
        let width = self.dims.width();
        let x = self.tensor(x, (rows, width))?;
        let z = self.contexts(&self.online, context, rows)?;
        self.online
            .q(&x, z.as_ref(), None)?
            .flatten_all()?
            .to_vec1::<f32>()
    }

    /// Writes θ, and `extra` tensors, as safetensors with `metadata` (what
    /// a reader needs to rebuild the model).
    pub fn save(
        &self,
        path: &Path,
        extra: &[Extra],
        metadata: HashMap<String, String>,
    ) -> Result<()> {
        save_vars(&self.online_vars, extra, path, metadata)
    }

    /// θ as the bytes of a safetensors file: what a learner broadcasts to
    /// its actors.
    pub fn weights_bytes(&self) -> Result<Vec<u8>> {
        vars_bytes(&self.online_vars, &[], HashMap::new())
    }

    /// What training needs, beyond θ, to go on exactly where it stopped:
    /// θ⁻ (as `target.NAME`) and Adam's moments as tensors, and the update
    /// and Adam step counts as metadata. [`Learner::resume`] takes it back.
    pub fn resume_state(&self) -> Result<(Vec<Extra>, HashMap<String, String>)> {
        let mut extra = Vec::new();
        let flat = |t: &Tensor| -> Result<(Vec<usize>, Vec<f32>)> {
            Ok((t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?))
        };
        {
            let target = net::vars::lock(&self.target_vars);
            let mut names: Vec<&String> = target.keys().collect();
            names.sort();
            for name in names {
                let (shape, values) = flat(target[name].as_tensor())?;
                extra.push((format!("{RESUME_TARGET}{name}"), shape, values));
            }
        }
        for (name, t) in self.opt.state() {
            let (shape, values) = flat(&t)?;
            extra.push((name, shape, values));
        }
        let meta = HashMap::from([
            (RESUME_UPDATES.to_string(), self.updates.to_string()),
            (
                "resume.adam_steps".to_string(),
                self.opt.steps().to_string(),
            ),
        ]);
        Ok((extra, meta))
    }

    /// Goes on from a checkpoint with θ and [`Learner::resume_state`]: θ,
    /// θ⁻, Adam's moments and the counts are all the checkpoint's.
    pub fn resume(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        meta: &HashMap<String, String>,
    ) -> Result<()> {
        let count = |k: &str| -> Result<u64> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| candle_core::Error::Msg(format!("the checkpoint has no '{k}'")))
        };
        let (updates, adam_steps) = (count(RESUME_UPDATES)?, count("resume.adam_steps")?);
        self.load_weights(tensors)?;
        {
            let target = net::vars::lock(&self.target_vars);
            for (name, var) in target.iter() {
                let key = format!("{RESUME_TARGET}{name}");
                let Some(t) = tensors.get(&key) else {
                    candle_core::bail!("the checkpoint has no tensor '{key}'");
                };
                var.set(t)?;
            }
        }
        self.target_epoch += 1;
        self.opt.restore(tensors, adam_steps)?;
        self.updates = updates;
        // The sampling goes on from a stream of its own.
        self.rng = rand::rngs::SmallRng::seed_from_u64(updates ^ 0x5EED_0000_5EED);
        Ok(())
    }

    /// Sets the variables of θ (and θ⁻) that `tensors` names, leaving the
    /// rest as they are (a pre-trained part of the network); returns how
    /// many it set.
    pub fn load_matching(&mut self, tensors: &HashMap<String, Tensor>) -> Result<usize> {
        let set = net::vars::load_matching(&self.online_vars, tensors)?;
        self.sync_target()?;
        Ok(set)
    }

    /// Loads θ (and θ⁻) from a file written by [`Learner::save`].
    pub fn load_weights(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        {
            let data = net::vars::lock(&self.online_vars);
            if let Some(name) = data.keys().find(|name| !tensors.contains_key(*name)) {
                candle_core::bail!("the checkpoint has no tensor '{name}'");
            }
        }
        self.load_matching(tensors).map(|_| ())
    }
}

/// The prefix of θ⁻'s tensors in a checkpoint that training can resume
/// from.
const RESUME_TARGET: &str = "target.";

/// The Huber loss of each entry of `d` with threshold `delta`.
fn huber(d: &Tensor, delta: f32) -> Result<Tensor> {
    let a = d.abs()?;
    let quadratic = a.minimum(delta as f64)?;
    let linear = (&a - &quadratic)?;
    (quadratic.sqr()? * 0.5)? + (linear * delta as f64)?
}

/// `k` of `all` without replacement (all of them when `k` is 0 or too big).
fn choose(rng: &mut impl Rng, mut all: Vec<SubtaskId>, k: usize) -> Vec<SubtaskId> {
    if k == 0 || k >= all.len() {
        return all;
    }
    for i in 0..k {
        let j = rng.random_range(i..all.len());
        all.swap(i, j);
    }
    all.truncate(k);
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use net::{ChainWeights, Head, ModelConfig, load_bytes, load_file};

    fn linear_learner(actions: usize) -> Learner {
        let cfg = LearnerConfig {
            model: ModelConfig {
                hidden: vec![],
                context_len: 0,
                context_dim: 0,
                head: Head::Plain,
                residual: false,
                gate_inputs: Default::default(),
                signed: false,
                chain_max: true,
                chain_weights: ChainWeights::Shared,
                sensed: false,
                film_hidden: 64,
                joint: vec![],
                gnn: None,
            },
            // The hand-computed targets below use γ = 0.9.
            gamma: 0.9,
            ..LearnerConfig::default()
        };
        Learner::new(
            Dims {
                obs: 1,
                enc: 1,
                actions,
                moves: None,
            },
            cfg,
            1,
        )
        .unwrap()
    }

    fn set(l: &mut Learner, w: &[f32], b: &[f32]) {
        let dev = Device::Cpu;
        l.online_vars
            .set_one("q_out.weight", Tensor::from_slice(w, (2, 2), &dev).unwrap())
            .unwrap();
        l.online_vars
            .set_one("q_out.bias", Tensor::from_slice(b, 2, &dev).unwrap())
            .unwrap();
    }

    #[test]
    fn the_target_is_double_dqn_on_a_hand_computed_batch() {
        let mut l = linear_learner(2);
        // θ⁻: Q = [2x0, 0.5x1]; θ: Q = [x0, x1 + 0.5].
        set(&mut l, &[2.0, 0.0, 0.0, 0.5], &[0.0, 0.0]);
        l.sync_target().unwrap();
        set(&mut l, &[1.0, 0.0, 0.0, 1.0], &[0.0, 0.5]);
        let batch = Batch {
            rows: 2,
            transitions: 2,
            x: vec![0.0; 4],
            next_x: vec![1.0, 2.0, 3.0, 1.0],
            action: vec![0, 0],
            reward: vec![0.1, 2.0],
            bootstrap: vec![1.0, 0.0],
            transition: vec![0, 1],
            ..Batch::default()
        };
        let y = l.targets(&batch).unwrap().to_vec1::<f32>().unwrap();
        // Row 0: θ picks action 1 (2.5 > 1.0); θ⁻ values it at 1.0, not its
        // own max 2.0: y = 0.1 + 0.9 * 1.0.
        assert!((y[0] - 1.0).abs() < 1e-6, "{y:?}");
        // Row 1: no bootstrap (φ̃' terminal): y = R̃.
        assert!((y[1] - 2.0).abs() < 1e-6, "{y:?}");
        // Bounded: row 0's 1.0 clamped down to 0.7, row 1's 2.0 up to 2.5.
        let bounded = Batch {
            low: vec![0.0, 2.5],
            high: vec![0.7, 3.0],
            ..batch.clone()
        };
        let y = l.targets(&bounded).unwrap().to_vec1::<f32>().unwrap();
        assert!(
            (y[0] - 0.7).abs() < 1e-6 && (y[1] - 2.5).abs() < 1e-6,
            "{y:?}"
        );
        l.cfg.bound_targets = false;
        let y = l.targets(&bounded).unwrap().to_vec1::<f32>().unwrap();
        assert!(
            (y[0] - 1.0).abs() < 1e-6 && (y[1] - 2.0).abs() < 1e-6,
            "{y:?}"
        );
    }

    /// A linear learner with learning rate `lr` and a one-row regression
    /// batch per x in `xs` (target 2x + 1 for action 0, no bootstrap).
    fn regression(lr: f64, xs: &[f32]) -> (Learner, Batch) {
        let mut l = linear_learner(2);
        l.set_learning_rate(lr);
        l.cfg.lr_decay = 0;
        let batch = Batch {
            rows: xs.len(),
            transitions: xs.len(),
            x: xs.iter().flat_map(|&x| [x, 0.0]).collect(),
            next_x: vec![0.0; 2 * xs.len()],
            action: vec![0; xs.len()],
            reward: xs.iter().map(|&x| 2.0 * x + 1.0).collect(),
            bootstrap: vec![0.0; xs.len()],
            transition: (0..xs.len() as u32).collect(),
            ..Batch::default()
        };
        (l, batch)
    }

    fn distance(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> f32 {
        a.iter()
            .map(|(k, t)| {
                (t - &b[k])
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .sum::<f32>()
            .sqrt()
    }

    #[test]
    fn a_decaying_step_size_moves_the_weights_by_its_closed_form_sum() {
        // Targets 100 away: every update's Huber gradient on the bias is
        // the same constant, so Adam's step is lr_t times one constant and
        // the bias moves by that constant times the sum of the rates.
        let bias = |l: &Learner| l.weights().unwrap()["q_out.bias"].to_vec1::<f32>().unwrap()[0];
        let moved = |decay: u64, after: u64| {
            let (mut l, mut batch) = regression(1e-2, &[0.0, 0.0]);
            l.cfg.lr_decay = decay;
            l.cfg.lr_decay_after = after;
            batch.reward = vec![100.0; 2];
            let start = bias(&l);
            for _ in 0..50 {
                l.step(&batch).unwrap();
            }
            let trained = bias(&l);
            // Adaptation steps at the constant lr, wherever training's
            // schedule left Adam.
            l.adapt_step(Some(&batch), None, None).unwrap();
            ((trained - start) as f64, (bias(&l) - trained) as f64)
        };
        let ((decayed, adapt_decayed), (constant, adapt_constant)) = (moved(10, 0), moved(0, 0));
        let (late, adapt_late) = moved(10, 20);
        // Update t (from 0) uses lr / (1 + max(0, t − after) / 10).
        let sum = |after: u64| {
            (0..50u64)
                .map(|t| 1.0 / (1.0 + t.saturating_sub(after) as f64 / 10.0))
                .sum::<f64>()
                / 50.0
        };
        for (moved, after) in [(decayed, 0), (late, 20)] {
            let (ratio, expected) = (moved / constant, sum(after));
            assert!(
                (ratio - expected).abs() < 1e-4,
                "{ratio} against {expected} (decay after {after})"
            );
        }
        for adapt in [adapt_decayed, adapt_constant, adapt_late] {
            let ratio = adapt / (constant / 50.0);
            assert!(
                (ratio - 1.0).abs() < 1e-3,
                "an adaptation step of {ratio} lr"
            );
        }
    }

    #[test]
    fn the_proximal_term_pulls_the_weights_back_to_the_anchor() {
        // x = 0 rows: the TD loss only sees the bias, so the input weight
        // moves only under the proximal term.
        let (mut l, batch) = regression(1e-2, &[0.0, 0.0]);
        let anchor = l.weights().unwrap();
        set(&mut l, &[0.5, 0.5, 0.5, 0.5], &[1.0, 0.0]);
        let w = |l: &Learner| l.weights().unwrap()["q_out.weight"].clone();
        let w0 = w(&l);
        for _ in 0..100 {
            l.adapt_step(Some(&batch), None, Some((&anchor, 0.0)))
                .unwrap();
        }
        let unmoved = (w(&l) - &w0).unwrap().abs().unwrap().max_all().unwrap();
        assert!(
            unmoved.to_scalar::<f32>().unwrap() < 1e-6,
            "η = 0 leaves it"
        );
        let before = distance(&l.weights().unwrap(), &anchor);
        for _ in 0..300 {
            l.adapt_step(Some(&batch), None, Some((&anchor, 1.0)))
                .unwrap();
        }
        let after = distance(&l.weights().unwrap(), &anchor);
        assert!(after < 0.3 * before, "{before} → {after}");
    }

    #[test]
    fn adapting_on_the_training_data_leaves_the_model_nearly_unchanged() {
        let xs = [-1.0, -0.5, 0.0, 0.5, 1.0];
        let (mut l, batch) = regression(1e-2, &xs);
        for _ in 0..3_000 {
            l.step(&batch).unwrap();
        }
        let trained = l.weights().unwrap();
        // Old data equal to the new: β = 1 everywhere, ESS = 1, η = 0.
        let betas = vec![1.0; xs.len()];
        let eta = 1.0 - crate::propensity::ess(&betas);
        let mut loss = 0.0;
        for _ in 0..200 {
            loss = l
                .adapt_step(Some(&batch), Some((&batch, &betas)), Some((&trained, eta)))
                .unwrap();
        }
        assert!(loss < 1e-6, "the trained model fits: loss {loss}");
        let moved = distance(&l.weights().unwrap(), &trained);
        assert!(moved < 1e-3, "moved {moved}");
        // The same steps on other targets do move it.
        let (_, mut other) = regression(1e-2, &[3.0, 4.0]);
        other.reward = vec![0.0, 0.0];
        for _ in 0..200 {
            l.adapt_step(Some(&other), None, None).unwrap();
        }
        assert!(distance(&l.weights().unwrap(), &trained) > 0.1);
    }

    #[test]
    fn save_then_load_gives_identical_q_values() {
        let dims = Dims {
            obs: 5,
            enc: 3,
            actions: 4,
            moves: None,
        };
        let cfg = LearnerConfig::default();
        let l = Learner::new(dims, cfg.clone(), 7).unwrap();
        let rows = 3;
        let x: Vec<f32> = (0..rows * 8).map(|i| (i as f32 * 0.37).sin()).collect();
        let ctx: Vec<f32> = (0..rows * cfg.model.context_len * dims.context_step())
            .map(|i| (i as f32 * 0.11).cos())
            .collect();
        let q = l.q_values(&x, rows, &ctx).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        let extra = [("replay.reward".to_string(), vec![3], vec![0.5, -1.0, 2.0])];
        l.save(
            &path,
            &extra,
            HashMap::from([("gamma".to_string(), "0.9".to_string())]),
        )
        .unwrap();
        let (tensors, meta) = load_file(&path).unwrap();
        assert_eq!(meta["gamma"], "0.9");
        assert_eq!(
            tensors["replay.reward"].to_vec1::<f32>().unwrap(),
            [0.5, -1.0, 2.0]
        );
        let mut other = Learner::new(dims, cfg, 8).unwrap();
        assert_ne!(
            other.q_values(&x, rows, &ctx).unwrap(),
            q,
            "a different seed is a different network"
        );
        other.load_weights(&tensors).unwrap();
        assert_eq!(other.q_values(&x, rows, &ctx).unwrap(), q);
    }

    #[test]
    fn the_same_seed_gives_the_same_network() {
        let dims = Dims {
            obs: 4,
            enc: 2,
            actions: 4,
            moves: None,
        };
        let x = vec![0.3; 6];
        let ctx = vec![0.1; 8 * dims.context_step()];
        let a = Learner::new(dims, LearnerConfig::default(), 3)
            .unwrap()
            .q_values(&x, 1, &ctx)
            .unwrap();
        let b = Learner::new(dims, LearnerConfig::default(), 3)
            .unwrap()
            .q_values(&x, 1, &ctx)
            .unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn the_context_gru_starts_uniform_in_one_over_root_hidden() {
        // PyTorch's GRU default: every weight and bias ±1/√hidden.
        let dims = Dims {
            obs: 4,
            enc: 2,
            actions: 4,
            moves: None,
        };
        let l = Learner::new(dims, LearnerConfig::default(), 3).unwrap();
        let bound = 1.0 / (l.config().model.context_dim as f32).sqrt();
        let mut seen = 0;
        for (name, t) in l.weights().unwrap() {
            if !name.starts_with("context") {
                continue;
            }
            let max = t
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                max <= bound && max > 0.9 * bound,
                "{name}: max {max}, bound {bound}"
            );
            seen += 1;
        }
        assert_eq!(seen, 4, "the GRU's two weights and two biases");
    }

    #[test]
    fn a_learner_resumed_from_its_state_steps_exactly_as_the_original() {
        let (mut a, batch) = regression(0.05, &[0.5, -1.0, 2.0]);
        // Moments, θ⁻ and counts away from their start.
        let mut cfg = a.cfg.clone();
        cfg.target_sync = 3;
        a.cfg = cfg;
        for _ in 0..7 {
            a.step(&batch).unwrap();
        }
        let (extra, meta) = a.resume_state().unwrap();
        let bytes = vars_bytes(&a.online_vars, &extra, meta).unwrap();
        let (tensors, meta) = load_bytes(&bytes).unwrap();
        let (mut b, _) = regression(0.05, &[0.0]);
        b.cfg = a.cfg.clone();
        b.resume(&tensors, &meta).unwrap();
        assert_eq!(b.updates(), 7);
        let x = [0.7f32, 0.0];
        for _ in 0..5 {
            let (la, lb) = (a.step(&batch).unwrap(), b.step(&batch).unwrap());
            assert_eq!(la, lb);
            assert_eq!(
                a.q_values(&x, 1, &[]).unwrap(),
                b.q_values(&x, 1, &[]).unwrap()
            );
            // θ⁻ too (y reads it).
            assert_eq!(
                a.targets(&batch).unwrap().to_vec1::<f32>().unwrap(),
                b.targets(&batch).unwrap().to_vec1::<f32>().unwrap()
            );
        }
        assert_eq!(b.opt.steps(), a.opt.steps());
        // A checkpoint without the state is refused, with the reason.
        let (plain, meta) =
            load_bytes(&vars_bytes(&a.online_vars, &[], HashMap::new()).unwrap()).unwrap();
        let err = b.resume(&plain, &meta).unwrap_err().to_string();
        assert!(err.contains("resume.updates"), "{err}");
    }

    #[test]
    fn a_compact_batch_gives_the_film_head_the_same_targets_and_losses() {
        use ltl::{Alphabet, Arena, Label, Shaping, Subtasks};
        use replay::{Features, Transition};
        use world::Encoding;
        let mut ar = Arena::new();
        let f = ltl::parse(&mut ar, "F(a & F(b & F c))").unwrap();
        let props: Vec<_> = ar.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let labels: Vec<_> = props
            .iter()
            .map(|&p| alphabet.id_of(Label::single(p)))
            .collect();
        let enc = Encoding::new(&st, &sh, &labels, 3);
        // 5 cells of 3 features each.
        let table: Vec<f32> = (0..15).map(|i| (i as f32 * 0.37).sin()).collect();
        let tables = |compact| Tables {
            subtasks: &st,
            shaping: &sh,
            encoding: &enc,
            chains: None,
            compact,
            dense_context: true,
            features: Features::new(3, &table),
        };
        let mut ring = Ring::new(16);
        for i in 0..8u32 {
            let label = labels[i as usize % 3].unwrap().0;
            ring.push(&Transition {
                episode: i / 4,
                cell: i % 5,
                next_cell: (i + 1) % 5,
                action: (i % 4) as u8,
                next_label: label,
                subtask: st.roots()[0].0,
                flags: Transition::flags(false, i % 4 == 3),
                ..Transition::default()
            });
        }
        let cfg = LearnerConfig {
            model: ModelConfig {
                head: Head::Film,
                hidden: vec![8],
                context_len: 2,
                context_dim: 4,
                ..ModelConfig::default()
            },
            ..LearnerConfig::default()
        };
        let dims = Dims {
            obs: 3,
            enc: enc.dim(),
            actions: 4,
            moves: None,
        };
        let mut l = Learner::new(dims, cfg, 7).unwrap();
        let slots = [0, 2, 3, 5, 6];
        let all: Vec<SubtaskId> = st.ids().collect();
        let full = crate::batch::build(&ring, &slots, &all, &tables(false), l.context_shape());
        let compact = l.batch_on(&ring, &slots, &tables(false));
        assert!(compact.compact && !full.compact);
        assert_eq!(compact.x.len(), slots.len() * 3);
        assert_eq!(full.x.len(), full.rows * (3 + enc.dim()));
        let values = |t: Tensor| t.to_vec1::<f32>().unwrap();
        let (y_full, y_compact) = (
            values(l.targets(&full).unwrap()),
            values(l.targets(&compact).unwrap()),
        );
        let (loss_full, loss_compact) = (
            values(l.row_losses(&full).unwrap()),
            values(l.row_losses(&compact).unwrap()),
        );
        assert_eq!(y_full.len(), full.rows);
        for (a, b) in y_full
            .iter()
            .zip(&y_compact)
            .chain(loss_full.iter().zip(&loss_compact))
        {
            assert!((a - b).abs() < 1e-6, "{a} against {b}");
        }
        assert!(loss_full.iter().any(|&v| v > 0.0));
        l.step(&compact).unwrap();
    }
}
