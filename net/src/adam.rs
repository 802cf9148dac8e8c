//! Adam with decoupled weight decay, as candle-nn's `AdamW` computes it,
//! but with its moments named after the variables they belong to, so that
//! a checkpoint can carry them and a learner restarted from it goes on
//! exactly where it stopped (candle-nn keeps that state private). The step
//! is one pass over each variable's storage, in place
//! ([`kernels::adam`](fn@kernels::adam)), from candle's gradients or
//! from the [factored update](crate::factored)'s.

use std::cell::RefCell;
use std::collections::HashMap;

use candle_core::{CpuStorage, InplaceOp1, Layout, Result, Tensor, Var};
use candle_nn::{ParamsAdamW, VarMap};

use crate::kernels::{self, AdamStep};

/// One variable and its two moments.
struct Slot {
    name: String,
    var: Var,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// The optimiser.
pub struct Adam {
    slots: Vec<Slot>,
    by_name: HashMap<String, usize>,
    step_t: u64,
    params: ParamsAdamW,
}

/// Adam's step on one variable's storage, in place.
struct InPlace<'a> {
    grad: &'a [f32],
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    step: AdamStep,
}

impl InplaceOp1 for InPlace<'_> {
    fn name(&self) -> &'static str {
        "mqmt-adam"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let (CpuStorage::F32(data), Some((start, end))) = (storage, layout.contiguous_offsets())
        else {
            candle_core::bail!("adam: the variable must be contiguous f32");
        };
        let p = &mut data[start..end];
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if p.len() != self.grad.len() || p.len() != m.len() {
            candle_core::bail!(
                "adam: the gradient has {} values for {}",
                self.grad.len(),
                p.len()
            );
        }
        kernels::adam(p, &mut m, &mut v, self.grad, self.step);
        Ok(())
    }
}

impl Adam {
    /// Adam over every float variable of `vars`, moments at zero.
    pub fn new(vars: &VarMap, params: ParamsAdamW) -> Result<Adam> {
        let data = crate::vars::lock(vars);
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut slots = Vec::new();
        for name in names {
            let var = data[name].clone();
            if !var.dtype().is_float() {
                continue;
            }
            let n = var.elem_count();
            slots.push(Slot {
                name: name.clone(),
                m: vec![0.0; n],
                v: vec![0.0; n],
                var,
            });
        }
        let by_name = slots
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name.clone(), i))
            .collect();
        Ok(Adam {
            slots,
            by_name,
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

    /// The next step's coefficients (counts the step).
    fn next_step(&mut self) -> AdamStep {
        self.step_t += 1;
        let p = &self.params;
        AdamStep {
            beta: (p.beta1 as f32, p.beta2 as f32),
            one_minus: ((1.0 - p.beta1) as f32, (1.0 - p.beta2) as f32),
            scale: (
                (1.0 / (1.0 - p.beta1.powi(self.step_t as i32))) as f32,
                (1.0 / (1.0 - p.beta2.powi(self.step_t as i32))) as f32,
            ),
            lr: p.lr as f32,
            eps: p.eps as f32,
            decay: (1.0 - p.lr * p.weight_decay) as f32,
        }
    }

    fn apply(slot: &mut Slot, grad: &[f32], step: AdamStep) -> Result<()> {
        let Slot { var, m, v, .. } = slot;
        var.as_tensor().inplace_op1(&InPlace {
            grad,
            m: RefCell::new(m),
            v: RefCell::new(v),
            step,
        })
    }

    /// Back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        let step = self.next_step();
        for s in &mut self.slots {
            let Some(g) = grads.get(&s.var) else {
                continue;
            };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            Adam::apply(s, &g, step)?;
        }
        Ok(())
    }

    /// Takes one step with the gradient `grads[i]` of the variable
    /// `names[i]` (the others are left alone, as candle leaves a variable
    /// without a gradient).
    pub fn step_with(&mut self, names: &[String], grads: &[Vec<f32>]) -> Result<()> {
        let step = self.next_step();
        for (name, g) in names.iter().zip(grads) {
            let Some(&i) = self.by_name.get(name) else {
                candle_core::bail!("adam: no variable '{name}'");
            };
            Adam::apply(&mut self.slots[i], g, step)?;
        }
        Ok(())
    }

    /// The moments, as (`adam.m.NAME` | `adam.v.NAME`, tensor).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|s| {
                let t = |x: &[f32]| {
                    Tensor::from_slice(x, s.var.shape(), s.var.device()).expect("moments' shape")
                };
                [
                    (format!("adam.m.{}", s.name), t(&s.m)),
                    (format!("adam.v.{}", s.name), t(&s.v)),
                ]
            })
            .collect()
    }

    /// Takes back what [`Adam::state`] gave, after `steps` steps.
    pub fn restore(&mut self, tensors: &HashMap<String, Tensor>, steps: u64) -> Result<()> {
        for s in &mut self.slots {
            let n = s.var.elem_count();
            for (kind, moment) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("adam.{kind}.{}", s.name);
                let Some(t) = tensors.get(&key) else {
                    candle_core::bail!("the checkpoint has no tensor '{key}'");
                };
                let values = t.flatten_all()?.to_vec1::<f32>()?;
                if values.len() != n {
                    candle_core::bail!("'{key}' has {} values for {n}", values.len());
                }
                *moment = values;
            }
        }
        self.step_t = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{Optimizer, VarBuilder};

    /// Ten steps on the same losses leave the same variables as
    /// candle-nn's `AdamW` (its moments cannot be read), to float rounding.
    #[test]
    fn adam_steps_as_candle_nns_adamw() {
        let params = ParamsAdamW {
            lr: 1e-2,
            weight_decay: 0.01,
            ..Default::default()
        };
        let make = || {
            let vars = VarMap::new();
            let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
            let w = vb
                .get_with_hints((3, 4), "w", candle_nn::Init::Const(0.5))
                .unwrap();
            (vars, w)
        };
        let (ours_vars, ours_w) = make();
        let (theirs_vars, theirs_w) = make();
        let mut ours = Adam::new(&ours_vars, params.clone()).unwrap();
        let mut theirs = candle_nn::AdamW::new(theirs_vars.all_vars(), params).unwrap();
        let x = Tensor::arange(1f32, 13.0, &Device::Cpu)
            .unwrap()
            .reshape((3, 4))
            .unwrap();
        let loss = |w: &Tensor| ((w * &x).unwrap().sin().unwrap().sqr().unwrap()).sum_all();
        for _ in 0..10 {
            ours.backward_step(&loss(&ours_w).unwrap()).unwrap();
            theirs.backward_step(&loss(&theirs_w).unwrap()).unwrap();
        }
        let a = ours_w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = theirs_w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-6),
            "{a:?} against {b:?}"
        );
        assert!(
            a.iter().all(|v| (v - 0.5).abs() > 1e-3),
            "the steps moved every weight"
        );
        assert_eq!(ours.steps(), 10);
    }
}
