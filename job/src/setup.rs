//! What a job's settings build on a map and its tasks ([`Setup`]): the
//! world, the sub-task encoding, the chain values and the exact optima.

use ltl::{Arena, SubtaskId, TaskSet};
use net::{Dims, Head, MoveValues, Sensed};
use world::{
    ChainValues, Encoding, GridMap, NUM_ACTIONS, TreeShape, World, WorldConfig, feature_props,
    optimum,
};

use crate::{EncodingKind, SetupError, TrainConfig};

/// A world, its tasks, and everything the learner needs from them.
pub struct Setup {
    /// The formulas.
    pub arena: Arena,
    /// The tasks.
    pub tasks: TaskSet,
    /// The map.
    pub map: GridMap,
    /// The precomputed world.
    pub world: World,
    /// The encoding of every sub-task class.
    pub encoding: Encoding,
    /// Which encoding it is.
    pub kind: EncodingKind,
    /// The fewest steps for each task from `A` (`None`: impossible).
    pub optimal: Vec<Option<usize>>,
    /// The three-goal chain values of every class and cell, when the
    /// network reads them (`TrainConfig::chains`).
    pub chains: Option<ChainValues>,
    /// The gated head learns sensor features' move values
    /// (`learner.model.sensed`).
    pub sensed: bool,
    /// The discount of the normalised reward greedy tests report
    /// ([`TrainConfig::metric_gamma`]).
    pub metric_gamma: f64,
}

impl Setup {
    /// Builds the world of `map` for `tasks` with the feature layout
    /// `props`.
    pub fn new(
        mut arena: Arena,
        tasks: TaskSet,
        map: GridMap,
        props: &[String],
        cfg: &TrainConfig,
    ) -> Result<Setup, SetupError> {
        let formulas = tasks.formulas();
        let wcfg = WorldConfig {
            features: cfg.features,
            window: cfg.window,
            gamma: cfg.learner.gamma,
            shaping: cfg.shaping,
            routes: cfg.routes,
            ..Default::default()
        };
        let world = World::new(&map, &mut arena, &formulas, props, &wcfg)?;
        let encoding = match cfg.encoding {
            EncodingKind::Gains => Encoding::for_props(
                world.subtasks(),
                world.shaping(),
                &arena,
                props,
                cfg.encoding_depth(),
            ),
            EncodingKind::OneHot => Encoding::one_hot(world.subtasks()),
            EncodingKind::Graph => {
                let gnn = cfg.learner.model.gnn.unwrap_or_default();
                let shape = TreeShape {
                    nodes: gnn.nodes,
                    props: gnn.props,
                };
                Encoding::graph(world.subtasks(), &arena, props, shape)
                    .map_err(SetupError::Encoding)?
            }
        };
        let optimal = (0..formulas.len())
            .map(|i| optimum(&world, i, world.start()).map(|o| o.steps))
            .collect();
        let chained = cfg.chains > 0
            && cfg.encoding == EncodingKind::Gains
            && cfg.learner.model.head == Head::Gated
            && world.route_values().is_some();
        let chains = chained.then(|| {
            let labels = world::prop_labels(world.subtasks(), &arena, props);
            let found = world::chains(world.subtasks(), world.shaping(), &labels);
            let gamma = cfg.learner.gamma as f32;
            ChainValues::new(&found, cfg.chains, world.num_cells(), NUM_ACTIONS, |c| {
                world.chain_values(c, gamma)
            })
        });
        Ok(Setup {
            arena,
            tasks,
            map,
            world,
            encoding,
            kind: cfg.encoding,
            optimal,
            chains,
            sensed: cfg.learner.model.sensed,
            metric_gamma: cfg.metric_gamma,
        })
    }

    /// Appends the network's input row for cell `c` under sub-task
    /// `shown`: its observation, the encoding, and the chain values when
    /// the network reads them.
    pub fn push_input(&self, c: u32, shown: SubtaskId, out: &mut Vec<f32>) {
        out.extend_from_slice(self.world.obs(c));
        out.extend_from_slice(self.encoding.row(shown));
        if let Some(chains) = &self.chains {
            out.extend_from_slice(chains.row(shown, c));
        }
    }

    /// The tasks' names, in order: the columns of `metrics.csv`.
    pub fn task_names(&self) -> Vec<String> {
        self.tasks.tasks.iter().map(|t| t.name.clone()).collect()
    }

    /// The world's observation features by cell.
    pub fn features(&self) -> replay::Features<'_> {
        replay::Features::new(self.world.obs_dim(), self.world.feature_table())
    }

    /// The network's input sizes.
    pub fn dims(&self) -> Dims {
        let chains = self.chains.as_ref().map_or(0, ChainValues::slots);
        Dims {
            obs: self.world.obs_dim(),
            enc: self.encoding.dim(),
            actions: NUM_ACTIONS,
            // The gated head reads the gains' columns.
            moves: move_values(&self.world)
                .filter(|m| self.kind == EncodingKind::Gains && (m.sensed.is_none() || self.sensed))
                .map(|m| MoveValues { chains, ..m }),
        }
    }
}

/// The hidden width of the network that learns a sensor observation's
/// per-proposition move values.
const SENSED_HIDDEN: usize = 64;

/// Where `world`'s observations hold the per-move values the gated head
/// reads, or for sensor features what the network learns them from
/// (`None` for features without either).
pub fn move_values(world: &World) -> Option<MoveValues> {
    if let Some((window, compass)) = world.sensor_layout() {
        return Some(MoveValues {
            offset: 0,
            props: world.props().len(),
            stride: 0,
            lead: 0,
            gains: world.obs_dim() + 1,
            routes: None,
            chains: 0,
            sensed: Some(Sensed {
                window,
                compass,
                hidden: SENSED_HIDDEN,
            }),
        });
    }
    world.move_values().map(|(offset, stride)| MoveValues {
        offset,
        props: world.props().len(),
        stride,
        lead: 1,
        // The encoding follows the observation: [g(φ)] then the gains.
        gains: world.obs_dim() + 1,
        routes: world.route_values(),
        chains: 0,
        sensed: None,
    })
}

/// The feature layout for a run on `map`: its propositions and the tasks'.
pub fn layout(map: &GridMap, arena: &Arena, tasks: &TaskSet) -> Vec<String> {
    feature_props(map, arena, &tasks.formulas())
}
