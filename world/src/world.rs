//! A labelled grid world for a set of tasks: the map's dynamics, labels,
//! the sub-task table and shaping, and per-cell observation features, all
//! precomputed so that a step is a handful of table lookups.
//!
//! # Observation layout
//!
//! [`Features::Sensor`] (the default) is what a robot senses without a
//! model of the dynamics: nothing in it reads walls outside its window or
//! searches the map. It has the same length and meaning on every map with
//! the same proposition list, so a model trained on one map runs on
//! another:
//! - a wall channel over the egocentric window of radius `r`: `(2r+1)²`
//!   flags, row-major around the agent (its own cell included, never a
//!   wall; outside the grid is wall);
//! - then one channel of `(2r+1)²` flags per proposition, in the world's
//!   proposition order: this cell carries p;
//! - then, per proposition, a compass of three numbers: the straight-line
//!   displacement (columns, then rows) to the nearest cell carrying it, each
//!   divided by [`COMPASS_RANGE`] and clamped to [−1, 1], and 1 if there is
//!   such a cell (all three 0 when there is none).
//!
//! [`Features::Planner`] is privileged: it reads the whole map's walls and
//! hands the network a planner's values (an option, not the default). It
//! has the same meaning on every map with the same proposition list:
//! - `(2r+1)² − 1` wall flags of the egocentric window of radius `r`
//!   (row-major around the agent, the agent's own cell left out; outside
//!   the grid is wall);
//! - then, for each proposition in the world's proposition order, five
//!   numbers: `γ^d` where `d` is the path distance (fewest moves) to the
//!   nearest cell carrying it (0 when there is none reachable) — the scale
//!   the values live on — and, for each action (up, right, down, left),
//!   `γ^d'` of the cell that action leads to (a wall bump stays put), so a
//!   move's worth for reaching the proposition can be read off directly;
//! - then, with [`WorldConfig::routes`] (the default), for each ordered
//!   pair of propositions (p, q), row-major, and each action, `γ^r'` where
//!   `r'` is the shortest route from the cell the action leads to through
//!   some cell carrying p on to the nearest cell carrying q from there:
//!   the move's worth for a two-goal sequence, which the nearest p alone
//!   gets wrong whenever a farther p lies on the better way to q.
//!
//! [`Features::Lpopl`] is LPOPL's representation, for fidelity to that
//! benchmark: the Manhattan distance from the agent to every labelled cell
//! of the map, in row-major order (map-specific, as in LPOPL).
//! of the map, in row-major order (map-specific, as in LPOPL).
//!
//! [`World::new`] (about 80 lines) precomputes everything a step reads:
//! cells, moves, labels, the sub-task table and shaping, then the
//! features (one function per kind).

mod features;

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

use ltl::{Alphabet, Arena, FormulaId, Label, LabelId, Shaping, SubtaskId, Subtasks};

use crate::map::{Cell, GridMap};

/// The four moves, as (row, column) offsets: up, right, down, left.
pub const MOVES: [(isize, isize); 4] = [(-1, 0), (0, 1), (1, 0), (0, -1)];
/// The number of actions.
pub const NUM_ACTIONS: usize = 4;

/// A proposition's block in [`Features::Planner`]: γ^d, then one per-move
/// value per action.
const PROP_BLOCK: usize = 1 + NUM_ACTIONS;

/// A proposition's compass in [`Features::Sensor`]: dx, dy, and whether it
/// exists.
const COMPASS_BLOCK: usize = 3;

/// The displacement a [`Features::Sensor`] compass reads as ±1: farther
/// goals read the same as this far, on every map.
pub const COMPASS_RANGE: f32 = 16.0;

/// Writes `γ^d` of the cell each action leads to, `moves[a]`, into `out`
/// (left alone where `d` is unreachable).
fn write_moves(moves: &[u32; NUM_ACTIONS], d: &[u32], gamma: f32, out: &mut [f32]) {
    for (o, &next) in out.iter_mut().zip(moves) {
        if d[next as usize] != u32::MAX {
            *o = gamma.powi(d[next as usize] as i32);
        }
    }
}

/// Which observation features a world computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Features {
    /// What the agent senses: an egocentric window of walls and
    /// propositions, and a compass to the nearest cell of each proposition
    /// (map-independent meaning, no model of the dynamics).
    #[default]
    Sensor,
    /// Privileged: per-proposition path distances from here and after each
    /// move, and two-goal route values, all computed from the whole map's
    /// walls (a planner's values; map-independent meaning). Read as
    /// `local` too, its name in checkpoints written before `sensor`.
    #[serde(alias = "local")]
    Planner,
    /// LPOPL's Manhattan distance to every labelled cell (map-specific).
    Lpopl,
}

/// How a world is built.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldConfig {
    /// The observation features.
    pub features: Features,
    /// The egocentric window's radius for [`Features::Sensor`] and
    /// [`Features::Planner`].
    pub window: usize,
    /// The discount for shaping (Alg. 1).
    pub gamma: f64,
    /// Whether rewards are shaped (eq. 2); off, R̃ is the base reward.
    pub shaping: bool,
    /// Whether [`Features::Planner`] carries the two-goal route values.
    pub routes: bool,
    /// The most formulas closing the tasks may reach.
    pub max_formulas: usize,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            features: Features::Sensor,
            window: 2,
            gamma: 0.9,
            shaping: true,
            routes: true,
            max_formulas: ltl::DEFAULT_MAX_FORMULAS,
        }
    }
}

/// A world could not be built.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WorldError {
    /// The sub-task set could not be built.
    #[error(transparent)]
    Ltl(#[from] ltl::Error),
    /// The feature proposition list does not cover the tasks.
    #[error("the feature layout has no entry for proposition '{0}' used by the tasks")]
    MissingProp(String),
}

/// The propositions of a map and of the tasks, sorted: the natural feature
/// layout when a model is meant for this map's proposition set.
pub fn feature_props(map: &GridMap, arena: &Arena, tasks: &[FormulaId]) -> Vec<String> {
    let mut props: Vec<String> = map.props().to_vec();
    for &t in tasks {
        for p in arena.props_of(t).props() {
            props.push(arena.prop_name(p).to_string());
        }
    }
    props.sort();
    props.dedup();
    props
}

/// The precomputed world. Cells are numbered densely over free cells.
#[derive(Clone, Debug)]
pub struct World {
    width: usize,
    height: usize,
    /// Grid position (row * width + col) of each free cell.
    pos: Vec<u32>,
    /// `moves[c][a]`: the free cell reached from `c` by action `a`.
    moves: Vec<[u32; NUM_ACTIONS]>,
    labels: Vec<LabelId>,
    start: u32,
    subtasks: Subtasks,
    shaping: Shaping,
    potential: Vec<f32>,
    roots: Vec<SubtaskId>,
    props: Vec<String>,
    features: Vec<f32>,
    dim: usize,
    /// Where the per-move values start, for [`Features::Planner`].
    move_offset: Option<usize>,
    /// Where the two-goal route values start, when they are on.
    route_offset: Option<usize>,
    /// The cells carrying each feature proposition (for [`Features::Planner`]).
    carriers: Vec<Vec<u32>>,
    /// The window's cells, for [`Features::Sensor`].
    sensor_window: Option<usize>,
}

impl World {
    /// Builds the world of `map` for `tasks` (formulas in `arena`).
    /// `props` fixes the feature layout's proposition order; it must name
    /// every proposition the tasks use (use the same list on every map a
    /// model should run on).
    pub fn new(
        map: &GridMap,
        arena: &mut Arena,
        tasks: &[FormulaId],
        props: &[String],
        cfg: &WorldConfig,
    ) -> Result<World, WorldError> {
        for t in tasks {
            for p in arena.props_of(*t).props() {
                let name = arena.prop_name(p);
                if !props.iter().any(|q| q == name) {
                    return Err(WorldError::MissingProp(name.to_string()));
                }
            }
        }
        let (width, height) = (map.width(), map.height());
        let mut dense = vec![u32::MAX; width * height];
        let mut pos = Vec::new();
        for r in 0..height {
            for c in 0..width {
                if map.cell(r as isize, c as isize) != Cell::Wall {
                    dense[r * width + c] = pos.len() as u32;
                    pos.push((r * width + c) as u32);
                }
            }
        }
        let moves: Vec<[u32; NUM_ACTIONS]> = pos
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let (r, c) = ((p as usize / width) as isize, (p as usize % width) as isize);
                MOVES.map(|(dr, dc)| match map.cell(r + dr, c + dc) {
                    Cell::Wall => i as u32,
                    Cell::Free(_) => dense[(r + dr) as usize * width + (c + dc) as usize],
                })
            })
            .collect();
        // The alphabet is the labels the map's cells carry.
        let mut cell_labels = Vec::with_capacity(pos.len());
        for &p in &pos {
            let (r, c) = (p as usize / width, p as usize % width);
            cell_labels.push(match map.cell(r as isize, c as isize) {
                Cell::Free(Some(k)) => Label::single(arena.intern_prop(&map.props()[k as usize])?),
                _ => Label::EMPTY,
            });
        }
        let alphabet = Alphabet::from_labels(cell_labels.iter().copied())?;
        let labels = cell_labels
            .iter()
            .map(|&l| alphabet.id_of(l).expect("built from these labels"))
            .collect();
        let subtasks = Subtasks::build(arena, tasks, &alphabet, cfg.max_formulas)?;
        let shaping = Shaping::new(&subtasks, cfg.gamma).with_potentials(cfg.shaping);
        let potential = (0..subtasks.num_classes() as u32)
            .map(|s| shaping.potential(SubtaskId(s)) as f32)
            .collect();
        let (sr, sc) = map.start();
        let start = dense[sr * width + sc];
        let roots = subtasks.roots().to_vec();
        let mut world = World {
            width,
            height,
            pos,
            moves,
            labels,
            start,
            subtasks,
            shaping,
            potential,
            roots,
            props: props.to_vec(),
            features: Vec::new(),
            dim: 0,
            move_offset: None,
            route_offset: None,
            carriers: Vec::new(),
            sensor_window: None,
        };
        world.compute_features(map, cfg);
        Ok(world)
    }

    fn compute_features(&mut self, map: &GridMap, cfg: &WorldConfig) {
        match cfg.features {
            Features::Planner => self.planner_features(map, cfg),
            Features::Sensor => self.sensor_features(map, cfg),
            Features::Lpopl => self.lpopl_features(map),
        }
    }

    /// Fewest moves from every free cell to the nearest cell satisfying
    /// `target` (`u32::MAX` where none is reachable).
    pub fn distances(&self, target: impl Fn(u32) -> bool) -> Vec<u32> {
        let n = self.pos.len();
        let mut d = vec![u32::MAX; n];
        let mut queue = VecDeque::new();
        for c in 0..n as u32 {
            if target(c) {
                d[c as usize] = 0;
                queue.push_back(c);
            }
        }
        // Moves are symmetric on a grid, so searching outwards from the
        // targets gives the distance towards them.
        while let Some(c) = queue.pop_front() {
            for &next in &self.moves[c as usize] {
                if d[next as usize] == u32::MAX {
                    d[next as usize] = d[c as usize] + 1;
                    queue.push_back(next);
                }
            }
        }
        d
    }

    /// Fewest moves from every free cell through one of `via` and on for
    /// that cell's `then` distance: min over v of `d(c, v) + then[v]`
    /// (`u32::MAX` where no route exists).
    pub fn route_distances(&self, via: &[u32], then: &[u32]) -> Vec<u32> {
        let mut d = vec![u32::MAX; self.pos.len()];
        let mut heap = BinaryHeap::new();
        for &v in via {
            if then[v as usize] < d[v as usize] {
                d[v as usize] = then[v as usize];
                heap.push(Reverse((then[v as usize], v)));
            }
        }
        // Dijkstra with unit moves, symmetric as in `distances`.
        while let Some(Reverse((dc, c))) = heap.pop() {
            if dc > d[c as usize] {
                continue;
            }
            for &next in &self.moves[c as usize] {
                if dc + 1 < d[next as usize] {
                    d[next as usize] = dc + 1;
                    heap.push(Reverse((dc + 1, next)));
                }
            }
        }
        d
    }

    /// For each cell and action, `γ^t'` where `t'` is the shortest route
    /// from the cell the action leads to through some cell carrying
    /// proposition `chain[0]`, then one carrying `chain[1]`, then the
    /// nearest carrying `chain[2]` (0 where there is no such route):
    /// cell-major, `num_cells() × NUM_ACTIONS`. All zeros for features
    /// other than [`Features::Planner`].
    pub fn chain_values(&self, chain: [usize; 3], gamma: f32) -> Vec<f32> {
        let n = self.pos.len();
        let mut out = vec![0.0; n * NUM_ACTIONS];
        let Some(cells) = chain
            .iter()
            .map(|&k| self.carriers.get(k))
            .collect::<Option<Vec<_>>>()
        else {
            return out;
        };
        let last = self.distances(|c| cells[2].binary_search(&c).is_ok());
        let on = self.route_distances(cells[0], &self.route_distances(cells[1], &last));
        for c in 0..n {
            write_moves(
                &self.moves[c],
                &on,
                gamma,
                &mut out[c * NUM_ACTIONS..(c + 1) * NUM_ACTIONS],
            );
        }
        out
    }

    fn rc(&self, c: u32) -> (isize, isize) {
        let p = self.pos[c as usize] as usize;
        ((p / self.width) as isize, (p % self.width) as isize)
    }

    /// (row, column) of a free cell.
    pub fn row_col(&self, c: u32) -> (usize, usize) {
        let (r, c) = self.rc(c);
        (r as usize, c as usize)
    }

    /// The map's width and height.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// How many free cells there are.
    pub fn num_cells(&self) -> usize {
        self.pos.len()
    }

    /// The start cell `A`.
    pub fn start(&self) -> u32 {
        self.start
    }

    /// The free cell reached from `c` by action `a` (walls: stay put).
    #[inline]
    pub fn next_cell(&self, c: u32, a: usize) -> u32 {
        self.moves[c as usize][a]
    }

    /// The label of a free cell.
    #[inline]
    pub fn label(&self, c: u32) -> LabelId {
        self.labels[c as usize]
    }

    /// The sub-task table over the map's labels.
    pub fn subtasks(&self) -> &Subtasks {
        &self.subtasks
    }

    /// Alg. 1's values and eq. 2's shaping.
    pub fn shaping(&self) -> &Shaping {
        &self.shaping
    }

    /// Ω per sub-task class, as `f32`.
    #[inline]
    pub fn potential(&self, s: SubtaskId) -> f32 {
        self.potential[s.index()]
    }

    /// The class of each task, before the start cell's label.
    pub fn roots(&self) -> &[SubtaskId] {
        &self.roots
    }

    /// The sub-task an episode of task `task` starts in at cell `c`: the
    /// task progressed with the start cell's label first, as LPOPL does.
    #[inline]
    pub fn initial_subtask(&self, task: usize, c: u32) -> SubtaskId {
        self.subtasks
            .step(self.roots[task], self.labels[c as usize])
    }

    /// The feature layout's propositions.
    pub fn props(&self) -> &[String] {
        &self.props
    }

    /// A [`Features::Sensor`] observation's layout: the cells of its
    /// window and the numbers of one proposition's compass. `None` for
    /// other features.
    pub fn sensor_layout(&self) -> Option<(usize, usize)> {
        self.sensor_window.map(|w| (w, COMPASS_BLOCK))
    }

    /// Where [`Features::Planner`] observations hold, per proposition, the
    /// value `γ^d` of the cell each action leads to: `(offset, stride)`,
    /// proposition p's action a at `offset + p · stride + 1 + a`. `None`
    /// for other features.
    pub fn move_values(&self) -> Option<(usize, usize)> {
        self.move_offset.map(|o| (o, PROP_BLOCK))
    }

    /// Where [`Features::Planner`] observations hold the two-goal route
    /// values, when [`WorldConfig::routes`] is on: pair (p, q)'s action a at
    /// `offset + (p · props + q) · NUM_ACTIONS + a`.
    pub fn route_values(&self) -> Option<usize> {
        self.route_offset
    }

    /// The observation length.
    pub fn obs_dim(&self) -> usize {
        self.dim
    }

    /// Every cell's observation features, [`World::obs_dim`] a cell.
    pub fn feature_table(&self) -> &[f32] {
        &self.features
    }

    /// The observation features of a free cell.
    #[inline]
    pub fn obs(&self, c: u32) -> &[f32] {
        let c = c as usize;
        &self.features[c * self.dim..(c + 1) * self.dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(text: &str, tasks: &[&str], cfg: &WorldConfig) -> (Arena, World) {
        let map = GridMap::parse("m.map", text).unwrap();
        let mut arena = Arena::new();
        let fs: Vec<_> = tasks
            .iter()
            .map(|t| ltl::parse(&mut arena, t).unwrap())
            .collect();
        let props = map.props().to_vec();
        let w = World::new(&map, &mut arena, &fs, &props, cfg).unwrap();
        (arena, w)
    }

    fn planner() -> WorldConfig {
        WorldConfig {
            features: Features::Planner,
            ..Default::default()
        }
    }

    #[test]
    fn sensor_features_are_the_window_and_a_compass() {
        // A 3×4 map: a wall right of A, b two columns right and one down,
        // c nowhere near but on the map.
        let text = "A X .\n. . b\n. . .\n. . c\n".replace(' ', "");
        let (_, w) = world(
            &text,
            &["F b", "F c"],
            &WorldConfig {
                window: 1,
                ..Default::default()
            },
        );
        assert_eq!(w.props(), ["b", "c"]);
        // 9 wall flags, 9 per proposition, 3 compass numbers each.
        assert_eq!(w.obs_dim(), 9 * 3 + 3 * 2);
        let f = w.obs(w.start());
        // The window around (0, 0), row-major: the row above and the left
        // column are outside (wall); X is right of A.
        assert_eq!(&f[..9], &[1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(&f[9..18], &[0.0; 9], "no b in view from A");
        let below = w.next_cell(w.start(), 2);
        let g = w.obs(below);
        // From (1, 0), b at (1, 2) is outside a radius-1 window; one step
        // right it is in view, to the right of the agent.
        let right = w.next_cell(below, 1);
        let h = w.obs(right);
        assert_eq!(&h[9..18], &[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        // The compasses: b is 2 right and 1 down of A; c 2 right and 3 down.
        let r = COMPASS_RANGE;
        assert_eq!(&f[27..30], &[2.0 / r, 1.0 / r, 1.0]);
        assert_eq!(&f[30..33], &[2.0 / r, 3.0 / r, 1.0]);
        assert_eq!(&g[27..30], &[2.0 / r, 0.0, 1.0]);
        // Standing on b: it is in the window's centre, the compass at 0.
        let on_b = w.next_cell(right, 1);
        let k = w.obs(on_b);
        assert_eq!(k[9 + 4], 1.0);
        assert_eq!(&k[27..30], &[0.0, 0.0, 1.0]);
    }

    #[test]
    fn sensor_features_mean_the_same_on_maps_of_other_sizes() {
        let small = "Ab\n";
        let large = "A.........\n..........\n.........b\n..........\n..........\n..........\n..........\n..........\n..........\n.........c\n";
        let cfg = WorldConfig::default();
        let props = ["b".to_string(), "c".to_string()];
        let dim = |text: &str| {
            let map = GridMap::parse("m.map", text).unwrap();
            let mut arena = Arena::new();
            let f = ltl::parse(&mut arena, "F b").unwrap();
            let w = World::new(&map, &mut arena, &[f], &props, &cfg).unwrap();
            (w.obs_dim(), w.obs(w.start()).to_vec())
        };
        let (d_small, f_small) = dim(small);
        let (d_large, f_large) = dim(large);
        assert_eq!(d_small, d_large);
        let compass = 25 * 3;
        // c is not on the small map: its compass is all zeros there.
        assert_eq!(&f_small[compass + 3..], &[0.0, 0.0, 0.0]);
        // Far goals saturate at the compass range: c is 9 right, 9 down.
        assert_eq!(&f_large[compass + 3..], &[9.0 / 16.0, 9.0 / 16.0, 1.0]);
        // A goal farther than the range reads as ±1.
        let far = format!("A{}b\n", ".".repeat(30));
        let (_, f_far) = dim(&far);
        assert_eq!(f_far[compass], 1.0);
    }

    #[test]
    fn the_sensor_sees_nothing_beyond_its_window() {
        // Two maps that differ only outside A's window of radius 2 (a
        // wall column at x = 4 or none) give A the same observation, though
        // the way to b differs.
        let open = "A......b\n........\n";
        let walled = "A...X..b\n........\n";
        let cfg = WorldConfig::default();
        let (_, a) = world(open, &["F b"], &cfg);
        let (_, b) = world(walled, &["F b"], &cfg);
        assert_eq!(a.obs(a.start()), b.obs(b.start()));
        // The planner's features do tell them apart.
        let (_, a) = world(open, &["F b"], &planner());
        let (_, b) = world(walled, &["F b"], &planner());
        assert_ne!(a.obs(a.start()), b.obs(b.start()));
    }

    #[test]
    fn walls_stop_moves_and_labels_follow_cells() {
        let (_, w) = world("XXXXX\nXA.bX\nXXXXX\n", &["F b"], &WorldConfig::default());
        let s = w.start();
        assert_eq!(w.next_cell(s, 0), s, "up into a wall stays put");
        assert_eq!(w.next_cell(s, 3), s, "left into a wall stays put");
        let right = w.next_cell(s, 1);
        assert_eq!(w.row_col(right), (1, 2));
        let b = w.next_cell(right, 1);
        assert_ne!(w.label(b), w.label(s));
        assert_eq!(
            w.subtasks().step(w.initial_subtask(0, s), w.label(b)),
            SubtaskId::TRUE
        );
    }

    #[test]
    fn planner_features_give_distance_here_and_after_each_move() {
        // b is two moves right of A.
        let (_, w) = world(
            "A.b\n...\n",
            &["F b"],
            &WorldConfig {
                features: Features::Planner,
                window: 1,
                ..Default::default()
            },
        );
        // Window, b's block, and the route b → b.
        assert_eq!(w.obs_dim(), 8 + 5 + 4);
        let f = w.obs(w.start());
        // Window (radius 1) around (0,0): the row above and the left column are outside.
        assert_eq!(&f[..8], &[1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
        assert!((f[8] - 0.81).abs() < 1e-6, "γ^2 with the default γ = 0.9");
        // Up and left bump into the edge and stay two moves away; right
        // leads one move away, down three.
        let g = |d: i32| 0.9f32.powi(d);
        for (got, want) in f[9..13].iter().zip([g(2), g(1), g(3), g(2)]) {
            assert!((got - want).abs() < 1e-6, "{:?}", &f[9..13]);
        }
    }

    #[test]
    fn route_values_take_the_farther_first_goal_when_it_lies_on_the_way() {
        // a..A: the nearer a is on the left, but the way to c is right.
        let (_, w) = world("a.A..a.c\n", &["F(a & F c)"], &planner());
        let props = w.props();
        let (ka, kc) = (
            props.iter().position(|p| p == "a").unwrap(),
            props.iter().position(|p| p == "c").unwrap(),
        );
        let (offset, stride) = w.move_values().unwrap();
        let routes = w.route_values().unwrap();
        assert_eq!(routes, offset + stride * props.len());
        let f = w.obs(w.start());
        let g = |d: i32| 0.9f32.powi(d);
        let close =
            |got: &[f32], want: [f32; 4]| got.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-6);
        // Nearest a after each move: up and down stay put (2), right
        // leaves the right a 2 away, left leaves the left one 1 away.
        let m_a = &f[offset + ka * stride + 1..][..4];
        assert!(close(m_a, [g(2), g(2), g(2), g(1)]), "{m_a:?}");
        // Through an a on to c: right leads 2 + 2 = 4, left 1 + 7 or 4 + 2 = 6,
        // staying put 3 + 2 = 5.
        let r_ac = &f[routes + (ka * props.len() + kc) * 4..][..4];
        assert!(close(r_ac, [g(5), g(4), g(5), g(6)]), "{r_ac:?}");
        // Through c on to the nearest a from c (the right one, 2 away).
        let r_ca = &f[routes + (kc * props.len() + ka) * 4..][..4];
        assert!(close(r_ca, [g(7), g(6), g(7), g(8)]), "{r_ca:?}");
    }

    #[test]
    fn chain_values_take_the_first_goal_the_third_one_favours() {
        // b a A . a . b c: through the nearer a the nearest b is on the
        // left, but the way on to c is right.
        let (_, w) = world("baA.a.bc\n", &["F(a & F(b & F c))"], &planner());
        let k = |name: &str| w.props().iter().position(|p| p == name).unwrap();
        let g = |d: i32| 0.9f32.powi(d);
        let close =
            |got: &[f32], want: [f32; 4]| got.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-6);
        let start = w.start() as usize;
        // Up and down stay put: a, b, c at 2 + 2 + 1; right 1 + 2 + 1;
        // left 0 + 5 + 1 (or 3 + 2 + 1).
        let chain = w.chain_values([k("a"), k("b"), k("c")], 0.9);
        assert_eq!(chain.len(), w.num_cells() * NUM_ACTIONS);
        let here = &chain[start * NUM_ACTIONS..][..NUM_ACTIONS];
        assert!(close(here, [g(5), g(4), g(5), g(6)]), "{here:?}");
        // The two-goal route a → b favours left (1 move) over right (3).
        let (offset, stride) = w.move_values().unwrap();
        let routes = w.route_values().unwrap();
        assert_eq!(routes, offset + stride * w.props().len());
        let r_ab = &w.obs(w.start())[routes + (k("a") * w.props().len() + k("b")) * 4..][..4];
        assert!(close(r_ab, [g(2), g(3), g(2), g(1)]), "{r_ab:?}");
        // No route through a proposition outside the layout.
        let missing = w.props().len();
        assert!(
            w.chain_values([k("a"), k("b"), missing], 0.9)
                .iter()
                .all(|&v| v == 0.0)
        );
    }

    #[test]
    fn lpopl_features_are_manhattan_distances_to_each_object() {
        let cfg = WorldConfig {
            features: Features::Lpopl,
            ..Default::default()
        };
        let (_, w) = world("A.b\nX.a\n", &["F b"], &cfg);
        assert_eq!(w.obs_dim(), 2);
        assert_eq!(w.obs(w.start()), &[2.0, 3.0]);
    }

    #[test]
    fn the_feature_layout_must_cover_the_tasks() {
        let map = GridMap::parse("m.map", "Ab\n").unwrap();
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(b & F z)").unwrap();
        let err = World::new(
            &map,
            &mut arena,
            &[f],
            &["b".into()],
            &WorldConfig::default(),
        )
        .unwrap_err();
        assert_eq!(err, WorldError::MissingProp("z".into()));
    }
}
