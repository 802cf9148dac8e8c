//! A study's report: `report.md` with the paper's table, and its figures
//! as CSV and PNG (training and adaptation curves, mean ± sd over seeds).

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use plotters::style::RGBColor;

use super::{Algorithm, Cell, Study};
use crate::report::{Series, step_chart_marked};

/// Mean and (population) standard deviation.
pub(crate) fn mean_sd(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = values.iter().sum::<f64>() / values.len() as f64;
    let v = values.iter().map(|x| (x - m).powi(2)).sum::<f64>() / values.len() as f64;
    (m, v.sqrt())
}

/// "mean ± sd" of `f` over the cells that have it.
fn mean_sd_text(cells: &[&Cell], f: &dyn Fn(&Cell) -> Option<f64>) -> String {
    let v: Vec<f64> = cells.iter().filter_map(|c| f(c)).collect();
    let (m, sd) = mean_sd(&v);
    format!("{m:.3} ± {sd:.3}")
}

/// Writes `<stem>.csv` and `<stem>.png` of the named curves.
fn figure(
    out: &Path,
    stem: &str,
    title: &str,
    curves: &[Named],
    mark: Option<(u64, &str)>,
) -> Result<()> {
    write_curves_csv(&out.join(format!("{stem}.csv")), curves)?;
    chart(&out.join(format!("{stem}.png")), title, curves, mark)
}

/// The paper's learning period on new tasks, in adaptation steps.
const LEARNING_PERIOD: u64 = 100;

/// Ten colours that stay apart (Tableau's ten), one per algorithm.
const COLORS: [RGBColor; 10] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
    RGBColor(188, 189, 34),
    RGBColor(127, 127, 127),
];

/// A curve of (step, mean, sd) per test.
type Band = Vec<(u64, f64, f64)>;
/// A named [`Band`].
type Named = (String, Band);

/// Per algorithm, per test step: mean and sd of `pick` over its cells.
fn curves(cells: &[&Cell], pick: impl Fn(&Cell) -> &Vec<(u64, f64)>) -> Band {
    let Some(first) = cells.first() else {
        return Vec::new();
    };
    (0..pick(first).len())
        .map(|i| {
            let vals: Vec<f64> = cells
                .iter()
                .filter_map(|c| pick(c).get(i).map(|p| p.1))
                .collect();
            let (m, sd) = mean_sd(&vals);
            (pick(first)[i].0, m, sd)
        })
        .collect()
}

fn write_curves_csv(path: &Path, by_alg: &[Named]) -> Result<()> {
    let mut f =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    write!(f, "step")?;
    for (name, _) in by_alg {
        write!(f, ",{name}_mean,{name}_sd")?;
    }
    writeln!(f)?;
    let steps: std::collections::BTreeSet<u64> = by_alg
        .iter()
        .flat_map(|(_, c)| c.iter().map(|p| p.0))
        .collect();
    for s in steps {
        write!(f, "{s}")?;
        for (_, c) in by_alg {
            match c.iter().find(|p| p.0 == s) {
                Some(p) => write!(f, ",{:.4},{:.4}", p.1, p.2)?,
                None => write!(f, ",,")?,
            }
        }
        writeln!(f)?;
    }
    Ok(())
}

fn chart(path: &Path, title: &str, by_alg: &[Named], mark: Option<(u64, &str)>) -> Result<()> {
    let series: Vec<Series> = by_alg
        .iter()
        .enumerate()
        .map(|(i, (name, c))| Series {
            name: name.clone(),
            color: COLORS[i % COLORS.len()],
            points: c.iter().map(|p| (p.0, p.1)).collect(),
            band: c
                .iter()
                .map(|p| (p.0, (p.1 - p.2).max(0.0), (p.1 + p.2).min(1.0)))
                .collect(),
        })
        .collect();
    step_chart_marked(path, title, "mean normalised reward", &series, mark)
}

/// Writes the study's CSVs, plots and `report.md`; returns the report.
pub fn write_study(study: &Study, cells: &[Cell], out: &Path, wall_seconds: f64) -> Result<String> {
    let suite = study.suite;
    let main: Vec<&Cell> = cells
        .iter()
        .filter(|c| c.train_steps == study.train.steps)
        .collect();
    let mut report = header(study, cells, wall_seconds);
    let training: Vec<Named> = study
        .algorithms
        .iter()
        .map(|&a| {
            (
                a.name().to_string(),
                curves(&of(&main, a), |c| &c.train_curve),
            )
        })
        .collect();
    figure(
        out,
        "training",
        &format!("{}: training (mean ± sd over seeds)", suite.name()),
        &training,
        None,
    )?;
    if !suite.adapts() {
        report += &training_table(study, &main);
        report += "\n![training](training.png)\n";
        std::fs::write(out.join("report.md"), &report)?;
        return Ok(report);
    }
    let adaptation: Vec<Named> = study
        .algorithms
        .iter()
        .map(|&a| {
            (
                a.name().to_string(),
                curves(&of(&main, a), |c| &c.adapt_curve),
            )
        })
        .collect();
    figure(
        out,
        "adaptation",
        &format!(
            "{}: adaptation to unseen tasks on {} (Fig. 3a/4a)",
            suite.name(),
            study.adapt_map.name()
        ),
        &adaptation,
        Some((LEARNING_PERIOD, "the 100-step learning period")),
    )?;
    report += &adaptation_table(study, &main);
    report += "\n![adaptation](adaptation.png)\n\n![training](training.png)\n\n";
    report += &steps_per_task(study, &main);
    report += &by_training_length(study, cells, out)?;
    std::fs::write(out.join("report.md"), &report)?;
    Ok(report)
}

/// The cells of `main` that algorithm `alg` ran.
fn of<'a>(main: &[&'a Cell], alg: Algorithm) -> Vec<&'a Cell> {
    main.iter()
        .copied()
        .filter(|c| c.algorithm == alg.name())
        .collect()
}

/// The report's title and what the study ran, in words.
fn header(study: &Study, cells: &[Cell], wall_seconds: f64) -> String {
    let suite = study.suite;
    let mut report = format!("# MQMT experiment: {}\n\n", suite.name());
    report += &format!(
        "{} seeds; {} training steps{}; algorithms run: {}. Cells: {}, {:.1} min of work summed over them; {}.\n\n",
        study.seeds,
        study.train.steps,
        if suite.adapts() {
            format!(
                ", then {} adaptation steps on the unseen tasks ({})",
                study.adapt.steps,
                study.adapt_map.name()
            )
        } else {
            format!(
                " per map (maps {})",
                study
                    .maps
                    .iter()
                    .map(|m| m.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        study
            .algorithms
            .iter()
            .map(|a| a.name())
            .collect::<Vec<_>>()
            .join(", "),
        cells.len(),
        cells
            .iter()
            .map(|c| c.train_seconds + c.adapt_seconds)
            .sum::<f64>()
            / 60.0,
        if study.report_only {
            "this report was written from the finished cells (`--report-only`)".to_string()
        } else {
            format!(
                "this invocation took {:.1} min of wall time on {} worker(s)",
                wall_seconds / 60.0,
                study.workers
            )
        }
    );
    if study.algorithms.contains(&Algorithm::Untrained) {
        report += "`untrained` is MQMT's network as initialised and never updated (one environment step, no update in either phase): what the architecture's prior scores alone. A method scoring no better than it has learnt nothing the report can show.\n\n";
    }
    report
}

/// The mean of `f` over `cs` in minutes, as the tables show it.
fn minutes(cs: &[&Cell], f: impl Fn(&Cell) -> f64) -> f64 {
    mean_sd(&cs.iter().map(|c| f(c) / 60.0).collect::<Vec<_>>()).0
}

/// An LPOPL suite's table: each algorithm's final training score.
fn training_table(study: &Study, main: &[&Cell]) -> String {
    let mut report = String::from(
        "| algorithm | runs | final training score (mean ± sd) | train min/run |\n| --- | --- | --- | --- |\n",
    );
    for &a in &study.algorithms {
        let cs = of(main, a);
        let finals = mean_sd_text(&cs, &|c| c.train_curve.last().map(|p| p.1));
        let t = minutes(&cs, |c| c.train_seconds);
        report += &format!("| {} | {} | {finals} | {t:.1} |\n", a.name(), cs.len());
    }
    report
}

/// A home suite's table: each algorithm's training score, then its
/// adaptation zero-shot, after the learning period, at the end, and its
/// AUC.
fn adaptation_table(study: &Study, main: &[&Cell]) -> String {
    let mut report = String::from(
        "## Adaptation to the unseen tasks (Fig. 3a/4a)\n\nMean normalised discounted reward of the greedy test on the unseen tasks, mean ± sd over seeds. Zero-shot is θ_meta before any new data; 100 steps is the paper's learning period; AUC is the mean over the adaptation curve.\n\n",
    );
    report += "| algorithm | seeds | training score | zero-shot | after 100 steps | final | AUC | train min | adapt min |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    for &a in &study.algorithms {
        let cs = of(main, a);
        let stat = |f: &dyn Fn(&Cell) -> Option<f64>| mean_sd_text(&cs, f);
        report += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.1} |\n",
            a.name(),
            cs.len(),
            stat(&|c| c.train_curve.last().map(|p| p.1)),
            stat(&|c| c.adapt_at(0)),
            stat(&|c| c.adapt_at(LEARNING_PERIOD)),
            stat(&|c| c.adapt_curve.last().map(|p| p.1)),
            stat(&|c| c.adapt_auc()),
            minutes(&cs, |c| c.train_seconds),
            minutes(&cs, |c| c.adapt_seconds),
        );
    }
    report
}

/// Fig. 5: per task, the adaptation steps until the greedy test first
/// finished it (median over seeds), and the final greedy steps.
fn steps_per_task(study: &Study, main: &[&Cell]) -> String {
    let Some(first) = main.iter().find(|c| !c.tasks.is_empty()) else {
        return String::new();
    };
    let mut report = String::from(
        "## Steps per unseen task (Fig. 5)\n\nFor each task: the adaptation step at which the greedy test first finished it (median over seeds; 0 = zero-shot; `never` if no seed did), then the greedy steps of the last test (median) against the optimum.\n\n| task | optimal |",
    );
    for &a in &study.algorithms {
        report += &format!(" {} |", a.name());
    }
    report += "\n| --- | --- |";
    for _ in &study.algorithms {
        report += " --- |";
    }
    report += "\n";
    for (k, task) in first.tasks.iter().enumerate() {
        let opt = first.optimal_steps.get(k).copied().flatten();
        report += &format!("| {task} | {} |", opt.map_or("-".into(), |s| s.to_string()));
        for &a in &study.algorithms {
            let cs = of(main, a);
            let mut firsts: Vec<f64> = cs
                .iter()
                .filter_map(|c| c.first_success().get(k).copied().flatten())
                .map(|s| s as f64)
                .collect();
            let mut steps: Vec<f64> = cs
                .iter()
                .filter_map(|c| c.final_steps.get(k).copied().flatten())
                .map(|s| s as f64)
                .collect();
            let show = |v: &mut Vec<f64>| {
                if v.len() * 2 <= cs.len() {
                    "never".to_string()
                } else {
                    format!("{:.0}", crate::lpopl::percentile(v, 50.0))
                }
            };
            report += &format!(" {} → {} |", show(&mut firsts), show(&mut steps));
        }
        report += "\n";
    }
    report += "\n";
    report
}

/// Fig. 3b/4b, when MQMT trained for several lengths: its adaptation
/// after each, as a table and a figure.
fn by_training_length(study: &Study, cells: &[Cell], out: &Path) -> Result<String> {
    let mut lengths: Vec<u64> = cells
        .iter()
        .filter(|c| c.algorithm == "mqmt")
        .map(|c| c.train_steps)
        .collect();
    lengths.sort_unstable();
    lengths.dedup();
    if lengths.len() <= 1 {
        return Ok(String::new());
    }
    let mut report = String::from(
        "## MQMT adaptation after different training lengths (Fig. 3b/4b)\n\n| training steps | training score | zero-shot | after 100 steps | final | AUC |\n| --- | --- | --- | --- | --- | --- |\n",
    );
    let mut by_len = Vec::new();
    for &l in &lengths {
        let cs: Vec<&Cell> = cells
            .iter()
            .filter(|c| c.algorithm == "mqmt" && c.train_steps == l)
            .collect();
        let stat = |f: &dyn Fn(&Cell) -> Option<f64>| mean_sd_text(&cs, f);
        report += &format!(
            "| {l} | {} | {} | {} | {} | {} |\n",
            stat(&|c| c.train_curve.last().map(|p| p.1)),
            stat(&|c| c.adapt_at(0)),
            stat(&|c| c.adapt_at(LEARNING_PERIOD)),
            stat(&|c| c.adapt_curve.last().map(|p| p.1)),
            stat(&|c| c.adapt_auc()),
        );
        by_len.push((
            format!("{l} training steps"),
            curves(&cs, |c| &c.adapt_curve),
        ));
    }
    chart(
        &out.join("adaptation_by_training.png"),
        &format!(
            "{}: MQMT adaptation by training length (Fig. 3b/4b)",
            study.suite.name()
        ),
        &by_len,
        Some((LEARNING_PERIOD, "the 100-step learning period")),
    )?;
    report += "\n![by training length](adaptation_by_training.png)\n";
    Ok(report)
}
