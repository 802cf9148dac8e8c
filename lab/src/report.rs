//! A run's plot and report.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

use job::{Setup, TrainConfig};
use learner::Metrics;

/// One line of a [`step_chart`], with an optional shaded band (low, high).
pub struct Series {
    /// The legend's name.
    pub name: String,
    /// The colour.
    pub color: RGBColor,
    /// (step, value) points.
    pub points: Vec<(u64, f64)>,
    /// (step, low, high) of a band drawn under the line.
    pub band: Vec<(u64, f64, f64)>,
}

/// A chart of values in [0, 1] against environment steps.
pub fn step_chart(out: &Path, title: &str, y_desc: &str, series: &[Series]) -> Result<()> {
    step_chart_marked(out, title, y_desc, series, None)
}

/// [`step_chart`] with a vertical line at `mark`'s step, named by its text
/// (the adaptation's learning period, say).
pub fn step_chart_marked(
    out: &Path,
    title: &str,
    y_desc: &str,
    series: &[Series],
    mark: Option<(u64, &str)>,
) -> Result<()> {
    crate::render::fonts();
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", out.display());
    let root = BitMapBackend::new(out, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let max_step = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(16)
        // Room for half of the last step label ("100000"), which is
        // centred on the plot's right edge.
        .margin_right(40)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(0u64..max_step, 0.0f64..1.05)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(y_desc)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, s) in series.iter().enumerate() {
        draw_series(&mut chart, s, (i, series.len()), &err)?;
    }
    if let Some(mark) = mark {
        draw_mark(&mut chart, mark, &err)?;
    }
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

/// A step chart's plotting area: steps across, a score in [0, 1.05] up.
type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordu64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// Series `s`, the `i`-th of `n`: its band, its line and legend entry, and
/// a dot when it is one point.
fn draw_series(
    chart: &mut Chart<'_, '_>,
    s: &Series,
    (i, n): (usize, usize),
    err: &dyn Fn(&dyn std::fmt::Display) -> anyhow::Error,
) -> Result<()> {
    let color = s.color;
    // Each line is drawn wider than the ones after it, so that lines
    // that coincide (a run at 1.0 throughout) all stay in sight.
    // From 2 to 8 pixels, however many lines there are.
    let width = 2 + (6 * (n - 1 - i) / n.max(2).saturating_sub(1)) as u32;
    if !s.band.is_empty() {
        let outline: Vec<(u64, f64)> = s
            .band
            .iter()
            .map(|&(x, _, hi)| (x, hi))
            .chain(s.band.iter().rev().map(|&(x, lo, _)| (x, lo)))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                outline,
                color.mix(0.2).filled(),
            )))
            .map_err(|e| err(&e))?;
    }
    chart
        .draw_series(LineSeries::new(s.points.clone(), color.stroke_width(width)))
        .map_err(|e| err(&e))?
        .label(s.name.clone())
        .legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(width))
        });
    if let [point] = s.points[..] {
        // One test (a run shorter than the test interval): no line to
        // draw, so a dot.
        chart
            .draw_series(std::iter::once(Circle::new(
                point,
                width + 2,
                color.filled(),
            )))
            .map_err(|e| err(&e))?;
    }
    Ok(())
}

/// A vertical line at `step`, captioned `text`.
fn draw_mark(
    chart: &mut Chart<'_, '_>,
    (step, text): (u64, &str),
    err: &dyn Fn(&dyn std::fmt::Display) -> anyhow::Error,
) -> Result<()> {
    let grey = RGBColor(90, 90, 90);
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(step, 0.0), (step, 1.05)],
            grey.stroke_width(1),
        )))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(std::iter::once(Text::new(
            text.to_string(),
            (step, 1.03),
            ("sans-serif", 13).into_font().color(&grey),
        )))
        .map_err(|e| err(&e))?;
    Ok(())
}

/// Plots the greedy tests' mean normalised reward and success rate against
/// environment steps.
fn learning_curve(rows: &[Metrics], out: &Path, title: &str) -> Result<()> {
    let line = |name: &str, color, f: &dyn Fn(&Metrics) -> f64| Series {
        name: name.to_string(),
        color,
        points: rows.iter().map(|m| (m.step, f(m))).collect(),
        band: Vec::new(),
    };
    step_chart(
        out,
        title,
        "greedy test",
        &[
            line("mean normalised reward", RGBColor(200, 40, 40), &|m| {
                m.mean_normalized()
            }),
            line("success rate", RGBColor(40, 90, 200), &|m| m.success_rate()),
        ],
    )
}

/// The most characters a chart's title holds at its font on a 900-pixel
/// chart.
const TITLE_CHARS: usize = 72;

/// A run chart's title: `source`'s paths ("MAP with TASKS") named by their
/// file names, and cut short with an ellipsis if it still would not fit.
pub fn chart_title(what: &str, source: &str) -> String {
    let name = |part: &str| {
        Path::new(part.trim()).file_name().map_or_else(
            || part.trim().to_string(),
            |n| n.to_string_lossy().into_owned(),
        )
    };
    let named: Vec<String> = source.split(" with ").map(name).collect();
    let title = format!("MQMT {what} on {}", named.join(" with "));
    if title.chars().count() <= TITLE_CHARS {
        title
    } else {
        let mut cut: String = title.chars().take(TITLE_CHARS - 1).collect();
        cut.push('…');
        cut
    }
}

/// The first test step at which the mean normalised reward reached `level`.
pub fn first_reaching(rows: &[Metrics], level: f64) -> Option<u64> {
    rows.iter()
        .find(|m| m.mean_normalized() >= level)
        .map(|m| m.step)
}

/// Writes a run's learning curve (`curve`, a PNG) and its report
/// (`report`, beside it, linking the curve): `what` is "training" or
/// "adaptation", `source` the map and tasks.
pub fn write_run(
    curve: &Path,
    report: &Path,
    what: &str,
    source: &str,
    cfg: &TrainConfig,
    setup: &Setup,
    rows: &[Metrics],
) -> Result<()> {
    learning_curve(rows, curve, &chart_title(what, source))?;
    let link = curve.file_name().map_or_else(
        || curve.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    write_report(report, what, source, cfg, setup, rows, &link)
}

/// Writes `report.md`: the run, the final greedy test per task, when the
/// mean first passed 0.9 and 0.95, and a link to its learning curve.
fn write_report(
    path: &Path,
    what: &str,
    source: &str,
    cfg: &TrainConfig,
    setup: &Setup,
    rows: &[Metrics],
    curve: &str,
) -> Result<()> {
    let mut f =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    writeln!(f, "# MQMT {what} run\n")?;
    writeln!(f, "- world: {source}")?;
    writeln!(
        f,
        "- {} tasks, {} sub-tasks; {} environment steps, seed {}, γ = {} (the normalised reward's: {})",
        setup.tasks.len(),
        setup.world.subtasks().count(),
        cfg.steps,
        cfg.seed,
        cfg.learner.gamma,
        cfg.metric_gamma
    )?;
    let show = |s: Option<u64>| s.map_or("never".to_string(), |s| format!("{s} steps"));
    writeln!(
        f,
        "- mean normalised reward first ≥ 0.9: {}",
        show(first_reaching(rows, 0.9))
    )?;
    writeln!(
        f,
        "- mean normalised reward first ≥ 0.95: {}",
        show(first_reaching(rows, 0.95))
    )?;
    if let Some(first) = rows.first().filter(|m| m.step == 0) {
        writeln!(
            f,
            "- at step 0, before any update: mean normalised reward {:.3}, success {:.0}% (the floor)",
            first.mean_normalized(),
            100.0 * first.success_rate()
        )?;
    }
    if let Some(last) = rows.last() {
        writeln!(
            f,
            "- final: mean normalised reward {:.3}, success {:.0}%, {:.0} updates/s\n",
            last.mean_normalized(),
            100.0 * last.success_rate(),
            last.updates_per_sec
        )?;
        writeln!(
            f,
            "| task | formula | success | steps | optimal | normalised |"
        )?;
        writeln!(f, "| --- | --- | --- | --- | --- | --- |")?;
        for r in &last.eval {
            writeln!(
                f,
                "| {} | `{}` | {} | {} | {} | {:.3} |",
                r.name,
                r.formula,
                if r.success { "yes" } else { "no" },
                r.steps.map_or("-".into(), |s| s.to_string()),
                r.optimal_steps.map_or("-".into(), |s| s.to_string()),
                r.normalized
            )?;
        }
    }
    writeln!(f, "\n![learning curve]({curve})")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_title_names_files_and_fits() {
        let t = chart_title(
            "training",
            "/very/long/checkout/path/data/lpopl-craft/map_0.txt with /very/long/checkout/path/data/lpopl-craft/sequence.ltl",
        );
        assert_eq!(t, "MQMT training on map_0.txt with sequence.ltl");
        assert_eq!(
            chart_title("adaptation", "home-25 with home-sequential-unseen"),
            "MQMT adaptation on home-25 with home-sequential-unseen"
        );
        let long = chart_title("training", &format!("{}.map with t.ltl", "m".repeat(200)));
        assert!(
            long.chars().count() <= TITLE_CHARS && long.ends_with('…'),
            "{long}"
        );
    }

    fn series(name: &str, color: RGBColor, points: Vec<(u64, f64)>) -> Series {
        Series {
            name: name.into(),
            color,
            points,
            band: Vec::new(),
        }
    }

    /// Whether the chart at `path` has a pixel of exactly `color` outside
    /// the legend (lower right), which shows every colour anyway.
    fn shows(path: &Path, color: RGBColor) -> bool {
        let img = image::open(path).unwrap().to_rgb8();
        img.enumerate_pixels()
            .any(|(x, y, p)| !(x >= 660 && y >= 380) && p.0 == [color.0, color.1, color.2])
    }

    #[test]
    fn coinciding_lines_and_a_single_test_stay_in_sight() {
        let dir = std::env::temp_dir().join(format!("mqmt-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (red, blue) = (RGBColor(200, 40, 40), RGBColor(40, 90, 200));
        let flat: Vec<(u64, f64)> = (0..=20).map(|i| (i * 1000, 1.0)).collect();
        let both = dir.join("both.png");
        step_chart(
            &both,
            "t",
            "y",
            &[
                series("a", red, flat.clone()),
                series("b", blue, flat.clone()),
            ],
        )
        .unwrap();
        assert!(shows(&both, red) && shows(&both, blue));
        let one = dir.join("one.png");
        step_chart(&one, "t", "y", &[series("a", red, vec![(1000, 0.5)])]).unwrap();
        assert!(shows(&one, red));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
