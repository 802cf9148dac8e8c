//! The adaptation's settings ([`AdaptConfig`], `[adapt]` in a job's TOML):
//! the new data's schedule, eq. 6's proximal term and the propensity model
//! that weighs the old data (eq. 7).

use serde::{Deserialize, Serialize};

use crate::TrainConfig;

/// The adaptation's settings. Every field has a documented default; the
/// network and the update's other settings are the checkpoint's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptConfig {
    /// Environment steps on the new tasks. Default 2,000.
    pub steps: u64,
    /// The seed of everything random. Default 0.
    pub seed: u64,
    /// ε at the start: θ_meta already acts well, so explore little.
    /// Default 0.1.
    pub epsilon_start: f64,
    /// ε at the end of the schedule. Default 0.02.
    pub epsilon_end: f64,
    /// Steps over which ε falls. Default 1,000.
    pub epsilon_steps: u64,
    /// Steps of D_new gathered before the first update. Default 32.
    pub learning_starts: u64,
    /// Adam's learning rate while adapting, constant; unset, the
    /// checkpoint's `learner.lr` (not where its `lr_decay` left it).
    pub lr: Option<f64>,
    /// The curriculum's success threshold (the paper's 0.95 in
    /// adaptation).
    pub p_succ: f64,
    /// Steps between greedy tests. Default 100 (the paper's learning
    /// period).
    pub eval_every: u64,
    /// Transitions of D_meta per update; 0 drops the β-weighted term
    /// (plain fine-tuning on D_new). Default 32.
    pub meta_batch: usize,
    /// The proximal term's η = scale · (1 − ESS); 1 is eq. 6 as printed
    /// (the text's two halves of (1 − ESS)/2, eq. 8 and its new-data
    /// twin, add up to the same); 0 drops the term. Default 0.01: summed
    /// over every weight, (1 − ESS) alone outweighs TD losses of about
    /// 1e-3 and holds θ at θ_meta (CHANGELOG.md: `eta_scale` 1 → 0.01).
    pub eta_scale: f64,
    /// Where the proximal term goes. Default `joint` (eq. 6 as printed).
    pub proximal: Proximal,
    /// Updates between refits of the propensity model. Default 100.
    pub refit_every: u64,
    /// Transitions drawn from each side to fit it. Default 512.
    pub propensity_samples: usize,
    /// Fit on the observation as well as the context z (always on without
    /// a context). Default false.
    pub propensity_obs: bool,
    /// The logistic regression and β's clip and floor.
    pub propensity: PropensityConfig,
}

/// Where the adaptation's proximal term η‖θ − θ_meta‖² goes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proximal {
    /// Eq. 6 as printed: one step on TD(D_new) + β·TD(D_meta) + η‖θ − θ_meta‖².
    #[default]
    Joint,
    /// Meta-Q-Learning's code (`mql.py`, `do_training`): a step on
    /// TD(D_new) alone, then one on β·TD(D_meta) + η‖θ − θ_meta‖², so the
    /// term holds back only what the old data teach; without D_meta there
    /// is no proximal term.
    Split,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        AdaptConfig {
            steps: 2_000,
            seed: 0,
            epsilon_start: 0.1,
            epsilon_end: 0.02,
            epsilon_steps: 1_000,
            learning_starts: 32,
            lr: None,
            p_succ: 0.95,
            eval_every: 100,
            meta_batch: 32,
            eta_scale: 0.01,
            proximal: Proximal::Joint,
            refit_every: 100,
            propensity_samples: 512,
            propensity_obs: false,
            propensity: PropensityConfig::default(),
        }
    }
}

impl AdaptConfig {
    /// Refuses settings that cannot run.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let checks = [
            (self.eval_every == 0, "eval_every must be at least 1"),
            (self.refit_every == 0, "refit_every must be at least 1"),
            (
                self.lr.is_some_and(|lr| !(lr > 0.0 && lr.is_finite())),
                "lr must be a positive number",
            ),
            (
                self.propensity_samples == 0 || self.propensity_samples > 100_000,
                "propensity_samples must lie in 1..=100,000",
            ),
            (self.meta_batch > 65_536, "meta_batch may be at most 65,536"),
            (
                !(self.eta_scale >= 0.0 && self.eta_scale.is_finite()),
                "eta_scale must be a finite number ≥ 0",
            ),
            (
                !(self.propensity.l2 >= 0.0 && self.propensity.l2.is_finite()),
                "propensity.l2 must be a finite number ≥ 0",
            ),
            (
                !(self.propensity.clip >= 0.0 && self.propensity.clip <= 20.0),
                "propensity.clip must lie in [0, 20]",
            ),
            (
                !(self.propensity.floor >= 0.0 && self.propensity.floor.is_finite()),
                "propensity.floor must be a finite number ≥ 0",
            ),
        ];
        match checks.iter().find(|(bad, _)| *bad) {
            Some((_, why)) => Err(why.to_string()),
            None => Ok(()),
        }
    }

    /// The run's settings: the checkpoint's, with the adaptation's
    /// schedule.
    pub fn run_config(&self, trained: &TrainConfig) -> TrainConfig {
        TrainConfig {
            steps: self.steps,
            seed: self.seed,
            epsilon_start: self.epsilon_start,
            epsilon_end: self.epsilon_end,
            epsilon_steps: self.epsilon_steps,
            learning_starts: self.learning_starts,
            p_succ: self.p_succ,
            eval_every: self.eval_every,
            ..trained.clone()
        }
    }
}

/// The propensity's settings. Every field has a documented default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PropensityConfig {
    /// The L2 penalty ½·l2·‖w‖² against a sum of class-balanced log
    /// losses (scikit-learn's 1/C; Meta-Q-Learning's default C = 1).
    /// Default 1.0.
    pub l2: f64,
    /// β = exp(−max(f, −clip)), so β ≤ e^clip. Default 1.2 (MQL's range is
    /// 1–2).
    pub clip: f64,
    /// β below this is set to 0. Default 0.1 (MQL's).
    pub floor: f64,
}

impl Default for PropensityConfig {
    fn default() -> Self {
        PropensityConfig {
            l2: 1.0,
            clip: 1.2,
            floor: 0.1,
        }
    }
}
