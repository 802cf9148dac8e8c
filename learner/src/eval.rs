//! Greedy tests: every task rolled out from `A` with the greedy policy,
//! normalised by the exact optimum, and the rows of `metrics.csv`.

use std::io::Write;
use std::path::Path;

use actor::{Policy, argmax, transition};
use candle_core::Result;
use ltl::SubtaskId;
use replay::Ring;
use serde::{Deserialize, Serialize};
use world::{EnvConfig, Envs, NUM_ACTIONS, Steps};

use crate::Learner;
use crate::policy::{Inputs, Net};
use job::{Setup, TrainConfig};

/// One task's greedy test result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// The task's name.
    pub name: String,
    /// The formula.
    pub formula: String,
    /// Whether the greedy policy finished it within the cap.
    pub success: bool,
    /// The steps it took (when it succeeded).
    pub steps: Option<usize>,
    /// γ^(k−1) when it succeeded in k steps, else 0.
    pub discounted_return: f64,
    /// The fewest steps possible.
    pub optimal_steps: Option<usize>,
    /// The return normalised by the optimum's.
    pub normalized: f64,
}

impl TaskResult {
    /// Task `i` of `setup`, finished in `steps` moves (`None`: not
    /// finished), scored against its optimum at `setup.metric_gamma`.
    pub fn of(setup: &Setup, i: usize, steps: Option<usize>) -> TaskResult {
        let gamma = setup.metric_gamma;
        let task = &setup.tasks.tasks[i];
        let discounted_return = steps.map_or(0.0, |k| gamma.powi(k as i32 - 1));
        let optimal_steps = setup.optimal[i];
        let normalized = match (optimal_steps, steps) {
            (Some(best), Some(_)) => discounted_return / gamma.powi(best as i32 - 1),
            _ => 0.0,
        };
        TaskResult {
            name: task.name.clone(),
            formula: ltl::print(&setup.arena, task.formula),
            success: steps.is_some(),
            steps,
            discounted_return,
            optimal_steps,
            normalized,
        }
    }
}

/// How near a network's Q-values are to the exact ones for one sub-task,
/// over the free cells where not every action is as good.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubtaskFit {
    /// The sub-task's formula.
    pub formula: String,
    /// Cells counted.
    pub cells: usize,
    /// The share of them whose greedy action is an optimal one.
    pub optimal_share: f64,
    /// The root mean square of Q − Q̃* over them and every action.
    pub rms_error: f64,
}

/// Every sub-task's [`SubtaskFit`] against Q̃*, the exact shaped values by
/// value iteration over the real dynamics without slip
/// ([`world::q_star`]), over the cells where the actions' values differ: where a greedy test only says whether the path
/// from `A` got there, this says in how much of the map the network has
/// learned each sub-task. A network with a context reads that of an
/// episode's first step (all zeros).
pub fn against_optimum(setup: &Setup, learner: &Learner) -> Result<Vec<SubtaskFit>> {
    let w = &setup.world;
    let q_star = world::q_star(w, 1e-9);
    let classes = w.subtasks().num_classes();
    let cells = w.num_cells();
    let shape = setup
        .dims()
        .context_shape(learner.config().model.context_len);
    let context = vec![0.0; cells * shape.len * shape.step()];
    let mut fits = Vec::new();
    for s in w.subtasks().ids() {
        let mut x = Vec::new();
        for c in 0..cells as u32 {
            setup.push_input(c, s, &mut x);
        }
        let q = learner.q_values(&x, cells, &context)?;
        let (mut counted, mut optimal, mut squares) = (0usize, 0usize, 0.0f64);
        for c in 0..cells {
            let exact = &q_star[(c * classes + s.index()) * NUM_ACTIONS..][..NUM_ACTIONS];
            let best = exact.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let worst = exact.iter().copied().fold(f64::INFINITY, f64::min);
            // Every action is as good (the sub-task cannot be finished
            // from here): nothing to get right.
            if best - worst < 1e-9 {
                continue;
            }
            let row = &q[c * NUM_ACTIONS..][..NUM_ACTIONS];
            counted += 1;
            if exact[argmax(row)] >= best - 1e-9 {
                optimal += 1;
            }
            squares += row
                .iter()
                .zip(exact)
                .map(|(&a, &b)| (a as f64 - b).powi(2))
                .sum::<f64>();
        }
        let n = counted.max(1) as f64;
        fits.push(SubtaskFit {
            formula: ltl::syntax::print(&setup.arena, w.subtasks().formula(s)),
            cells: counted,
            optimal_share: optimal as f64 / n,
            rms_error: (squares / (n * NUM_ACTIONS as f64)).sqrt(),
        });
    }
    Ok(fits)
}

/// Greedy rollouts from `A` for every task, all stepped together.
pub fn evaluate(setup: &Setup, learner: &Learner, max_steps: u32) -> Result<Vec<TaskResult>> {
    let n = setup.tasks.len();
    let cfg = EnvConfig {
        slip: 0.0,
        max_steps,
        random_start: false,
    };
    let mut envs = Envs::new(&setup.world, n, 0, 0, cfg);
    for i in 0..n {
        envs.set_task(&setup.world, i, i);
    }
    let mut ring = Ring::new(n * max_steps as usize + 1);
    let mut last: Vec<Option<u64>> = vec![None; n];
    let mut finished: Vec<Option<(bool, usize)>> = vec![None; n];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let mut greedy = Net {
        setup,
        learner,
        inputs: &mut inputs,
    };
    for t in 1..=max_steps as usize {
        let q = greedy.q_values(&envs, &last, &ring)?;
        let actions: Vec<u8> = q
            .chunks_exact(NUM_ACTIONS)
            .map(|q| argmax(q) as u8)
            .collect();
        envs.step(&setup.world, &actions, &mut out);
        for i in 0..n {
            if finished[i].is_some() {
                continue;
            }
            let tr = transition(&setup.world, &out, actions[i], i, i, i as u64);
            last[i] = Some(ring.push(&tr));
            if tr.last() {
                finished[i] = Some((out.next_subtask[i] == SubtaskId::TRUE, t));
            }
        }
        if finished.iter().all(Option::is_some) {
            break;
        }
    }
    Ok(finished
        .iter()
        .enumerate()
        .map(|(i, f)| TaskResult::of(setup, i, f.filter(|f| f.0).map(|f| f.1)))
        .collect())
}

/// The cells the greedy policy visits on task `task` from `A`, up to
/// `max_steps` moves, and whether it finished the task.
pub fn greedy_path(
    setup: &Setup,
    learner: &Learner,
    task: usize,
    max_steps: u32,
) -> Result<(Vec<u32>, bool)> {
    let cfg = EnvConfig {
        slip: 0.0,
        max_steps,
        random_start: false,
    };
    let mut envs = Envs::new(&setup.world, 1, task, 0, cfg);
    let mut ring = Ring::new(max_steps as usize + 1);
    let mut last = [None];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let mut greedy = Net {
        setup,
        learner,
        inputs: &mut inputs,
    };
    let mut path = vec![envs.cells()[0]];
    loop {
        let q = greedy.q_values(&envs, &last, &ring)?;
        let action = argmax(&q) as u8;
        envs.step(&setup.world, &[action], &mut out);
        let t = transition(&setup.world, &out, action, 0, task, 0);
        last[0] = Some(ring.push(&t));
        path.push(out.next_cell[0]);
        if t.last() {
            return Ok((path, out.next_subtask[0] == SubtaskId::TRUE));
        }
    }
}

/// One row of `metrics.csv`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Environment steps so far.
    pub step: u64,
    /// ε at this step.
    pub epsilon: f64,
    /// The mean loss since the previous row (NaN before any update; JSON
    /// writes it as null).
    #[serde(with = "nan_as_null")]
    pub loss: f64,
    /// Updates so far.
    pub updates: u64,
    /// Updates per second since the previous row.
    pub updates_per_sec: f64,
    /// The greedy test.
    pub eval: Vec<TaskResult>,
}

impl Metrics {
    /// The row of a greedy test before any step: zero-shot.
    pub fn before_any_step(setup: &Setup, learner: &Learner, cfg: &TrainConfig) -> Result<Metrics> {
        Ok(Metrics {
            step: 0,
            epsilon: cfg.epsilon_start,
            loss: f64::NAN,
            updates: 0,
            updates_per_sec: 0.0,
            eval: evaluate(setup, learner, cfg.eval_max_steps)?,
        })
    }

    /// The mean normalised discounted reward of the test.
    pub fn mean_normalized(&self) -> f64 {
        self.eval.iter().map(|r| r.normalized).sum::<f64>() / self.eval.len().max(1) as f64
    }

    /// The share of tasks the greedy policy finished.
    pub fn success_rate(&self) -> f64 {
        self.eval.iter().filter(|r| r.success).count() as f64 / self.eval.len().max(1) as f64
    }
}

/// A float that may be NaN, as JSON (which has no NaN): null.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_nan() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// Writes `metrics.csv`: step, ε, loss, updates, updates/s, the mean
/// normalised reward and success rate, then per task its success and
/// normalised reward.
pub fn write_metrics(
    path: &Path,
    names: &[String],
    rows: &[Metrics],
) -> std::result::Result<(), WriteError> {
    let written = |source| WriteError {
        path: path.to_path_buf(),
        source,
    };
    write_rows(path, names, rows).map_err(written)
}

/// A file that could not be written.
#[derive(Debug, thiserror::Error)]
#[error("writing {}: {source}", path.display())]
pub struct WriteError {
    /// The file.
    pub path: std::path::PathBuf,
    /// Why.
    pub source: std::io::Error,
}

fn write_rows(path: &Path, names: &[String], rows: &[Metrics]) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    write_header(&mut f, names)?;
    for m in rows {
        write_row(&mut f, m)?;
    }
    f.flush()?;
    Ok(())
}

fn write_header(f: &mut impl Write, names: &[String]) -> std::io::Result<()> {
    write!(
        f,
        "step,epsilon,loss,updates,updates_per_sec,mean_normalized,success_rate"
    )?;
    for n in names {
        write!(f, ",success_{n},normalized_{n}")?;
    }
    writeln!(f)
}

fn write_row(f: &mut impl Write, m: &Metrics) -> std::io::Result<()> {
    write!(
        f,
        "{},{:.4},{:.6},{},{:.1},{:.4},{:.4}",
        m.step,
        m.epsilon,
        m.loss,
        m.updates,
        m.updates_per_sec,
        m.mean_normalized(),
        m.success_rate()
    )?;
    for r in &m.eval {
        write!(f, ",{},{:.4}", r.success as u8, r.normalized)?;
    }
    writeln!(f)
}

/// A `metrics.csv` written as a run goes: the header when it is created,
/// then each greedy test's row, flushed at once, so a run that dies keeps
/// every test it made. The file's text is what [`write_metrics`] writes.
pub struct MetricsLog {
    path: std::path::PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Creates (or empties) `path` and writes the header for tasks `names`.
    pub fn create(path: &Path, names: &[String]) -> std::result::Result<MetricsLog, WriteError> {
        let written = |source| WriteError {
            path: path.to_path_buf(),
            source,
        };
        let mut file = std::fs::File::create(path).map_err(written)?;
        let mut head = Vec::new();
        write_header(&mut head, names).map_err(written)?;
        file.write_all(&head).map_err(written)?;
        Ok(MetricsLog {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one test's row and flushes it.
    pub fn append(&mut self, m: &Metrics) -> std::result::Result<(), WriteError> {
        let mut row = Vec::new();
        write_row(&mut row, m)
            .and_then(|()| self.file.write_all(&row))
            .and_then(|()| self.file.flush())
            .map_err(|source| WriteError {
                path: self.path.clone(),
                source,
            })
    }
}
