//! LPOPL's benchmark protocol on its craft maps: train on each map and seed,
//! test greedily every `eval_every` steps, and report the 25th/50th/75th
//! percentiles of the mean normalised reward over the runs on the random
//! maps (0–4) and on the adversarial maps (5–9) separately.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, anyhow};
use ltl::{Arena, TaskSet};
use plotters::style::RGBColor;
use world::GridMap;

use crate::report::{Series, step_chart};
use job::{Setup, TrainConfig, layout};
use learner::train;

/// The ten craft maps, embedded.
pub const MAPS: [&str; 10] = [
    include_str!("../../data/lpopl-craft/maps/map_0.txt"),
    include_str!("../../data/lpopl-craft/maps/map_1.txt"),
    include_str!("../../data/lpopl-craft/maps/map_2.txt"),
    include_str!("../../data/lpopl-craft/maps/map_3.txt"),
    include_str!("../../data/lpopl-craft/maps/map_4.txt"),
    include_str!("../../data/lpopl-craft/maps/map_5.txt"),
    include_str!("../../data/lpopl-craft/maps/map_6.txt"),
    include_str!("../../data/lpopl-craft/maps/map_7.txt"),
    include_str!("../../data/lpopl-craft/maps/map_8.txt"),
    include_str!("../../data/lpopl-craft/maps/map_9.txt"),
];

/// The suite's task file, embedded.
pub fn suite_text(suite: &str) -> Result<&'static str> {
    match suite {
        "sequence" => Ok(include_str!("../../data/lpopl-craft/sequence.ltl")),
        "interleaving" => Ok(include_str!("../../data/lpopl-craft/interleaving.ltl")),
        other => Err(anyhow!(
            "unknown suite '{other}': use sequence or interleaving"
        )),
    }
}

/// One run's curve: (step, mean normalised reward) per greedy test.
pub type Curve = Vec<(u64, f64)>;

/// Where a finished run's curve is kept, so that a rerun skips it.
fn run_path(runs_dir: &Path, suite: &str, map: usize, seed: u64) -> std::path::PathBuf {
    runs_dir.join(format!("{suite}_map{map}_seed{seed}.csv"))
}

/// Writes one run's tests as `step,mean_normalized,loss` (atomically: a
/// file that exists is a finished run). Each row's loss is the mean
/// training loss over the steps before that test (NaN before any update),
/// kept so that a run whose test holds while its loss grows shows it.
fn save_curve(path: &Path, rows: impl IntoIterator<Item = (u64, f64, f64)>) -> Result<()> {
    let mut text = String::from("step,mean_normalized,loss\n");
    for (s, v, l) in rows {
        text += &format!("{s},{v},{l}\n");
    }
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// Reads the curve of a file written by [`save_curve`], or by earlier
/// versions, which wrote `step,mean_normalized` alone.
fn load_curve(path: &Path) -> Result<Curve> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .skip(1)
        .map(|(i, line)| {
            let bad = || {
                anyhow!(
                    "{}:{}: expected `step,value` or `step,value,loss`",
                    path.display(),
                    i + 1
                )
            };
            let mut fields = line.split(',');
            let (Some(s), Some(v)) = (fields.next(), fields.next()) else {
                return Err(bad());
            };
            match (fields.next(), fields.next()) {
                (None, None) => {}
                (Some(l), None) if l.parse::<f64>().is_ok() => {}
                _ => return Err(bad()),
            }
            Ok((s.parse().map_err(|_| bad())?, v.parse().map_err(|_| bad())?))
        })
        .collect()
}

/// Trains every (map, seed) on `suite`, using up to `workers` threads.
/// Each finished run's curve is kept in `runs_dir` (when given), and a run
/// whose curve is already there is read back instead of trained again, so
/// a long protocol survives an interruption. Delete the directory when the
/// settings change.
pub fn run_all(
    suite: &str,
    maps: &[usize],
    seeds: u64,
    cfg: &TrainConfig,
    workers: usize,
    runs_dir: Option<&Path>,
) -> Result<Vec<(usize, u64, Curve)>> {
    let text = suite_text(suite)?;
    let mut done = Vec::new();
    let mut jobs: Vec<(usize, u64)> = Vec::new();
    for &m in maps {
        for s in 0..seeds {
            match runs_dir.map(|d| run_path(d, suite, m, s)) {
                Some(p) if p.exists() => done.push((m, s, load_curve(&p)?)),
                _ => jobs.push((m, s)),
            }
        }
    }
    if let Some(d) = runs_dir {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(done);
    std::thread::scope(|scope| -> Result<()> {
        let handles: Vec<_> = (0..workers.max(1))
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let Some(&(m, seed)) = jobs.get(i) else {
                            return Ok(());
                        };
                        let curve = one_run(suite, text, m, seed, cfg, runs_dir)?;
                        tracing::info!("{suite}: map_{m} seed {seed} done");
                        results
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .push((m, seed, curve));
                    }
                })
            })
            .collect();
        for h in handles {
            h.join()
                .map_err(|_| anyhow!("a benchmark worker panicked"))??;
        }
        Ok(())
    })?;
    let mut out = results.into_inner().unwrap_or_else(|p| p.into_inner());
    out.sort_by_key(|(m, s, _)| (*m, *s));
    Ok(out)
}

/// One run of the protocol: `suite`'s tasks (`text`) on map `m` with
/// `seed`; with a runs folder, its tests go to a TensorBoard run of its
/// own as they are made and its curve is kept.
fn one_run(
    suite: &str,
    text: &str,
    m: usize,
    seed: u64,
    cfg: &TrainConfig,
    runs_dir: Option<&Path>,
) -> Result<Curve> {
    let map = GridMap::parse(&format!("map_{m}.txt"), MAPS[m]).map_err(|e| anyhow!("{e}"))?;
    let mut arena = Arena::new();
    let tasks = TaskSet::parse(&mut arena, suite, text).map_err(|e| anyhow!("{e}"))?;
    let props = layout(&map, &arena, &tasks);
    let run_cfg = TrainConfig {
        seed,
        ..cfg.clone()
    };
    let setup = Setup::new(arena, tasks, map, &props, &run_cfg)?;
    let mut log = match runs_dir {
        Some(d) => {
            let dir = run_path(d, suite, m, seed).with_extension("");
            if dir.exists() {
                std::fs::remove_dir_all(&dir)?;
            }
            Some(learner::RunLog::create(
                "train",
                &dir.join("metrics.csv"),
                &dir,
            )?)
        }
        None => None,
    };
    let trained = train(&setup, &run_cfg, |r| {
        if let Some(log) = log.as_mut() {
            log.keep(r, true);
        }
    })?;
    if let Some(log) = log.as_mut() {
        log.check()?;
    }
    let curve: Curve = trained
        .metrics
        .iter()
        .map(|r| (r.step, r.mean_normalized()))
        .collect();
    if let Some(d) = runs_dir {
        let rows = curve.iter().zip(&trained.metrics);
        let rows = rows.map(|(&(s, v), r)| (s, v, r.loss));
        save_curve(&run_path(d, suite, m, seed), rows)?;
    }
    Ok(curve)
}

/// The q-th percentile (0–100) by linear interpolation.
pub fn percentile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        return f64::NAN;
    }
    let pos = q / 100.0 * (values.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    values[lo] + (values[hi] - values[lo]) * (pos - lo as f64)
}

/// Per test step, the 25/50/75th percentiles over the runs of each group.
pub fn bands(runs: &[(usize, u64, Curve)], group: impl Fn(usize) -> bool) -> Vec<(u64, [f64; 3])> {
    let chosen: Vec<&Curve> = runs
        .iter()
        .filter(|(m, _, _)| group(*m))
        .map(|(_, _, c)| c)
        .collect();
    let Some(first) = chosen.first() else {
        return Vec::new();
    };
    (0..first.len())
        .map(|i| {
            let mut vals: Vec<f64> = chosen
                .iter()
                .filter_map(|c| c.get(i).map(|p| p.1))
                .collect();
            let step = first[i].0;
            (
                step,
                [
                    percentile(&mut vals, 25.0),
                    percentile(&mut vals, 50.0),
                    percentile(&mut vals, 75.0),
                ],
            )
        })
        .collect()
}

/// Writes `curve_<suite>.csv`, `curve_<suite>.png` and appends the summary.
pub fn write(out: &Path, suite: &str, runs: &[(usize, u64, Curve)]) -> Result<String> {
    let random = bands(runs, |m| m < 5);
    let adversarial = bands(runs, |m| m >= 5);
    let csv = out.join(format!("curve_{suite}.csv"));
    let mut f =
        std::fs::File::create(&csv).with_context(|| format!("creating {}", csv.display()))?;
    writeln!(
        f,
        "step,random_p25,random_p50,random_p75,adversarial_p25,adversarial_p50,adversarial_p75"
    )?;
    let steps: Vec<u64> = random
        .iter()
        .chain(&adversarial)
        .map(|(s, _)| *s)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    for s in &steps {
        let cell = |b: &[(u64, [f64; 3])], k: usize| {
            b.iter()
                .find(|(t, _)| t == s)
                .map_or(String::new(), |(_, v)| format!("{:.4}", v[k]))
        };
        writeln!(
            f,
            "{s},{},{},{},{},{},{}",
            cell(&random, 0),
            cell(&random, 1),
            cell(&random, 2),
            cell(&adversarial, 0),
            cell(&adversarial, 1),
            cell(&adversarial, 2)
        )?;
    }
    plot(
        &out.join(format!("curve_{suite}.png")),
        suite,
        &random,
        &adversarial,
    )?;
    let mut summary = String::new();
    for (name, b) in [
        ("random maps 0–4", &random),
        ("adversarial maps 5–9", &adversarial),
    ] {
        if b.is_empty() {
            continue;
        }
        let first = |level: f64| {
            b.iter()
                .find(|(_, v)| v[1] >= level)
                .map_or("never".to_string(), |(s, _)| format!("{s}"))
        };
        let last = b.last().map_or(f64::NAN, |(_, v)| v[1]);
        summary += &format!(
            "| {suite} | {name} | {last:.3} | {} | {} |\n",
            first(0.9),
            first(0.95)
        );
    }
    Ok(summary)
}

fn plot(
    path: &Path,
    suite: &str,
    random: &[(u64, [f64; 3])],
    adversarial: &[(u64, [f64; 3])],
) -> Result<()> {
    let series = |name: &str, color, b: &[(u64, [f64; 3])]| Series {
        name: name.to_string(),
        color,
        points: b.iter().map(|(s, v)| (*s, v[1])).collect(),
        band: b.iter().map(|(s, v)| (*s, v[0], v[2])).collect(),
    };
    let lines: Vec<Series> = [
        series("random maps", RGBColor(200, 40, 40), random),
        series("adversarial maps", RGBColor(40, 90, 200), adversarial),
    ]
    .into_iter()
    .filter(|s| !s.points.is_empty())
    .collect();
    step_chart(
        path,
        &format!("LPOPL craft, {suite} suite: median and 25–75 % over runs"),
        "normalised reward",
        &lines,
    )
}

/// The whole protocol: every suite of `suites` on `maps` × `seeds` with
/// `cfg`, `workers` runs at once, each run kept under `out/runs/`; writes
/// each suite's curves and `out/summary.md`, and returns the summary.
pub fn protocol(
    suites: &[&str],
    maps: &[usize],
    seeds: u64,
    cfg: &TrainConfig,
    workers: usize,
    out: &Path,
) -> Result<String> {
    let mut summary = String::from(
        "# LPOPL craft benchmark\n\nMean normalised discounted reward of the greedy test (normalised by the published optimum's γ^(k*−1)); percentiles over all (map, seed) runs of a group.\n\n",
    );
    summary += &format!(
        "{} maps × {} seeds, {} steps per run.\n\n",
        maps.len(),
        seeds,
        cfg.steps
    );
    summary += "| suite | maps | final median | median first ≥ 0.9 | median first ≥ 0.95 |\n| --- | --- | --- | --- | --- |\n";
    for suite in suites {
        let runs = run_all(suite, maps, seeds, cfg, workers, Some(&out.join("runs")))?;
        summary += &write(out, suite, &runs)?;
    }
    let path = out.join("summary.md");
    std::fs::write(&path, &summary).with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

/// Kept runs are only reused under the settings that made them: the first
/// run writes `runs/settings.toml`, and a rerun with other settings is
/// refused rather than mixed in (`Ok(Err(why))`). The files are compared
/// as settings, so a setting added since (at its default) does not count
/// as a change.
pub fn check_settings(runs: &Path, cfg: &TrainConfig) -> Result<std::result::Result<(), String>> {
    let text = toml::to_string(cfg)?;
    let path = runs.join("settings.toml");
    match std::fs::read_to_string(&path) {
        Ok(old) if toml::from_str::<TrainConfig>(&old).ok().as_ref() == Some(cfg) => Ok(Ok(())),
        Ok(_) => Ok(Err(format!(
            "{}: the kept runs were made with other settings; use another --out or delete {}",
            path.display(),
            runs.display()
        ))),
        Err(_) => std::fs::create_dir_all(runs)
            .and_then(|()| std::fs::write(&path, text))
            .with_context(|| format!("writing {}", path.display()))
            .map(Ok),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate() {
        let mut v = vec![4.0, 1.0, 3.0, 2.0, 5.0];
        assert_eq!(percentile(&mut v, 50.0), 3.0);
        assert_eq!(percentile(&mut v, 25.0), 2.0);
        let mut w = vec![0.0, 1.0];
        assert_eq!(percentile(&mut w, 75.0), 0.75);
    }

    #[test]
    fn curves_round_trip_through_their_files() {
        let dir = std::env::temp_dir().join(format!("mqmt-lpopl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = run_path(&dir, "sequence", 3, 1);
        let curve = vec![(0, 0.125), (1000, 0.9375)];
        save_curve(&path, [(0, 0.125, f64::NAN), (1000, 0.9375, 2.5e-4)]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text,
            "step,mean_normalized,loss\n0,0.125,NaN\n1000,0.9375,0.00025\n"
        );
        assert_eq!(load_curve(&path).unwrap(), curve);
        // Runs kept before the loss was recorded still read.
        std::fs::write(&path, "step,mean_normalized\n0,0.125\n1000,0.9375\n").unwrap();
        assert_eq!(load_curve(&path).unwrap(), curve);
        for bad in ["10;x", "10,0.5,x", "10,0.5,1,2", "10"] {
            std::fs::write(&path, format!("step,mean_normalized\n{bad}\n")).unwrap();
            let err = load_curve(&path).unwrap_err().to_string();
            assert!(err.contains(":2:"), "{bad}: {err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bands_split_random_from_adversarial_maps() {
        let runs = vec![
            (0, 0, vec![(1000, 0.2), (2000, 0.4)]),
            (1, 0, vec![(1000, 0.6), (2000, 0.8)]),
            (7, 0, vec![(1000, 0.0), (2000, 1.0)]),
        ];
        let r = bands(&runs, |m| m < 5);
        assert_eq!(r.len(), 2);
        assert!((r[1].1[1] - 0.6).abs() < 1e-12);
        let a = bands(&runs, |m| m >= 5);
        assert_eq!(a[1].1, [1.0, 1.0, 1.0]);
    }
}
