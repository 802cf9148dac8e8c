//! The FiLM head ([`Head::Film`](crate::Head::Film)): a trunk over the
//! observation and the context, once per transition; a task network over
//! the sub-task's encoding (or, under GNN_prog, its syntax tree through
//! the [graph network](crate::Gnn)), once per class, giving each trunk unit
//! a scale and a shift; then the joint layers, once per (transition,
//! sub-task) row. [`crate::factored`] computes this network's update by
//! hand.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::batch::Groups;
use crate::config::ModelConfig;
use crate::dims::Dims;
use crate::gnn::Gnn;
use crate::ops::{Linear, film_rows, linear};
use crate::plain::stack;

/// The FiLM network's layers.
#[derive(Clone, Debug)]
pub struct Film {
    /// [core observation, z] → hidden, each ReLU'd (`q0`, `q1`, …).
    trunk: Vec<Linear>,
    /// Encoding → hidden → (scale, shift) of every trunk unit (`film0`,
    /// `film1`).
    task: [Linear; 2],
    /// Modulated units → ... → one output per action (`joint0`, …,
    /// `q_out`).
    joint: Vec<Linear>,
    /// The graph network the encoding rows (syntax trees) go through
    /// first, under GNN_prog.
    gnn: Option<Gnn>,
}

impl Film {
    /// The trunk over an input of `width`, the task network, the joint
    /// layers.
    pub fn new(width: usize, dims: &Dims, cfg: &ModelConfig, vb: &VarBuilder) -> Result<Film> {
        if cfg.hidden.is_empty() || cfg.film_hidden == 0 {
            candle_core::bail!("the film head needs a hidden layer and a film_hidden width");
        }
        let (trunk, width) = stack(width, &cfg.hidden, "q", vb)?;
        let gnn = match cfg.gnn {
            Some(g) if g.dim() != dims.enc => {
                candle_core::bail!(
                    "the graph network reads trees of {}, not {}",
                    g.dim(),
                    dims.enc
                )
            }
            Some(g) => Some(Gnn::new(g, vb.pp("gnn"))?),
            None => None,
        };
        let task_input = cfg.gnn.map_or(dims.enc, |g| g.hidden);
        let task = [
            linear(task_input, cfg.film_hidden, vb.pp("film0"))?,
            linear(cfg.film_hidden, 2 * width, vb.pp("film1"))?,
        ];
        let (mut joint, width) = stack(width, &cfg.joint, "joint", vb)?;
        joint.push(linear(width, dims.actions, vb.pp("q_out"))?);
        Ok(Film {
            trunk,
            task,
            joint,
            gnn,
        })
    }

    /// Q-values: the trunk once per transition, the task network once per
    /// class (with `groups`; once per row without).
    pub fn forward(
        &self,
        x: &Tensor,
        z: Option<&Tensor>,
        groups: Option<&Groups>,
        dims: &Dims,
    ) -> Result<Tensor> {
        let obs = match groups.and_then(|g| g.first.as_ref()) {
            Some(first) => x.index_select(first, 0)?,
            None => x.clone(),
        }
        .narrow(1, 0, dims.core_obs())?;
        let mut h = match z {
            Some(z) => Tensor::cat(&[&obs, z], D::Minus1)?,
            None => obs.contiguous()?,
        };
        for layer in &self.trunk {
            h = layer.forward(&h)?.relu()?;
        }
        let width = h.dim(1)?;
        let mut h = match groups {
            Some(g) => {
                let Some((encodings, class)) = &g.classes else {
                    candle_core::bail!("the film head needs the rows' classes");
                };
                let (scale, shift) = self.modulation(encodings, width)?;
                film_rows(&h, &scale, &shift, &g.transition, class)?
            }
            None => {
                let enc = x.narrow(1, dims.obs, dims.enc)?.contiguous()?;
                let (scale, shift) = self.modulation(&enc, width)?;
                ((h * scale)? + shift)?.relu()?
            }
        };
        let last = self.joint.len() - 1;
        for (i, layer) in self.joint.iter().enumerate() {
            h = layer.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// Each encoding row's scale 1 + s (so an untrained task network
    /// leaves the trunk's units as they are) and shift, `width` each.
    fn modulation(&self, enc: &Tensor, width: usize) -> Result<(Tensor, Tensor)> {
        let [t0, t1] = &self.task;
        let embedded;
        let enc = match &self.gnn {
            Some(gnn) => {
                embedded = gnn.forward(enc)?;
                &embedded
            }
            None => enc,
        };
        let mods = t1.forward(&t0.forward(enc)?.relu()?)?;
        Ok((
            (mods.narrow(1, 0, width)? + 1.0)?,
            mods.narrow(1, width, width)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use crate::{Dims, Groups, Head, ModelConfig, QNet};
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    #[test]
    fn the_film_head_gives_the_same_values_and_gradients_factored_and_row_by_row() {
        // 3 transitions × 2 classes of 4 observation features, a 3-number
        // encoding, a context of 2: the factored forward (trunk once per
        // transition, task network once per class) against every row on
        // its own.
        let (obs, enc, zdim, transitions, classes) = (4, 3, 2, 3, 2);
        let dims = Dims {
            obs,
            enc,
            actions: 4,
            moves: None,
        };
        let cfg = ModelConfig {
            head: Head::Film,
            hidden: vec![8, 6],
            joint: vec![5],
            film_hidden: 7,
            context_len: 2,
            context_dim: zdim,
            ..ModelConfig::default()
        };
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let wave =
            |n: usize, k: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * k).sin()).collect() };
        let o = wave(transitions * obs, 0.7);
        let e = wave(classes * enc, 1.3);
        let zs = wave(transitions * zdim, 2.1);
        let (mut x, mut z_rows, mut of_row, mut class, mut first) =
            (vec![], vec![], vec![], vec![], vec![]);
        for t in 0..transitions {
            first.push((t * classes) as u32);
            for c in 0..classes {
                // Rows of one transition show its classes in another order.
                let c = (c + t) % classes;
                x.extend_from_slice(&o[t * obs..(t + 1) * obs]);
                x.extend_from_slice(&e[c * enc..(c + 1) * enc]);
                z_rows.extend_from_slice(&zs[t * zdim..(t + 1) * zdim]);
                of_row.push(t as u32);
                class.push(c as u32);
            }
        }
        let rows = transitions * classes;
        let x = Tensor::from_vec(x, (rows, obs + enc), &dev).unwrap();
        let groups = Groups {
            first: Some(Tensor::from_vec(first, transitions, &dev).unwrap()),
            transition: Tensor::from_vec(of_row, rows, &dev).unwrap(),
            classes: Some((
                Tensor::from_vec(e, (classes, enc), &dev).unwrap(),
                Tensor::from_vec(class, rows, &dev).unwrap(),
            )),
        };
        let z = Tensor::from_vec(zs, (transitions, zdim), &dev).unwrap();
        let z_rows = Tensor::from_vec(z_rows, (rows, zdim), &dev).unwrap();
        let factored = net.q(&x, Some(&z), Some(&groups)).unwrap();
        let by_row = net.q(&x, Some(&z_rows), None).unwrap();
        let diff = (&factored - &by_row).unwrap().abs().unwrap();
        let worst = diff.max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(worst < 1e-6, "values differ by {worst}");
        // The loss's gradients, weight by weight.
        let w = Tensor::from_vec(wave(rows * 4, 0.3), (rows, 4), &dev).unwrap();
        let loss = |q: &Tensor| (q * &w).unwrap().sum_all().unwrap();
        let (g1, g2) = (
            loss(&factored).backward().unwrap(),
            loss(&by_row).backward().unwrap(),
        );
        let data = vars.data().lock().unwrap();
        let mut compared = 0;
        for (name, var) in data.iter() {
            // The context GRU is not run here (z is given).
            match (g1.get(var), g2.get(var)) {
                (Some(a), Some(b)) => {
                    let worst = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                    let worst = worst.to_scalar::<f32>().unwrap();
                    assert!(worst < 1e-5, "{name}: gradients differ by {worst}");
                    compared += 1;
                }
                (None, None) => assert!(name.starts_with("context"), "{name} has no gradient"),
                _ => panic!("{name} has a gradient one way only"),
            }
        }
        // Trunk (2 layers), task network (2), joint (1), output (1).
        assert_eq!(compared, 12);
        // The task network reads the encoding: another class, other values.
        let q = by_row.to_vec2::<f32>().unwrap();
        assert_ne!(q[0], q[1]);
    }
}
