//! The unseen-homes study (`mqmt homes`): the value-iteration network
//! ([`learner::planning`]) trained by Q-learning on generated homes only,
//! then tested, greedy from `A`, where it never trained:
//! - 200 held-out generated homes (seeds from [`TEST_SEEDS`]), the
//!   training tasks;
//! - home-21 and home-25, the training tasks;
//! - home-25, the unseen tasks, zero-shot and after the paper's learning
//!   period of 100 steps on it.
//!
//! Each (layout pool, seed) is a cell written to
//! `OUT/cells/<pool>/seed-<s>/cell.json`, its trained network beside it
//! (`network.safetensors`, [`net::vin::to_bytes`]); a cell whose settings
//! match is read back, not trained again. Every cell carries the untrained
//! network's scores, the floor.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use learner::planning::{self, Home, Layouts, PlanConfig, Start};
use ltl::{Arena, TaskSet};
use serde::{Deserialize, Serialize};

use crate::home;

/// The first seed of the held-out test homes: results are reported on
/// these, and nothing is chosen on them.
pub const TEST_SEEDS: u64 = 1_000_000;
/// The first seed of the validation homes: where settings are chosen
/// (`--held-out validation`). Training seeds stay below [`TEST_SEEDS`].
pub const VALIDATION_SEEDS: u64 = 2_000_000;

/// Which held-out homes a study tests on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum HeldOut {
    /// The test homes, seeds from [`TEST_SEEDS`]: what is reported.
    Test,
    /// The validation homes, seeds from [`VALIDATION_SEEDS`]: what
    /// settings are chosen on.
    Validation,
}

impl HeldOut {
    /// The first seed.
    pub fn first(self) -> u64 {
        match self {
            HeldOut::Test => TEST_SEEDS,
            HeldOut::Validation => VALIDATION_SEEDS,
        }
    }
}
/// The cap on a greedy test's moves.
pub const TEST_STEPS: usize = 400;

/// Which of the paper's suites.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Suite {
    /// Ordered tasks (Case 1).
    Sequential,
    /// Tasks with unnecessary orderings removed (Case 2).
    Interleaving,
}

impl Suite {
    fn texts(self) -> (&'static str, &'static str) {
        match self {
            Suite::Sequential => (home::SEQUENTIAL_TRAIN, home::SEQUENTIAL_UNSEEN),
            Suite::Interleaving => (home::INTERLEAVING_TRAIN, home::INTERLEAVING_UNSEEN),
        }
    }
}

/// The study's settings.
#[derive(Clone, Debug)]
pub struct HomesConfig {
    /// The suite.
    pub suite: Suite,
    /// The training run of each cell (its `layouts` and `seed` are set per
    /// cell).
    pub plan: PlanConfig,
    /// The layout pools, one curve point each.
    pub pools: Vec<Layouts>,
    /// The seeds.
    pub seeds: Vec<u64>,
    /// Held-out generated homes.
    pub test_homes: u64,
    /// Which ones.
    pub held_out: HeldOut,
    /// Environment steps of the learning period on home-25.
    pub adapt_steps: u64,
    /// Where cells and the report go.
    pub out: PathBuf,
}

/// Mean normalised rewards of one network.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    /// Held-out generated homes, training tasks.
    pub held_out: f64,
    /// home-21, training tasks.
    pub home21: f64,
    /// home-25, training tasks.
    pub home25: f64,
    /// home-25, unseen tasks, zero-shot.
    pub home25_unseen: f64,
}

/// One cell: a pool and a seed, trained and tested.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Cell {
    /// What produced it (read back only when it matches).
    pub settings: String,
    /// The layout pool.
    pub layouts: Layouts,
    /// The seed.
    pub seed: u64,
    /// The untrained network's scores (the floor).
    pub untrained: Scores,
    /// The trained network's.
    pub trained: Scores,
    /// home-25's unseen tasks after the learning period.
    pub home25_unseen_adapted: f64,
    /// Updates made.
    pub updates: u64,
    /// Wall-clock seconds of training.
    pub seconds: f64,
    /// The training's reports.
    pub progress: Vec<planning::Progress>,
}

/// The homes a study tests on.
struct Tests {
    held_out: Vec<Home>,
    home21: Home,
    home25: Home,
    home25_unseen: Home,
    /// home-25's map, for the learning period.
    map25: world::GridMap,
    unseen: (Arena, TaskSet),
}

fn tasks(file: &str, text: &str) -> Result<(Arena, TaskSet)> {
    let mut arena = Arena::new();
    let set = TaskSet::parse(&mut arena, file, text)
        .map_err(|e| anyhow::anyhow!("{file}: {:?}", e.errors))?;
    Ok((arena, set))
}

fn mean(tests: &[Vec<planning::Test>], gamma: f64) -> f64 {
    let all: Vec<f64> = tests
        .iter()
        .flatten()
        .map(|t| t.normalized(gamma))
        .collect();
    all.iter().sum::<f64>() / all.len().max(1) as f64
}

fn scores(params: &[f32], t: &Tests, gamma: f64) -> Scores {
    let on = |h: &Home| vec![planning::test(params, h, TEST_STEPS)];
    let held: Vec<Vec<planning::Test>> = t
        .held_out
        .iter()
        .map(|h| planning::test(params, h, TEST_STEPS))
        .collect();
    Scores {
        held_out: mean(&held, gamma),
        home21: mean(&on(&t.home21), gamma),
        home25: mean(&on(&t.home25), gamma),
        home25_unseen: mean(&on(&t.home25_unseen), gamma),
    }
}

/// The settings a cell records, to tell whether a stored one matches.
fn settings_of(cfg: &HomesConfig, layouts: Layouts, seed: u64) -> String {
    let p = &cfg.plan;
    format!(
        "suite {:?}; layouts {layouts:?}; seed {seed}; steps {}; envs {}; eps {:?}; lr {}; batch {}; homes/update {}; steps/update {}; target {}; replan {}; replay {}; warmup {}; test homes {}; adapt {}",
        cfg.suite,
        p.steps,
        p.envs,
        p.epsilon,
        p.lr,
        p.batch,
        p.homes_per_update,
        p.steps_per_update,
        p.target_every,
        p.replan_every,
        p.replay,
        p.warmup,
        cfg.test_homes,
        cfg.adapt_steps
    ) + match cfg.held_out {
        HeldOut::Test => "",
        HeldOut::Validation => "; validation homes",
    }
}

/// A pool's folder name.
pub fn pool_name(l: Layouts) -> String {
    match l {
        Layouts::Pool(n) => format!("pool-{n}"),
        Layouts::Fresh => "fresh".into(),
    }
}

fn cell_path(out: &Path, l: Layouts, seed: u64) -> PathBuf {
    out.join("cells")
        .join(pool_name(l))
        .join(format!("seed-{seed}"))
        .join("cell.json")
}

/// Trains and tests one cell: its record, and the trained network's
/// parameters.
fn run_cell(
    cfg: &HomesConfig,
    t: &Tests,
    train: &(Arena, TaskSet),
    l: Layouts,
    seed: u64,
) -> Result<(Cell, Vec<f32>)> {
    let gamma = cfg.plan.gamma;
    let plan = PlanConfig {
        layouts: l,
        seed,
        ..cfg.plan.clone()
    };
    let untrained = scores(&net::vin::init(), t, gamma);
    let trained = planning::train(
        &train.0,
        &train.1,
        &plan,
        Start {
            map: None,
            params: None,
        },
        8_000,
        |p, _| {
            tracing::info!(
                "{} seed {seed}: step {} of {}, {} updates, loss {:.5}, {:.1} upd/s",
                pool_name(l),
                p.step,
                plan.steps,
                p.updates,
                p.loss,
                p.updates_per_sec
            );
        },
    )?;
    let after = scores(&trained.params, t, gamma);
    // The learning period: the paper's 100 steps on home-25's unseen
    // tasks, from the trained network.
    let adapt = PlanConfig {
        steps: cfg.adapt_steps,
        envs: 1,
        warmup: 0,
        epsilon: (0.1, 0.1, 1),
        ..plan.clone()
    };
    let adapted = planning::train(
        &t.unseen.0,
        &t.unseen.1,
        &adapt,
        Start {
            map: Some(&t.map25),
            params: Some(&trained.params),
        },
        cfg.adapt_steps.max(1),
        |_, _| {},
    )?;
    let home25_unseen_adapted = mean(
        &[planning::test(
            &adapted.params,
            &t.home25_unseen,
            TEST_STEPS,
        )],
        gamma,
    );
    let cell = Cell {
        settings: settings_of(cfg, l, seed),
        layouts: l,
        seed,
        untrained,
        trained: after,
        home25_unseen_adapted,
        updates: trained.progress.last().map_or(0, |p| p.updates),
        seconds: trained.seconds,
        progress: trained.progress,
    };
    Ok((cell, trained.params))
}

/// Runs (or reads back) every cell and writes the report.
pub fn run(cfg: &HomesConfig) -> Result<Vec<Cell>> {
    let (train_file, unseen_file) = cfg.suite.texts();
    let train = tasks("training tasks", train_file)?;
    let unseen = tasks("unseen tasks", unseen_file)?;
    let map21 = world::GridMap::parse("home-21.map", home::HOME_21)?;
    let map25 = world::GridMap::parse("home-25.map", home::HOME_25)?;
    // A fresh home each episode takes the next seed, at most one a step:
    // training never reaches a held-out seed.
    anyhow::ensure!(
        cfg.plan.first_seed + cfg.plan.steps <= TEST_SEEDS,
        "training seeds would reach the held-out homes' ({TEST_SEEDS} on)"
    );
    let first = cfg.held_out.first();
    let held_out = (first..first + cfg.test_homes)
        .map(|s| Home::generated(s, &train.0, &train.1))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let t = Tests {
        held_out,
        home21: Home::new(&map21, &train.0, &train.1)?,
        home25: Home::new(&map25, &train.0, &train.1)?,
        home25_unseen: Home::new(&map25, &unseen.0, &unseen.1)?,
        map25,
        unseen,
    };
    let mut cells = Vec::new();
    for &l in &cfg.pools {
        for &seed in &cfg.seeds {
            let path = cell_path(&cfg.out, l, seed);
            let want = settings_of(cfg, l, seed);
            if let Ok(text) = std::fs::read_to_string(&path)
                && let Ok(cell) = serde_json::from_str::<Cell>(&text)
                && cell.settings == want
            {
                tracing::info!("{}: read back", path.display());
                cells.push(cell);
                continue;
            }
            let (cell, params) = run_cell(cfg, &t, &train, l, seed)?;
            let folder = path.parent().expect("a cell's folder");
            std::fs::create_dir_all(folder)?;
            // The trained network first: a cell.json always has its network.
            let meta = [("settings".to_string(), cell.settings.clone())].into();
            let network = folder.join("network.safetensors");
            std::fs::write(&network, net::vin::to_bytes(&params, meta)?)
                .with_context(|| format!("writing {}", network.display()))?;
            std::fs::write(&path, serde_json::to_string_pretty(&cell)?)
                .with_context(|| format!("writing {}", path.display()))?;
            cells.push(cell);
        }
    }
    write_report(cfg, &cells)?;
    Ok(cells)
}

fn mean_sd(v: &[f64]) -> String {
    let (m, sd) = crate::experiment::mean_sd(v);
    format!("{m:.3} ± {sd:.3}")
}

/// The study's table, one row per pool, means ± sd over seeds, the
/// untrained floor first.
pub fn table(cells: &[Cell], pools: &[Layouts]) -> String {
    let mut text = String::from(
        "| network | held-out homes | home-21 | home-25 | home-25 unseen, zero-shot | home-25 unseen, after the learning period | updates | training time |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    let col = |cs: &[&Cell], f: &dyn Fn(&Cell) -> f64| {
        mean_sd(&cs.iter().map(|c| f(c)).collect::<Vec<_>>())
    };
    let all: Vec<&Cell> = cells.iter().collect();
    text += &format!(
        "| untrained | {} | {} | {} | {} | | 0 | |\n",
        col(&all, &|c| c.untrained.held_out),
        col(&all, &|c| c.untrained.home21),
        col(&all, &|c| c.untrained.home25),
        col(&all, &|c| c.untrained.home25_unseen),
    );
    for &l in pools {
        let cs: Vec<&Cell> = cells.iter().filter(|c| c.layouts == l).collect();
        if cs.is_empty() {
            continue;
        }
        let secs = cs.iter().map(|c| c.seconds).sum::<f64>() / cs.len() as f64;
        text += &format!(
            "| {} ({} seeds) | {} | {} | {} | {} | {} | {} | {:.0} s |\n",
            pool_name(l),
            cs.len(),
            col(&cs, &|c| c.trained.held_out),
            col(&cs, &|c| c.trained.home21),
            col(&cs, &|c| c.trained.home25),
            col(&cs, &|c| c.trained.home25_unseen),
            col(&cs, &|c| c.home25_unseen_adapted),
            cs[0].updates,
            secs
        );
    }
    text
}

/// The generalisation curve: each test's mean over seeds (± sd as a bar)
/// against the training pool, the untrained floor as a dashed line.
pub fn draw_curve(out: &Path, title: &str, cells: &[Cell], pools: &[Layouts]) -> Result<()> {
    use plotters::prelude::*;
    crate::render::fonts();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing {}: {e}", out.display());
    let root = BitMapBackend::new(out, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let names: Vec<String> = pools
        .iter()
        .map(|&l| match l {
            Layouts::Pool(n) => n.to_string(),
            Layouts::Fresh => "fresh each episode".into(),
        })
        .collect();
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(16)
        .margin_right(60)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(-0.3f64..pools.len() as f64 - 0.7, 0.0f64..1.05)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("training homes")
        .y_desc("mean normalised reward")
        .x_labels(pools.len())
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    draw_lines(&mut chart, cells, pools, &err)?;
    let floor = cells.iter().map(|c| c.untrained.held_out).sum::<f64>() / cells.len().max(1) as f64;
    chart
        .draw_series(DashedLineSeries::new(
            vec![(-0.3, floor), (pools.len() as f64 - 0.7, floor)],
            6,
            4,
            BLACK.stroke_width(2),
        ))
        .map_err(|e| err(&e))?
        .label("untrained (held-out homes)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// The curve's chart: pools across (by index), a score up.
type CurveChart<'a, 'b> = plotters::prelude::ChartContext<
    'a,
    plotters::prelude::BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// Each test's mean over seeds against the pool, with ± sd bars, nudged
/// apart so that lines at 1.0 stay in sight.
fn draw_lines(
    chart: &mut CurveChart<'_, '_>,
    cells: &[Cell],
    pools: &[Layouts],
    err: &dyn Fn(&dyn std::fmt::Display) -> anyhow::Error,
) -> Result<()> {
    use plotters::prelude::*;
    type Pick = fn(&Cell) -> f64;
    let lines: [(&str, RGBColor, Pick); 4] = [
        ("held-out generated homes", RGBColor(31, 119, 180), |c| {
            c.trained.held_out
        }),
        ("home-21", RGBColor(44, 160, 44), |c| c.trained.home21),
        ("home-25", RGBColor(255, 127, 14), |c| c.trained.home25),
        (
            "home-25, unseen tasks, zero-shot",
            RGBColor(214, 39, 40),
            |c| c.trained.home25_unseen,
        ),
    ];
    for (k, (name, color, pick)) in lines.into_iter().enumerate() {
        let mut points = Vec::new();
        for (i, &l) in pools.iter().enumerate() {
            let v: Vec<f64> = cells.iter().filter(|c| c.layouts == l).map(pick).collect();
            if v.is_empty() {
                continue;
            }
            let (m, sd) = crate::experiment::mean_sd(&v);
            let x = i as f64 + (k as f64 - 1.5) * 0.04;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x, m - sd), (x, m + sd)],
                    color.stroke_width(2),
                )))
                .map_err(|e| err(&e))?;
            points.push((x, m));
        }
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(3)))
            .map_err(|e| err(&e))?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))
            .map_err(|e| err(&e))?;
    }
    Ok(())
}

fn write_report(cfg: &HomesConfig, cells: &[Cell]) -> Result<()> {
    std::fs::create_dir_all(&cfg.out)?;
    draw_curve(
        &cfg.out.join("generalisation.png"),
        &format!(
            "{:?} suite: trained on generated homes, tested where it never trained",
            cfg.suite
        ),
        cells,
        &cfg.pools,
    )?;
    let text = format!(
        "# Unseen homes: the value-iteration network trained on generated homes\n\n\
         Suite: {:?}. Greedy tests from `A`, mean normalised reward (γ^(k − k*)), \
         mean ± sd over seeds. Held-out homes: {} generated homes from seed {} ({:?}).\n\n\
         ![the generalisation curve](generalisation.png)\n\n{}",
        cfg.suite,
        cfg.test_homes,
        cfg.held_out.first(),
        cfg.held_out,
        table(cells, &cfg.pools)
    );
    let path = cfg.out.join("report.md");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
