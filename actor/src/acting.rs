//! A batch of environments stepped ε-greedily on a [`Policy`]'s
//! Q-values, under LPOPL's curriculum (Alg. 2, lines 3–10).

use ltl::SubtaskId;
use rand::{RngExt, SeedableRng};
use replay::{Ring, Transition};
use serde::{Deserialize, Serialize};
use world::{EnvConfig, Envs, NUM_ACTIONS, Steps, World};

/// A Q-function the environments act on.
pub trait Policy {
    /// Why Q-values could not be had.
    type Error;

    /// Q-values, [`NUM_ACTIONS`] per environment, of each environment's
    /// state: its cell, sub-task and task (from `envs`) and its episode so
    /// far (its newest step's sequence number in `ring`, `last`, `None`
    /// at an episode's start).
    fn q_values(
        &mut self,
        envs: &Envs,
        last: &[Option<u64>],
        ring: &Ring,
    ) -> Result<Vec<f32>, Self::Error>;
}

/// How the environments run and the curriculum moves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActingConfig {
    /// Environments stepped together.
    pub envs: usize,
    /// The chance a move slips to a random other one.
    pub slip: f32,
    /// Episodes end after this many steps.
    pub max_episode_steps: u32,
    /// Start episodes at a random free cell (the task's μ_i), not at `A`.
    pub random_start: bool,
    /// The curriculum moves on once the current task's success rate passes
    /// this (the paper's p_succ) ...
    pub p_succ: f64,
    /// ... but not before this many steps on the task ...
    pub curriculum_min_steps: u64,
    /// ... and at the latest after this many.
    pub curriculum_max_steps: u64,
}

impl Default for ActingConfig {
    fn default() -> Self {
        ActingConfig {
            envs: 1,
            slip: 0.0,
            max_episode_steps: 100,
            random_start: true,
            p_succ: 0.9,
            curriculum_min_steps: 1_000,
            curriculum_max_steps: 50_000,
        }
    }
}

/// LPOPL's curriculum: round-robin over the tasks, leaving one once its
/// training success rate passes p_succ after a minimum of steps, or after
/// a maximum.
#[derive(Clone, Debug)]
pub struct Curriculum {
    tasks: usize,
    current: usize,
    steps: u64,
    episodes: u64,
    hits: u64,
}

impl Curriculum {
    /// Starts at task 0 of `tasks`.
    pub fn new(tasks: usize) -> Curriculum {
        Curriculum {
            tasks,
            current: 0,
            steps: 0,
            episodes: 0,
            hits: 0,
        }
    }

    /// The task being trained.
    pub fn current(&self) -> usize {
        self.current
    }

    /// Counts `n` steps on the current task.
    pub fn record_step(&mut self, cfg: &ActingConfig, n: u64) {
        self.steps += n;
        if self.steps >= cfg.curriculum_max_steps {
            self.advance();
        }
    }

    /// Counts an episode of the current task that ended.
    pub fn record_episode(&mut self, cfg: &ActingConfig, success: bool) {
        self.episodes += 1;
        self.hits += success as u64;
        let rate = self.hits as f64 / self.episodes as f64;
        if self.steps >= cfg.curriculum_min_steps && rate >= cfg.p_succ {
            self.advance();
        }
    }

    fn advance(&mut self) {
        self.current = (self.current + 1) % self.tasks;
        self.steps = 0;
        self.episodes = 0;
        self.hits = 0;
    }
}

/// The index of the largest Q-value (the first of equals).
pub fn argmax(q: &[f32]) -> usize {
    q.iter()
        .enumerate()
        .fold(0, |best, (i, &v)| if v > q[best] { i } else { best })
}

/// Environment `i`'s step in `out` as a transition of `task`'s episode
/// `episode`.
pub fn transition(
    world: &World,
    out: &Steps,
    action: u8,
    i: usize,
    task: usize,
    episode: u64,
) -> Transition {
    Transition {
        // An episode is told from the others of its writer by its low 32
        // bits.
        episode: episode as u32,
        cell: out.cell[i],
        next_cell: out.next_cell[i],
        subtask: out.subtask[i].0,
        root: world.roots()[task].0,
        reward: out.shaped[i],
        next_label: out.label[i].0,
        action,
        flags: Transition::flags(false, out.done[i] || out.truncated[i]),
    }
}

/// The acting half of a run: `envs` environments stepped together,
/// ε-greedy on a policy's Q-values, under the curriculum.
pub struct Acting {
    cfg: ActingConfig,
    envs: Envs,
    rng: rand::rngs::SmallRng,
    curriculum: Curriculum,
    last: Vec<Option<u64>>,
    episode: Vec<u64>,
    next_episode: u64,
    out: Steps,
}

impl Acting {
    /// Fresh environments on `world`'s `tasks` tasks, seeded by `seed`
    /// (and `stream`, so that the actors of one run differ).
    pub fn new(world: &World, tasks: usize, cfg: &ActingConfig, seed: u64, stream: u64) -> Acting {
        let n = cfg.envs;
        let env_cfg = EnvConfig {
            slip: cfg.slip,
            max_steps: cfg.max_episode_steps,
            random_start: cfg.random_start,
        };
        let mix = stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        Acting {
            cfg: cfg.clone(),
            envs: Envs::new(world, n, 0, seed ^ 0xE4E5 ^ mix, env_cfg),
            rng: rand::rngs::SmallRng::seed_from_u64(seed ^ 0xAC7 ^ mix),
            curriculum: Curriculum::new(tasks),
            last: vec![None; n],
            episode: (0..n as u64).collect(),
            next_episode: n as u64,
            out: Steps::default(),
        }
    }

    /// The environments stepped together.
    pub fn len(&self) -> usize {
        self.cfg.envs
    }

    /// Whether there are no environments (never, for a valid config).
    pub fn is_empty(&self) -> bool {
        self.cfg.envs == 0
    }

    /// Steps every environment once with ε = `eps`, storing each step in
    /// `ring` (which also holds the episodes' context) and handing it to
    /// `sent`.
    pub fn act<P: Policy>(
        &mut self,
        world: &World,
        policy: &mut P,
        ring: &mut Ring,
        eps: f64,
        sent: &mut dyn FnMut(&Transition),
    ) -> Result<(), P::Error> {
        let q = policy.q_values(&self.envs, &self.last, ring)?;
        let rng = &mut self.rng;
        let actions: Vec<u8> = q
            .chunks_exact(NUM_ACTIONS)
            .map(|q| {
                if rng.random::<f64>() < eps {
                    rng.random_range(0..NUM_ACTIONS) as u8
                } else {
                    argmax(q) as u8
                }
            })
            .collect();
        self.envs.step(world, &actions, &mut self.out);
        for (i, &action) in actions.iter().enumerate() {
            let task = self.envs.tasks()[i] as usize;
            let t = transition(world, &self.out, action, i, task, self.episode[i]);
            let seq = ring.push(&t);
            sent(&t);
            self.last[i] = Some(seq);
            if t.last() {
                self.last[i] = None;
                self.episode[i] = self.next_episode;
                self.next_episode += 1;
                if task == self.curriculum.current {
                    self.curriculum
                        .record_episode(&self.cfg, self.out.next_subtask[i] == SubtaskId::TRUE);
                }
                if self.envs.tasks()[i] as usize != self.curriculum.current {
                    self.envs.set_task(world, i, self.curriculum.current);
                }
            }
        }
        self.curriculum.record_step(&self.cfg, self.cfg.envs as u64);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_takes_the_first_of_equal_values() {
        assert_eq!(argmax(&[0.0, 2.0, 2.0, 1.0]), 1);
        assert_eq!(argmax(&[f32::NEG_INFINITY; 4]), 0);
    }

    #[test]
    fn the_curriculum_moves_on_after_success_or_its_maximum() {
        let cfg = ActingConfig {
            p_succ: 0.5,
            curriculum_min_steps: 10,
            curriculum_max_steps: 100,
            ..ActingConfig::default()
        };
        let mut c = Curriculum::new(3);
        // Success before the minimum of steps does not count yet.
        c.record_step(&cfg, 5);
        c.record_episode(&cfg, true);
        assert_eq!(c.current, 0);
        c.record_step(&cfg, 5);
        c.record_episode(&cfg, true);
        assert_eq!(c.current, 1);
        // Failing, it leaves at the maximum, and wraps around.
        c.record_step(&cfg, 100);
        assert_eq!(c.current, 2);
        c.record_step(&cfg, 100);
        assert_eq!(c.current, 0);
    }
}
