//! The adaptation phase (Sec. IV-C, eq. 6–8, Alg. 2 lines 20–32): from
//! θ_meta, gather D_new on the new tasks with the current θ̂ under the
//! curriculum, and minimise
//!
//! TD(D_new) + E_{D_meta}[β · TD] + η ‖θ_meta − θ̂‖²,  η = scale · (1 − ESS)
//!
//! where D_meta is the replay sample the checkpoint carries, β the
//! [propensity](crate::propensity) weight of each old transition under
//! the new data, and ESS their normalised effective sample size (eq. 7).
//! Old transitions are relabelled against the new sub-tasks Φ̃_new, as any
//! transition is in the simultaneous sub-task update: what they teach
//! about moving between labels holds for any formula over those labels.

use std::collections::HashMap;
use std::path::Path;

use crate::{Learner, Propensity, Tables, context_seq, ess};
use candle_core::Tensor;
use ltl::{Label, Shaping, SubtaskId, Subtasks};
use rand::SeedableRng;
use replay::{FeatureTable, Features, Ring, Store};

use crate::checkpoint::{Checkpoint, ReplaySample, save_checkpoint};
use crate::error::{Error, Result};
use crate::eval::{Metrics, write_metrics};
use crate::runner::{Trained, run};
use job::{AdaptConfig, Proximal, Relabel, Setup, TrainConfig};
use world::{ChainValues, Encoding};

/// Sub-task tables that own their parts.
pub struct OwnedTables {
    /// The progression table.
    pub subtasks: Subtasks,
    /// Alg. 1's values and the shaping.
    pub shaping: Shaping,
    /// The encoding of every class.
    pub encoding: Encoding,
}

impl OwnedTables {
    /// The tables the update reads.
    pub fn tables(&self) -> Tables<'_> {
        Tables {
            subtasks: &self.subtasks,
            shaping: &self.shaping,
            encoding: &self.encoding,
            chains: None,
            compact: false,
            dense_context: true,
            // The caller's: the tables of D_meta read its own.
            features: Features::new(0, &[]),
        }
    }
}

/// The training tasks' tables over the new map's alphabet, and the new
/// class of each old class id (`None` where the old class is not reached
/// there): what updates that learn only from the acted-on sub-task need
/// to read D_meta.
pub fn old_tables(
    ck: &Checkpoint,
    setup: &Setup,
    cfg: &TrainConfig,
) -> Result<(OwnedTables, Vec<Option<u32>>)> {
    let mut arena = setup.arena.clone();
    let mut roots = Vec::new();
    for (name, text) in &ck.task_formulas {
        roots.push(
            ltl::parse(&mut arena, text)
                .map_err(|e| Error::Tasks(format!("the checkpoint's task '{name}': {e}")))?,
        );
    }
    let alphabet = setup.world.subtasks().alphabet().clone();
    let subtasks = Subtasks::build(&mut arena, &roots, &alphabet, ltl::DEFAULT_MAX_FORMULAS)
        .map_err(|e| Error::Tasks(format!("the checkpoint's tasks on this map: {e}")))?;
    let shaping = Shaping::new(&subtasks, cfg.learner.gamma).with_potentials(cfg.shaping);
    let encoding =
        Encoding::for_props(&subtasks, &shaping, &arena, &ck.props, cfg.encoding_depth());
    let mut classes = vec![Some(SubtaskId::TRUE.0), Some(SubtaskId::FALSE.0)];
    for text in &ck.subtask_formulas {
        let class = ltl::parse(&mut arena, text)
            .ok()
            .and_then(|f| subtasks.class_of(f))
            .map(|c| c.0);
        classes.push(class);
    }
    Ok((
        OwnedTables {
            subtasks,
            shaping,
            encoding,
        },
        classes,
    ))
}

/// D_meta on the new map: the checkpoint's sample with its labels read
/// in the new world's alphabet, and, given `classes`, its sub-task ids
/// read through them; transitions whose label the new map does not carry
/// (or whose class is lost) are left out. `None` when nothing is left.
pub fn meta_ring(
    sample: &ReplaySample,
    setup: &Setup,
    classes: Option<&[Option<u32>]>,
) -> Option<Ring> {
    let alphabet = setup.world.subtasks().alphabet();
    let translated: Vec<Option<u16>> = sample
        .labels
        .iter()
        .map(|names| {
            let mut label = Label::EMPTY;
            for name in names {
                label = Label(label.0 | Label::single(setup.arena.find_prop(name)?).0);
            }
            alphabet.id_of(label).map(|id| id.0)
        })
        .collect();
    let mut snap = sample.snapshot.clone();
    let mut keep = vec![false; snap.len()];
    for (t, k) in snap.items.iter_mut().zip(&mut keep) {
        if let Some(&Some(id)) = translated.get(t.next_label as usize) {
            t.next_label = id;
            *k = true;
        }
    }
    if let Some(classes) = classes {
        let read = |c: &mut u32, k: &mut bool| match classes.get(*c as usize) {
            Some(&Some(new)) => *c = new,
            _ => *k = false,
        };
        for (t, k) in snap.items.iter_mut().zip(&mut keep) {
            read(&mut t.subtask, k);
            read(&mut t.root, k);
        }
    }
    let ring = Ring::from_snapshot(&snap, |i| keep[i]).ok()?;
    (!snap.is_empty() && keep.iter().any(|&k| k)).then_some(ring)
}

/// What the adaptation tells about its weights at a refit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Reweighing {
    /// The normalised effective sample size of β over the fitting sample.
    pub ess: f64,
    /// The proximal weight η it gives.
    pub eta: f64,
    /// The mean β.
    pub mean_beta: f64,
}

/// The eq. 6 update: holds θ_meta, D_meta and the propensity model.
pub struct Adapter {
    cfg: AdaptConfig,
    meta: Option<Ring>,
    /// What D_meta's transitions sensed (their cells index it).
    meta_features: FeatureTable,
    /// The old tasks' tables, for updates that learn only from the
    /// acted-on sub-task; `None`: D_meta is relabelled against Φ̃_new.
    meta_tables: Option<OwnedTables>,
    /// Empty chain slots for D_meta's rows, when the network reads chains.
    blank_chains: Option<ChainValues>,
    anchor: HashMap<String, Tensor>,
    propensity: Option<Propensity>,
    state: Reweighing,
    updates: u64,
    rng: rand::rngs::SmallRng,
    /// Every refit's result, in order.
    pub history: Vec<Reweighing>,
}

impl Adapter {
    /// Starts from `learner`'s weights as θ_meta, with D_meta `meta` and
    /// the features its cells index (read through `meta_tables` when
    /// given).
    pub fn new(
        learner: &Learner,
        meta: Option<(Ring, FeatureTable)>,
        meta_tables: Option<OwnedTables>,
        cfg: &AdaptConfig,
    ) -> Result<Adapter> {
        let (meta, meta_features) = match meta {
            Some((ring, features)) => (Some(ring), features),
            None => (None, FeatureTable::default()),
        };
        Ok(Adapter {
            cfg: cfg.clone(),
            meta,
            meta_features,
            meta_tables,
            blank_chains: {
                let dims = learner.dims();
                (dims.chain_slots() > 0)
                    .then(|| ChainValues::blank(dims.chain_slots(), dims.actions))
            },
            anchor: learner.weights()?,
            propensity: None,
            // Until the first fit, nothing is known about the shift: no
            // old data, full pull towards θ_meta.
            state: Reweighing {
                ess: 0.0,
                eta: cfg.eta_scale,
                mean_beta: 0.0,
            },
            updates: 0,
            rng: rand::rngs::SmallRng::seed_from_u64(cfg.seed ^ 0xADA7),
            history: Vec::new(),
        })
    }

    /// The latest refit's weights.
    pub fn reweighing(&self) -> Reweighing {
        self.state
    }

    /// The propensity model's inputs for `slots` of `ring` (whose cells
    /// index `features`): z from the context before each transition (⊕ the
    /// observation), or the observation alone without a context.
    fn inputs(
        &self,
        learner: &Learner,
        ring: &Ring,
        features: Features<'_>,
        slots: &[usize],
    ) -> Result<Vec<f32>> {
        let shape = learner.context_shape();
        let core = learner.dims().core_obs();
        let obs = |s: usize| &features.row(ring.get(s).cell)[..core];
        let z = if shape.len > 0 {
            let mut seq = Vec::new();
            for &s in slots {
                context_seq(ring, features, s, shape, false, &mut seq);
            }
            learner.context_features(&seq, slots.len())?
        } else {
            None
        };
        let Some(z) = z else {
            return Ok(slots.iter().flat_map(|&s| obs(s).to_vec()).collect());
        };
        if !self.cfg.propensity_obs {
            return Ok(z);
        }
        let k = z.len() / slots.len().max(1);
        Ok(slots
            .iter()
            .enumerate()
            .flat_map(|(i, &s)| {
                z[i * k..(i + 1) * k]
                    .iter()
                    .chain(obs(s))
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect())
    }

    fn feature_dim(&self, learner: &Learner) -> usize {
        let m = &learner.config().model;
        let obs = learner.dims().core_obs();
        match (m.has_context(), self.cfg.propensity_obs) {
            (false, _) => obs,
            (true, false) => m.context_dim,
            (true, true) => m.context_dim + obs,
        }
    }

    fn refit(
        &mut self,
        learner: &Learner,
        new: &Ring,
        new_features: Features<'_>,
        meta: &Ring,
    ) -> Result<()> {
        let n = self.cfg.propensity_samples;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        meta.sample(&mut self.rng, n, &mut a);
        new.sample(&mut self.rng, n, &mut b);
        let xm = self.inputs(learner, meta, self.meta_features.view(), &a)?;
        let xn = self.inputs(learner, new, new_features, &b)?;
        let dim = self.feature_dim(learner);
        self.propensity = Propensity::fit(&xm, &xn, dim, self.cfg.propensity.l2);
        let betas = match &self.propensity {
            Some(p) => p.betas(&xm, &self.cfg.propensity),
            None => vec![0.0; a.len()],
        };
        let e = ess(&betas);
        self.state = Reweighing {
            ess: e,
            eta: self.cfg.eta_scale * (1.0 - e),
            mean_beta: betas.iter().map(|&b| b as f64).sum::<f64>() / betas.len().max(1) as f64,
        };
        self.history.push(self.state);
        Ok(())
    }

    /// One eq. 6 step on D_new `ring`; `None` while it is empty.
    pub fn update(
        &mut self,
        learner: &mut Learner,
        ring: &Ring,
        tables: &Tables<'_>,
    ) -> Result<Option<f32>> {
        let Some(new) = learner.sample_batch(ring, tables) else {
            return Ok(None);
        };
        let meta = self.meta.take();
        let result = (|| -> Result<f32> {
            let mut old = None;
            if let Some(meta) = meta.as_ref().filter(|_| self.cfg.meta_batch > 0) {
                if self.updates % self.cfg.refit_every == 0 {
                    self.refit(learner, ring, tables.features, meta)?;
                }
                if let Some(p) = self.propensity.clone() {
                    let mut slots = Vec::new();
                    meta.sample(&mut self.rng, self.cfg.meta_batch, &mut slots);
                    let x = self.inputs(learner, meta, self.meta_features.view(), &slots)?;
                    let betas = p.betas(&x, &self.cfg.propensity);
                    let (relabel, source) = match &self.meta_tables {
                        Some(t) => (learner.config().relabel, t.tables()),
                        None => (Relabel::All, *tables),
                    };
                    // D_meta's cells index its own features, and the
                    // training map's chain values are not known here: its
                    // chain slots are empty.
                    let source = Tables {
                        chains: self.blank_chains.as_ref(),
                        features: self.meta_features.view(),
                        compact: learner.lays_out_compact(),
                        ..source
                    };
                    let all: Vec<SubtaskId> = source.subtasks.ids().collect();
                    let batch = crate::batch::lay_out(
                        meta,
                        &slots,
                        relabel,
                        &all,
                        &source,
                        learner.context_shape(),
                    );
                    old = Some((batch, betas));
                }
            } else {
                // No old data: η from the configured scale alone.
                self.state.eta = self.cfg.eta_scale;
            }
            let old = old.as_ref().map(|(b, w)| (b, w.as_slice()));
            let prox = Some((&self.anchor, self.state.eta));
            Ok(match self.cfg.proximal {
                Proximal::Joint => learner.adapt_step(Some(&new), old, prox)?,
                Proximal::Split => {
                    let loss = learner.adapt_step(Some(&new), None, None)?;
                    match old {
                        Some(old) => loss + learner.adapt_step(None, Some(old), prox)?,
                        None => loss,
                    }
                }
            })
        })();
        self.meta = meta;
        self.updates += 1;
        Ok(Some(result?))
    }
}

/// The result of an adaptation run.
pub struct Adapted {
    /// The run: the adapted learner, the tests and D_new's sample.
    pub run: Trained,
    /// The run's settings: the checkpoint's, with adaptation's schedule.
    pub config: TrainConfig,
    /// The feature layout's propositions (the checkpoint's).
    pub props: Vec<String>,
    /// Environment steps the adapted model has seen: training's and
    /// adaptation's.
    pub steps: u64,
    /// Every refit of the propensity model.
    pub reweighing: Vec<Reweighing>,
    /// How many D_meta transitions the new map could read.
    pub meta_transitions: usize,
}

/// Adapts `ck` to `setup`'s tasks (built for the checkpoint).
pub fn adapt(
    setup: &Setup,
    ck: Checkpoint,
    cfg: &AdaptConfig,
    mut progress: impl FnMut(&Metrics),
) -> Result<Adapted> {
    cfg.validate().map_err(Error::Settings)?;
    let run_cfg = cfg.run_config(&ck.config);
    let (props, steps) = (ck.props.clone(), ck.training_steps + cfg.steps);
    let (meta, meta_tables) = if ck.config.learner.relabel == Relabel::All {
        (meta_ring(&ck.replay, setup, None), None)
    } else {
        let (tables, classes) = old_tables(&ck, setup, &ck.config)?;
        (meta_ring(&ck.replay, setup, Some(&classes)), Some(tables))
    };
    let meta_transitions = meta.as_ref().map_or(0, Ring::len);
    let mut ck = ck;
    // D_meta's feature table moves to the adapter; the checkpoint keeps
    // its network.
    let features = std::mem::take(&mut ck.replay.features);
    let meta = meta.map(|ring| (ring, features));
    if let Some(lr) = cfg.lr {
        ck.learner.set_learning_rate(lr);
    }
    let mut adapter = Adapter::new(&ck.learner, meta, meta_tables, cfg)?;
    // The zero-shot test: θ_meta on the new tasks before any new data.
    let zero = Metrics::before_any_step(setup, &ck.learner, &run_cfg)?;
    progress(&zero);
    let mut trained = run(
        setup,
        &run_cfg,
        ck.learner,
        &mut |l: &mut Learner, ring: &Ring, tables: &Tables<'_>| adapter.update(l, ring, tables),
        &mut progress,
    )?;
    trained.metrics.insert(0, zero);
    Ok(Adapted {
        run: trained,
        config: run_cfg,
        props,
        steps,
        reweighing: adapter.history,
        meta_transitions,
    })
}

impl Adapted {
    /// Writes the adapted model as a checkpoint (itself adaptable) and
    /// its tests as `metrics.csv`.
    pub fn save(&self, setup: &Setup, checkpoint: &Path, metrics: &Path) -> Result<()> {
        save_checkpoint(
            checkpoint,
            setup,
            &self.config,
            &self.props,
            self.steps,
            &self.run,
        )?;
        write_metrics(metrics, &setup.task_names(), &self.run.metrics)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ltl::{Arena, LabelId, TaskSet};
    use replay::{Snapshot, Transition};
    use world::GridMap;

    #[test]
    fn old_labels_are_read_in_the_new_alphabet_and_unknown_ones_dropped() {
        let mut arena = Arena::new();
        let tasks = TaskSet::parse(&mut arena, "t.ltl", "ab: F(a & F b)\n").unwrap();
        let map = GridMap::parse("m.map", "A.b\n..a\n").unwrap();
        let props = job::layout(&map, &arena, &tasks);
        let cfg = TrainConfig {
            learner: job::LearnerConfig {
                model: net::ModelConfig {
                    context_len: 0,
                    ..Default::default()
                },
                ..Default::default()
            },
            ..Default::default()
        };
        let setup = Setup::new(arena, tasks, map, &props, &cfg).unwrap();
        let d = setup.world.obs_dim();
        let n = 4;
        let sample = ReplaySample {
            snapshot: Snapshot {
                items: (0..n as u8)
                    .map(|i| Transition {
                        cell: i as u32,
                        action: i,
                        next_label: i as u16,
                        ..Transition::default()
                    })
                    .collect(),
                prev: vec![-1, 0, 1, 2],
            },
            // Row i senses i.
            features: FeatureTable {
                dim: d,
                table: (0..n * d).map(|i| (i / d) as f32).collect(),
            },
            // The old map's alphabet: b, nothing, z (not on this map), a.
            labels: vec![vec!["b".into()], vec![], vec!["z".into()], vec!["a".into()]],
        };
        let ring = meta_ring(&sample, &setup, None).unwrap();
        assert_eq!(ring.len(), 3, "the z transition is left out");
        let alphabet = setup.world.subtasks().alphabet();
        let name = |l: u16| -> Vec<String> {
            alphabet
                .label(LabelId(l))
                .props()
                .map(|p| setup.arena.prop_name(p).to_string())
                .collect()
        };
        let kept: Vec<(f32, Vec<String>)> = (0..3)
            .map(|s| {
                let t = ring.get(s);
                (sample.features.view().row(t.cell)[0], name(t.next_label))
            })
            .collect();
        assert_eq!(
            kept,
            [
                (0.0, vec!["b".to_string()]),
                (1.0, vec![]),
                (3.0, vec!["a".to_string()])
            ]
        );
        // The history stops at the transition left out.
        assert_eq!(ring.history(2, 3).count(), 0);
        assert_eq!(ring.history(1, 3).count(), 1);
    }
}
