//! The adaptation phase's propensity model (Sec. IV-C, after
//! Meta-Q-Learning): how much more likely a training transition is under
//! the new tasks' data than under the training data, and the normalised
//! effective sample size of those weights (eq. 7).
//!
//! A logistic regression tells the training replay D_meta (class 1) from
//! the new data D_new (class 0) on per-transition features (the context z,
//! optionally ⊕ the observation). Its logit f(x) = w·x + b is
//! log p(meta | x) / p(new | x); with the classes balanced, exp(−f) is the
//! density ratio p_new(x) / p_meta(x), the importance weight β of eq. 6.
//! β is clipped from above (f ≥ −clip) against variance, and weights
//! below a floor are set to 0.

use job::PropensityConfig;

/// A fitted logistic regression over standardised features.
#[derive(Clone, Debug, PartialEq)]
pub struct Propensity {
    mean: Vec<f64>,
    scale: Vec<f64>,
    /// Weights over the standardised features, then the bias.
    w: Vec<f64>,
}

/// Newton's method stops when no step component exceeds this.
const TOLERANCE: f64 = 1e-8;
/// ... or after this many steps.
const MAX_NEWTON_STEPS: usize = 50;

impl Propensity {
    /// Fits D_meta (`meta`, class 1) against D_new (`new`, class 0): rows of
    /// `dim` features each, classes weighted to count equally. `None` when
    /// either side is empty.
    pub fn fit(meta: &[f32], new: &[f32], dim: usize, l2: f64) -> Option<Propensity> {
        let (m, n) = (meta.len() / dim.max(1), new.len() / dim.max(1));
        if m == 0 || n == 0 || dim == 0 {
            return None;
        }
        let rows = || {
            meta.chunks_exact(dim)
                .map(|r| (r, 1.0))
                .chain(new.chunks_exact(dim).map(|r| (r, 0.0)))
        };
        let total = (m + n) as f64;
        let mut mean = vec![0.0; dim];
        for (r, _) in rows() {
            for (acc, &x) in mean.iter_mut().zip(r) {
                *acc += x as f64 / total;
            }
        }
        let mut scale = vec![0.0; dim];
        for (r, _) in rows() {
            for ((acc, &x), mu) in scale.iter_mut().zip(r).zip(&mean) {
                *acc += (x as f64 - mu).powi(2) / total;
            }
        }
        for s in &mut scale {
            *s = s.sqrt().max(1e-6);
        }
        // Balanced: each class carries half the total weight.
        let (cm, cn) = (total / (2.0 * m as f64), total / (2.0 * n as f64));
        let d = dim + 1;
        let mut p = Propensity {
            mean,
            scale,
            w: vec![0.0; d],
        };
        let mut x = vec![0.0; d];
        for _ in 0..MAX_NEWTON_STEPS {
            let mut grad = vec![0.0; d];
            let mut hess = vec![0.0; d * d];
            for (r, y) in rows() {
                p.standardise(r, &mut x);
                let f: f64 = x.iter().zip(&p.w).map(|(a, b)| a * b).sum();
                let prob = sigmoid(f);
                let c = if y == 1.0 { cm } else { cn };
                let (g, h) = (c * (prob - y), c * prob * (1.0 - prob));
                for i in 0..d {
                    grad[i] += g * x[i];
                    let hx = h * x[i];
                    for j in 0..=i {
                        hess[i * d + j] += hx * x[j];
                    }
                }
            }
            // The bias (the last entry) is not penalised.
            for i in 0..dim {
                grad[i] += l2 * p.w[i];
                hess[i * d + i] += l2;
            }
            hess[d * d - 1] += 1e-9;
            let step = solve_symmetric(&mut hess, &grad, d)?;
            let mut largest = 0.0f64;
            for (w, s) in p.w.iter_mut().zip(&step) {
                *w -= s;
                largest = largest.max(s.abs());
            }
            if largest < TOLERANCE {
                break;
            }
        }
        Some(p)
    }

    /// The features' length.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    fn standardise(&self, row: &[f32], out: &mut [f64]) {
        for ((o, &x), (mu, s)) in out
            .iter_mut()
            .zip(row)
            .zip(self.mean.iter().zip(&self.scale))
        {
            *o = (x as f64 - mu) / s;
        }
        out[self.mean.len()] = 1.0;
    }

    /// The logit f(x) = log p(meta | x) / p(new | x).
    pub fn logit(&self, row: &[f32]) -> f64 {
        let mut x = vec![0.0; self.w.len()];
        self.standardise(row, &mut x);
        x.iter().zip(&self.w).map(|(a, b)| a * b).sum()
    }

    /// β for each row of `rows`: exp(−max(f, −clip)), 0 below the floor.
    pub fn betas(&self, rows: &[f32], cfg: &PropensityConfig) -> Vec<f32> {
        rows.chunks_exact(self.dim())
            .map(|r| {
                let b = (-self.logit(r).max(-cfg.clip)).exp();
                if b < cfg.floor { 0.0 } else { b as f32 }
            })
            .collect()
    }
}

/// The normalised effective sample size (Σβ)² / (m Σβ²) ∈ [0, 1] (eq. 7);
/// 0 when every weight is 0.
pub fn ess(betas: &[f32]) -> f64 {
    let sum: f64 = betas.iter().map(|&b| b as f64).sum();
    let sq: f64 = betas.iter().map(|&b| (b as f64).powi(2)).sum();
    if sq == 0.0 {
        0.0
    } else {
        sum * sum / (betas.len() as f64 * sq)
    }
}

fn sigmoid(f: f64) -> f64 {
    if f >= 0.0 {
        1.0 / (1.0 + (-f).exp())
    } else {
        let e = f.exp();
        e / (1.0 + e)
    }
}

/// Solves H s = g for a symmetric positive definite H whose lower triangle
/// (row-major, `d` × `d`) is filled, by Cholesky in place. `None` when H
/// is not positive definite.
fn solve_symmetric(h: &mut [f64], g: &[f64], d: usize) -> Option<Vec<f64>> {
    for j in 0..d {
        let mut diag = h[j * d + j];
        for k in 0..j {
            diag -= h[j * d + k].powi(2);
        }
        if diag <= 0.0 || !diag.is_finite() {
            return None;
        }
        let diag = diag.sqrt();
        h[j * d + j] = diag;
        for i in j + 1..d {
            let mut v = h[i * d + j];
            for k in 0..j {
                v -= h[i * d + k] * h[j * d + k];
            }
            h[i * d + j] = v / diag;
        }
    }
    let mut y = g.to_vec();
    for i in 0..d {
        for k in 0..i {
            y[i] -= h[i * d + k] * y[k];
        }
        y[i] /= h[i * d + i];
    }
    for i in (0..d).rev() {
        for k in i + 1..d {
            y[i] -= h[k * d + i] * y[k];
        }
        y[i] /= h[i * d + i];
    }
    Some(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn gaussian(rng: &mut impl rand::Rng, n: usize, dim: usize, shift: f32) -> Vec<f32> {
        (0..n * dim)
            .map(|_| {
                // Box–Muller.
                let (u, v): (f32, f32) = (rng.random::<f32>().max(1e-9), rng.random());
                (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos() + shift
            })
            .collect()
    }

    #[test]
    fn ess_is_one_for_equal_weights_and_small_for_one_outlier() {
        assert!((ess(&[0.7; 50]) - 1.0).abs() < 1e-12);
        let mut one = vec![0.0; 100];
        one[3] = 2.0;
        assert!((ess(&one) - 0.01).abs() < 1e-12);
        assert_eq!(ess(&[0.0; 4]), 0.0);
    }

    #[test]
    fn identical_samples_give_weights_near_one_and_ess_near_one() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let meta = gaussian(&mut rng, 800, 3, 0.0);
        let new = gaussian(&mut rng, 800, 3, 0.0);
        let p = Propensity::fit(&meta, &new, 3, 1.0).unwrap();
        let betas = p.betas(&meta, &PropensityConfig::default());
        let e = ess(&betas);
        assert!(e > 0.97, "ESS {e}");
        let mean = betas.iter().sum::<f32>() / betas.len() as f32;
        assert!((mean - 1.0).abs() < 0.1, "mean β {mean}");
    }

    #[test]
    fn disjoint_samples_drive_the_weights_and_ess_to_zero() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(4);
        let meta = gaussian(&mut rng, 500, 2, -4.0);
        let new = gaussian(&mut rng, 500, 2, 4.0);
        let p = Propensity::fit(&meta, &new, 2, 1.0).unwrap();
        let betas = p.betas(&meta, &PropensityConfig::default());
        assert!(betas.iter().all(|&b| b == 0.0), "every β under the floor");
        assert_eq!(ess(&betas), 0.0);
    }

    #[test]
    fn the_fit_recovers_a_known_log_density_ratio() {
        // Unit-variance Gaussians at 0 (meta) and 1 (new) on one feature:
        // log p_meta / p_new = −x + ½, so f(x) ≈ 0.5 − x with equal classes.
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let meta = gaussian(&mut rng, 20_000, 1, 0.0);
        let new = gaussian(&mut rng, 20_000, 1, 1.0);
        let p = Propensity::fit(&meta, &new, 1, 1e-6).unwrap();
        for x in [-1.0f32, 0.0, 0.5, 2.0] {
            let want = 0.5 - x as f64;
            assert!(
                (p.logit(&[x]) - want).abs() < 0.05,
                "f({x}) = {}",
                p.logit(&[x])
            );
        }
    }

    #[test]
    fn beta_is_clipped_from_above_and_floored() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(6);
        let meta = gaussian(&mut rng, 2_000, 1, 0.0);
        let new = gaussian(&mut rng, 2_000, 1, 1.0);
        let p = Propensity::fit(&meta, &new, 1, 1e-6).unwrap();
        let cfg = PropensityConfig {
            clip: 1.0,
            floor: 0.1,
            ..Default::default()
        };
        // f(5) ≈ −4.5 → β = e^4.5 unclipped; f(−5) ≈ 5.5 → β ≈ 0.004.
        let b = p.betas(&[5.0, -5.0, 0.5], &cfg);
        assert!((b[0] - std::f32::consts::E).abs() < 1e-5, "{b:?}");
        assert_eq!(b[1], 0.0);
        assert!((b[2] - 1.0).abs() < 0.1, "{b:?}");
    }

    #[test]
    fn an_empty_side_has_no_fit() {
        assert!(Propensity::fit(&[], &[1.0, 2.0], 2, 1.0).is_none());
    }
}
