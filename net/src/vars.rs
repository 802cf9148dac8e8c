//! A network's variables ([`VarMap`]): one way to lock them, the seeded
//! initialisation every network starts from, and copies between two maps
//! of the same network (θ into θ⁻, a pre-trained part into a new one).

use std::collections::HashMap;
use std::sync::MutexGuard;

use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use rand::{RngExt, SeedableRng};

use crate::gated::RESIDUAL;

/// The variables of `vars`, by name. A panic while another thread held
/// them leaves every tensor whole (a variable is set in one store), so a
/// poisoned lock is taken as it is rather than passed on as a panic.
pub fn lock(vars: &VarMap) -> MutexGuard<'_, HashMap<String, Var>> {
    vars.data()
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Initialises every variable from a seeded generator (PyTorch's default
/// uniform ±1/√fan_in), so the same seed gives the same network; candle's
/// CPU initialiser cannot be seeded. `context_dim` is the context GRU's
/// hidden size (its weights and biases are all ±1/√hidden); the gated
/// head's residual starts at zero.
pub fn seed(vars: &VarMap, context_dim: usize, seed: u64) -> Result<()> {
    let data = lock(vars);
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let fan_in = if name.starts_with("context") {
            context_dim
        } else if dims.len() == 2 {
            dims[1]
        } else {
            let weight = name.replace(".bias", ".weight");
            data.get(&weight).map_or(dims[0], |w| w.dims()[1])
        };
        let bound = if name.starts_with(RESIDUAL) {
            0.0
        } else {
            1.0 / (fan_in.max(1) as f32).sqrt()
        };
        let n: usize = dims.iter().product();
        let values: Vec<f32> = (0..n)
            .map(|_| {
                if bound > 0.0 {
                    rng.random_range(-bound..bound)
                } else {
                    0.0
                }
            })
            .collect();
        var.set(&Tensor::from_vec(values, dims.as_slice(), var.device())?)?;
    }
    Ok(())
}

/// Sets every variable of `to` that `from` has, by name; returns how many.
pub fn copy(from: &VarMap, to: &VarMap) -> Result<usize> {
    let src = lock(from);
    let dst = lock(to);
    let mut set = 0;
    for (name, var) in dst.iter() {
        if let Some(s) = src.get(name) {
            var.set(s.as_tensor())?;
            set += 1;
        }
    }
    Ok(set)
}

/// Sets every variable of `vars` that `tensors` names; returns how many.
pub fn load_matching(vars: &VarMap, tensors: &HashMap<String, Tensor>) -> Result<usize> {
    let data = lock(vars);
    let mut set = 0;
    for (name, var) in data.iter() {
        if let Some(t) = tensors.get(name) {
            var.set(t)?;
            set += 1;
        }
    }
    Ok(set)
}

/// A detached copy of every variable's value, by name.
pub fn snapshot(vars: &VarMap) -> Result<HashMap<String, Tensor>> {
    lock(vars)
        .iter()
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().detach().copy()?)))
        .collect()
}
