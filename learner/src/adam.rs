//! Adam with decoupled weight decay, as candle-nn's `AdamW` computes it,
//! but with its moments named after the variables they belong to, so that
//! a checkpoint can carry them and a learner restarted from it goes on
//! exactly where it stopped (candle-nn keeps that state private).

use candle_core::{Result, Tensor, Var};
use candle_nn::{ParamsAdamW, VarMap};

/// One variable and its two moments.
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// The optimiser.
pub struct Adam {
    slots: Vec<Slot>,
    step_t: u64,
    params: ParamsAdamW,
}

impl Adam {
    /// Adam over every float variable of `vars`, moments at zero.
    pub fn new(vars: &VarMap, params: ParamsAdamW) -> Result<Adam> {
        let data = vars.data().lock().expect("var map lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut slots = Vec::new();
        for name in names {
            let var = data[name].clone();
            if !var.dtype().is_float() {
                continue;
            }
            slots.push(Slot {
                name: name.clone(),
                m: Var::zeros(var.shape(), var.dtype(), var.device())?,
                v: Var::zeros(var.shape(), var.dtype(), var.device())?,
                var,
            });
        }
        Ok(Adam {
            slots,
            step_t: 0,
            params,
        })
    }

    /// The learning rate from here on.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step_t
    }

    /// Back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step_t += 1;
        let p = &self.params;
        let scale_m = 1.0 / (1.0 - p.beta1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - p.beta2.powi(self.step_t as i32));
        for s in &self.slots {
            let Some(g) = grads.get(&s.var) else {
                continue;
            };
            let next_m = ((s.m.as_tensor() * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let next_v = ((s.v.as_tensor() * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let decayed = (s.var.as_tensor() * (1.0 - p.lr * p.weight_decay))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
            let next = (decayed - (adjusted * p.lr)?)?;
            s.m.set(&next_m)?;
            s.v.set(&next_v)?;
            s.var.set(&next)?;
        }
        Ok(())
    }

    /// The moments, as (`adam.m.NAME` | `adam.v.NAME`, tensor).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|s| {
                [
                    (format!("adam.m.{}", s.name), s.m.as_tensor().clone()),
                    (format!("adam.v.{}", s.name), s.v.as_tensor().clone()),
                ]
            })
            .collect()
    }

    /// Takes back what [`Adam::state`] gave, after `steps` steps.
    pub fn restore(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        steps: u64,
    ) -> Result<()> {
        for s in &self.slots {
            for (kind, var) in [("m", &s.m), ("v", &s.v)] {
                let key = format!("adam.{kind}.{}", s.name);
                let Some(t) = tensors.get(&key) else {
                    candle_core::bail!("the checkpoint has no tensor '{key}'");
                };
                var.set(t)?;
            }
        }
        self.step_t = steps;
        Ok(())
    }
}
