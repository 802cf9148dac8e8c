//! Checkpoints: θ, a sample of the training replay (the D_meta that
//! adaptation reweighs) and the metadata that rebuilds everything, as one
//! safetensors file; and, in the middle of a run, the state to go on from.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use ltl::{Arena, TaskSet};
use replay::{FeatureTable, Snapshot, Transition};
use serde::{Deserialize, Serialize};
use world::{GridMap, NUM_ACTIONS};

use crate::Learner;
use crate::error::{Error, Result};
use crate::eval::Metrics;
use crate::runner::Trained;
use job::checkpoint::{CHECKPOINT_FORMAT, FORMAT, RESUME_INSERTED, RESUME_UPDATES, TRAINING_STEPS};
use job::{Setup, TrainConfig};
use net::Dims;

/// What a checkpoint's reader needs to rebuild everything.
pub fn checkpoint_metadata(
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
) -> serde_json::Result<HashMap<String, String>> {
    let subtasks: Vec<String> = setup
        .world
        .subtasks()
        .ids()
        .map(|s| ltl::print(&setup.arena, setup.world.subtasks().formula(s)))
        .collect();
    let tasks: Vec<(String, String)> = setup
        .tasks
        .tasks
        .iter()
        .map(|t| (t.name.clone(), ltl::print(&setup.arena, t.formula)))
        .collect();
    Ok(HashMap::from([
        (FORMAT.to_string(), CHECKPOINT_FORMAT.to_string()),
        (
            "mqmt_version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("propositions".to_string(), serde_json::to_string(props)?),
        (
            "features".to_string(),
            serde_json::to_string(&cfg.features)?,
        ),
        ("window".to_string(), cfg.window.to_string()),
        ("gamma".to_string(), cfg.learner.gamma.to_string()),
        ("learner".to_string(), serde_json::to_string(&cfg.learner)?),
        ("dims".to_string(), serde_json::to_string(&setup.dims())?),
        ("subtasks".to_string(), serde_json::to_string(&subtasks)?),
        ("tasks".to_string(), serde_json::to_string(&tasks)?),
        (TRAINING_STEPS.to_string(), steps.to_string()),
        ("train_config".to_string(), serde_json::to_string(cfg)?),
    ]))
}

/// The tensors a checkpoint stores its replay sample under.
const REPLAY_TENSORS: [&str; 9] = [
    "replay.obs",
    "replay.next_obs",
    "replay.action",
    "replay.next_label",
    "replay.reward",
    "replay.terminal",
    "replay.prev",
    "replay.subtask",
    "replay.root",
];

/// Writes a run's checkpoint: θ, the replay sample, and the metadata.
pub fn save_checkpoint(
    path: &Path,
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
    trained: &Trained,
) -> Result<()> {
    save_learner(
        path,
        setup,
        cfg,
        props,
        steps,
        &trained.learner,
        &trained.replay,
        None,
    )
}

/// [`save_checkpoint`] of a learner and a replay sample that a run still
/// holds (a checkpoint in the middle of training); with `resume`, also
/// everything the run needs to go on from it ([`load_resume`]).
#[allow(clippy::too_many_arguments)]
pub fn save_learner(
    path: &Path,
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
    learner: &Learner,
    replay: &Snapshot,
    resume: Option<&ResumePoint>,
) -> Result<()> {
    let unwritable = |e: &dyn std::fmt::Display| Error::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut meta = checkpoint_metadata(setup, cfg, props, steps).map_err(|e| unwritable(&e))?;
    // Labels are alphabet indices of this map: keep their propositions, so
    // another map's alphabet can read them.
    let alphabet = setup.world.subtasks().alphabet();
    let labels: Vec<Vec<String>> = alphabet
        .iter()
        .map(|(_, l)| {
            l.props()
                .map(|p| setup.arena.prop_name(p).to_string())
                .collect()
        })
        .collect();
    meta.insert(
        "replay_labels".to_string(),
        serde_json::to_string(&labels).map_err(|e| unwritable(&e))?,
    );
    let mut extra = replay_columns(setup, replay);
    if let Some(point) = resume {
        let (state, state_meta) = learner.resume_state()?;
        extra.extend(state);
        meta.extend(state_meta);
        extra.extend(resume_columns(&point.replay));
        meta.insert(RESUME_INSERTED.into(), point.inserted.to_string());
        meta.insert("resume.instance".into(), point.instance.to_string());
        let shards = serde_json::to_string(&point.shards).map_err(|e| unwritable(&e))?;
        let metrics = serde_json::to_string(&point.metrics).map_err(|e| unwritable(&e))?;
        meta.insert("resume.shards".into(), shards);
        meta.insert("resume.metrics".into(), metrics);
    }
    learner.save(path, &extra, meta).map_err(|e| unwritable(&e))
}

/// The replay sample as the checkpoint's tensors: the cells' features
/// (so that a reader on another map, which cannot look the cells up,
/// still has what the agent sensed) and each transition's action, label,
/// reward, end, link, sub-task and task.
fn replay_columns(setup: &Setup, replay: &Snapshot) -> Vec<net::Extra> {
    let features = setup.features();
    let r = &replay.items;
    let (n, d) = (r.len(), features.dim());
    let obs = |cell: fn(&Transition) -> u32| -> Vec<f32> {
        r.iter()
            .flat_map(|t| features.row(cell(t)))
            .copied()
            .collect()
    };
    let column = |f: fn(&Transition) -> f32| r.iter().map(f).collect::<Vec<f32>>();
    vec![
        (REPLAY_TENSORS[0].to_string(), vec![n, d], obs(|t| t.cell)),
        (
            REPLAY_TENSORS[1].to_string(),
            vec![n, d],
            obs(|t| t.next_cell),
        ),
        (
            REPLAY_TENSORS[2].to_string(),
            vec![n],
            column(|t| t.action as f32),
        ),
        (
            REPLAY_TENSORS[3].to_string(),
            vec![n],
            column(|t| t.next_label as f32),
        ),
        (REPLAY_TENSORS[4].to_string(), vec![n], column(|t| t.reward)),
        (
            REPLAY_TENSORS[5].to_string(),
            vec![n],
            column(|t| t.terminal() as u8 as f32),
        ),
        (
            REPLAY_TENSORS[6].to_string(),
            vec![n],
            replay.prev.iter().map(|&p| p as f32).collect(),
        ),
        (
            REPLAY_TENSORS[7].to_string(),
            vec![n],
            column(|t| t.subtask as f32),
        ),
        (
            REPLAY_TENSORS[8].to_string(),
            vec![n],
            column(|t| t.root as f32),
        ),
    ]
}

/// Metadata field `k` of the checkpoint at `path`, read as JSON.
fn meta_json<T: serde::de::DeserializeOwned>(
    meta: &HashMap<String, String>,
    path: &Path,
    k: &str,
) -> Result<T> {
    let text = meta
        .get(k)
        .ok_or_else(|| Error::checkpoint(path, format!("the checkpoint has no '{k}' metadata")))?;
    serde_json::from_str(text)
        .map_err(|e| Error::checkpoint(path, format!("its '{k}' metadata: {e}")))
}

/// The most transitions of the replay a checkpoint keeps to resume from
/// (a larger replay goes on from its newest this many): what one sampled
/// message carries well under gRPC's message limit.
pub const MAX_RESUME_REPLAY: usize = 1_000_000;

/// The tensors a checkpoint stores the replay to resume from under
/// (cells, not features: what a replay shard holds).
const RESUME_TENSORS: [&str; 9] = [
    "resume.replay.cell",
    "resume.replay.next_cell",
    "resume.replay.action",
    "resume.replay.next_label",
    "resume.replay.reward",
    "resume.replay.subtask",
    "resume.replay.root",
    "resume.replay.terminal",
    "resume.replay.prev",
];

fn resume_columns(r: &Snapshot) -> Vec<net::Extra> {
    let n = r.len();
    let col = |name: &str, f: fn(&Transition) -> f32| {
        (name.to_string(), vec![n], r.items.iter().map(f).collect())
    };
    vec![
        col(RESUME_TENSORS[0], |t| t.cell as f32),
        col(RESUME_TENSORS[1], |t| t.next_cell as f32),
        col(RESUME_TENSORS[2], |t| t.action as f32),
        col(RESUME_TENSORS[3], |t| t.next_label as f32),
        col(RESUME_TENSORS[4], |t| t.reward),
        col(RESUME_TENSORS[5], |t| t.subtask as f32),
        col(RESUME_TENSORS[6], |t| t.root as f32),
        col(RESUME_TENSORS[7], |t| t.terminal() as u8 as f32),
        (
            RESUME_TENSORS[8].to_string(),
            vec![n],
            r.prev.iter().map(|&p| p as f32).collect(),
        ),
    ]
}

/// Where a run stood at a checkpoint it can go on from.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ResumePoint {
    /// Transitions the run had taken in.
    pub inserted: u64,
    /// The replay: cells and episode links, oldest first.
    pub replay: Snapshot,
    /// The run of the shard the replay is from (0: unknown).
    pub instance: u64,
    /// What the learner had of every run of every shard.
    pub shards: Vec<ShardRecord>,
    /// The greedy tests so far.
    pub metrics: Vec<Metrics>,
}

/// What a learner had of one run of a replay shard at a checkpoint.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardRecord {
    /// The shard's run.
    pub instance: u64,
    /// Transitions it had taken in.
    pub inserted: u64,
    /// Batches from it the learner had used.
    pub taken: u64,
}

/// A checkpoint to go on from: its tensors and metadata (for
/// [`Learner::resume`]), the updates it had made, and the run's point.
pub struct Resume {
    /// Every tensor of the file.
    pub tensors: HashMap<String, candle_core::Tensor>,
    /// Its metadata.
    pub meta: HashMap<String, String>,
    /// Updates made.
    pub updates: u64,
    /// Transitions, replay and tests.
    pub point: ResumePoint,
}

/// Reads a checkpoint written with a [`ResumePoint`], checked.
pub fn load_resume(path: &Path) -> Result<Resume> {
    let (tensors, meta) = net::load_file(path)
        .map_err(|e| Error::checkpoint(path, format!("not a readable checkpoint: {e}")))?;
    let bad = |what: &str| Error::checkpoint(path, format!("cannot resume from it: {what}"));
    let count = |k: &str| {
        meta.get(k)
            .and_then(|v| v.parse::<u64>().ok())
            .ok_or_else(|| bad(&format!("no '{k}'")))
    };
    let (inserted, updates) = (count(RESUME_INSERTED)?, count(RESUME_UPDATES)?);
    let metrics: Vec<Metrics> = serde_json::from_str(
        meta.get("resume.metrics")
            .ok_or_else(|| bad("no 'resume.metrics'"))?,
    )
    .map_err(|e| bad(&format!("its tests: {e}")))?;
    let instance = count("resume.instance").unwrap_or(0);
    let shards: Vec<ShardRecord> = match meta.get("resume.shards") {
        Some(text) => serde_json::from_str(text).map_err(|e| bad(&format!("its shards: {e}")))?,
        None => Vec::new(),
    };
    let mut cols = Vec::new();
    for name in RESUME_TENSORS {
        let t = tensors
            .get(name)
            .ok_or_else(|| bad(&format!("no tensor '{name}'")))?;
        let column = t.flatten_all().and_then(|t| t.to_vec1::<f32>());
        cols.push(column.map_err(|e| bad(&format!("its tensor '{name}': {e}")))?);
    }
    let n = cols[0].len();
    let whole = |v: f32| v.fract() == 0.0 && (0.0..16_777_216.0).contains(&v);
    if cols.iter().any(|c| c.len() != n)
        || !cols[..4]
            .iter()
            .chain(&cols[5..8])
            .flatten()
            .all(|&v| whole(v))
        || !cols[2].iter().all(|&a| a < NUM_ACTIONS as f32)
        || !cols[3].iter().all(|&l| l <= u16::MAX as f32)
        || !cols[8]
            .iter()
            .enumerate()
            .all(|(i, &p)| p == -1.0 || (whole(p) && (p as usize) < i))
    {
        return Err(bad("its replay is malformed"));
    }
    let items = (0..n)
        .map(|i| Transition {
            episode: 0,
            cell: cols[0][i] as u32,
            next_cell: cols[1][i] as u32,
            action: cols[2][i] as u8,
            next_label: cols[3][i] as u16,
            reward: cols[4][i],
            subtask: cols[5][i] as u32,
            root: cols[6][i] as u32,
            flags: Transition::flags(cols[7][i] != 0.0, false),
        })
        .collect();
    let replay = Snapshot {
        items,
        prev: cols[8].iter().map(|&p| p as i64).collect(),
    };
    Ok(Resume {
        tensors,
        meta,
        updates,
        point: ResumePoint {
            inserted,
            replay,
            instance,
            shards,
            metrics,
        },
    })
}

/// The replay sample a checkpoint carries: transitions whose labels are
/// named by their propositions, and what the agent sensed in them.
#[derive(Clone, Debug, Default)]
pub struct ReplaySample {
    /// The transitions; `next_label` indexes `labels`, and the cells index
    /// `features` (row 2i is what transition i sensed in s, row 2i + 1 in
    /// s'): the training map's cells mean nothing on another map.
    pub snapshot: Snapshot,
    /// The observation features of the transitions' states.
    pub features: FeatureTable,
    /// Each label's propositions.
    pub labels: Vec<Vec<String>>,
}

/// A loaded checkpoint: the learner and what it was trained with.
pub struct Checkpoint {
    /// The network, ready to act.
    pub learner: Learner,
    /// The feature layout's propositions.
    pub props: Vec<String>,
    /// The run's settings.
    pub config: TrainConfig,
    /// Environment steps it was trained for.
    pub training_steps: u64,
    /// The training replay's sample (empty when it kept none).
    pub replay: ReplaySample,
    /// The training sub-tasks' formulas, class 2 first (0 and 1 are
    /// `true` and `false`), as the replay sample's class ids count them.
    pub subtask_formulas: Vec<String>,
    /// The training tasks: (name, formula).
    pub task_formulas: Vec<(String, String)>,
}

/// Reads the replay sample back from a checkpoint's tensors.
fn read_replay(
    tensors: &HashMap<String, candle_core::Tensor>,
    meta: &HashMap<String, String>,
    obs_dim: usize,
) -> std::result::Result<ReplaySample, String> {
    let labels: Vec<Vec<String>> = match meta.get("replay_labels") {
        Some(text) => {
            serde_json::from_str(text).map_err(|e| format!("its replay's labels: {e}"))?
        }
        None => return Ok(ReplaySample::default()),
    };
    let mut columns = Vec::new();
    for name in REPLAY_TENSORS {
        let t = tensors
            .get(name)
            .ok_or_else(|| format!("the checkpoint has no tensor '{name}'"))?;
        let column = t.flatten_all().and_then(|t| t.to_vec1::<f32>());
        columns.push(column.map_err(|e| format!("its tensor '{name}': {e}"))?);
    }
    let n = columns[2].len();
    let whole = |v: f32, below: f32| v.fract() == 0.0 && v >= 0.0 && v < below;
    if columns[0].len() != n * obs_dim
        || columns[1].len() != n * obs_dim
        || !columns[2].iter().all(|&a| whole(a, NUM_ACTIONS as f32))
        || !columns[3].iter().all(|&l| whole(l, labels.len() as f32))
        || !columns[6].iter().all(|&p| p == -1.0 || whole(p, n as f32))
        || !columns[7..]
            .iter()
            .flatten()
            .all(|&c| whole(c, u32::MAX as f32))
    {
        return Err("the checkpoint's replay sample is malformed".to_string());
    }
    let mut table = Vec::with_capacity(2 * n * obs_dim);
    for i in 0..n {
        table.extend_from_slice(&columns[0][i * obs_dim..(i + 1) * obs_dim]);
        table.extend_from_slice(&columns[1][i * obs_dim..(i + 1) * obs_dim]);
    }
    let items = (0..n)
        .map(|i| Transition {
            episode: 0,
            cell: 2 * i as u32,
            next_cell: 2 * i as u32 + 1,
            action: columns[2][i] as u8,
            next_label: columns[3][i] as u16,
            reward: columns[4][i],
            subtask: columns[7][i] as u32,
            root: columns[8][i] as u32,
            flags: Transition::flags(columns[5][i] != 0.0, false),
        })
        .collect();
    let snapshot = Snapshot {
        items,
        prev: columns[6].iter().map(|&p| p as i64).collect(),
    };
    snapshot.check().map_err(|e| e.to_string())?;
    Ok(ReplaySample {
        snapshot,
        features: FeatureTable {
            dim: obs_dim,
            table,
        },
        labels,
    })
}

/// Where a replay shard goes on from the checkpoint at `path`: its
/// replay, the transitions the run had taken in, and the batches the
/// learner had used of that shard's run; `None` for the job's trained
/// checkpoint, which has no replay to go on from (training is over, and
/// the shard only stands by).
pub fn shard_resume(path: &Path) -> Result<Option<replay::server::Resumed>> {
    if job::checkpoint::resume_counts(path)?.is_none() {
        return Ok(None);
    }
    let r = load_resume(path)?;
    let used = match r
        .point
        .shards
        .iter()
        .find(|s| s.instance == r.point.instance)
    {
        Some(s) => s.taken,
        None => r.updates,
    };
    Ok(Some(replay::server::Resumed {
        replay: r.point.replay,
        inserted: r.point.inserted,
        used,
        instance: r.point.instance,
    }))
}

/// Reads a checkpoint written by `mqmt train`.
pub fn load_checkpoint(path: &Path) -> Result<Checkpoint> {
    let (tensors, meta) = net::load_file(path)
        .map_err(|e| Error::checkpoint(path, format!("not a readable checkpoint: {e}")))?;
    let field = |k: &str| {
        meta.get(k)
            .map(String::as_str)
            .ok_or_else(|| Error::checkpoint(path, format!("the checkpoint has no '{k}' metadata")))
    };
    if field(FORMAT)? != CHECKPOINT_FORMAT {
        return Err(Error::checkpoint(
            path,
            format!("unknown checkpoint format '{}'", field(FORMAT)?),
        ));
    }
    let props: Vec<String> = meta_json(&meta, path, "propositions")?;
    let mut config: TrainConfig = meta_json(&meta, path, "train_config")?;
    let dims: Dims = meta_json(&meta, path, "dims")?;
    // The network's shape decides, whatever a setting's default was when
    // the checkpoint was written (one from before chains has none).
    config.chains = dims.chain_slots();
    let training_steps = field(TRAINING_STEPS)?
        .parse()
        .map_err(|e| Error::checkpoint(path, format!("its 'training_steps' metadata: {e}")))?;
    let mut learner = Learner::new(dims, config.learner.clone(), 0)?;
    learner
        .load_weights(&tensors)
        .map_err(|e| Error::checkpoint(path, e))?;
    let replay = read_replay(&tensors, &meta, dims.obs).map_err(|e| Error::checkpoint(path, e))?;
    let subtask_formulas = meta_json(&meta, path, "subtasks")?;
    let task_formulas = meta_json(&meta, path, "tasks")?;
    Ok(Checkpoint {
        learner,
        props,
        config,
        training_steps,
        replay,
        subtask_formulas,
        task_formulas,
    })
}

/// The setup of `map` and `tasks` for checkpoint `ck` (read from
/// `ck_name`), refusing a map or tasks whose propositions are not the
/// checkpoint's, or features of another size. Errors name the files.
pub fn setup_for(
    ck: Checkpoint,
    ck_name: &str,
    map: GridMap,
    map_name: &str,
    arena: Arena,
    tasks: TaskSet,
    tasks_name: &str,
) -> std::result::Result<(Setup, Checkpoint), String> {
    let mut on_map: Vec<String> = map.props().to_vec();
    on_map.sort();
    let mut layout = ck.props.clone();
    layout.sort();
    if on_map != layout {
        return Err(format!(
            "{}: the map's propositions [{}] are not the checkpoint's [{}]",
            map_name,
            on_map.join(", "),
            layout.join(", ")
        ));
    }
    for task in &tasks.tasks {
        for (name, pos) in task.proposition_positions() {
            if !ck.props.contains(&name) {
                return Err(format!(
                    "{tasks_name}:{pos}: proposition '{name}' is not one the checkpoint {ck_name} was trained with"
                ));
            }
        }
    }
    let setup =
        Setup::new(arena, tasks, map, &ck.props, &ck.config).map_err(|e| format!("{e:#}"))?;
    let (here, trained) = (setup.dims(), ck.learner.dims());
    if here.obs != trained.obs {
        return Err(format!(
            "{}: this map gives {} observation features but the checkpoint expects {} (LPOPL features depend on the map)",
            map_name, here.obs, trained.obs
        ));
    }
    if here != trained {
        return Err(format!(
            "{ck_name}: the checkpoint's network reads its inputs otherwise than these settings build them (its head, chains or encoding)"
        ));
    }
    Ok((setup, ck))
}

/// Where a run writes its files.
pub fn out_paths(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join("checkpoint.safetensors"), dir.join("metrics.csv"))
}
