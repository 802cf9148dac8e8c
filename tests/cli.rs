//! The `mqmt` binary as a user runs it: real processes, real files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

fn mqmt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mqmt"))
        .args(args)
        .output()
        .expect("the mqmt binary runs")
}

fn data(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/lpopl-craft")
        .join(rel)
        .to_string_lossy()
        .into_owned()
}

/// A scratch file unique to one test, in the target folder's own
/// scratch space (each run writes the same names over the last's).
fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

fn json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("valid JSON")
}

#[test]
fn subtasks_counts_the_lpopl_suites_as_lpopl_does() {
    for (suite, want) in [("sequence.ltl", 27), ("interleaving.ltl", 34)] {
        let report = json(&mqmt(&["subtasks", "--tasks", &data(suite), "--json"]));
        assert_eq!(report["count"], want, "{suite}");
        assert_eq!(report["subtasks"].as_array().unwrap().len(), want);
        // On a map, only the labels its cells carry count; same sets.
        let on_map = json(&mqmt(&[
            "subtasks",
            "--tasks",
            &data(suite),
            "--map",
            &data("maps/map_0.txt"),
            "--json",
        ]));
        assert_eq!(on_map["count"], want, "{suite} on map_0");
    }
}

#[test]
fn subtasks_reports_values_by_alg_1() {
    let tasks = scratch("shaping.ltl", b"seq: F(a & F b)\n");
    let report = json(&mqmt(&[
        "subtasks",
        "--tasks",
        tasks.to_str().unwrap(),
        "--json",
        "--gamma",
        "0.9",
    ]));
    let rows = report["subtasks"].as_array().unwrap();
    let value = |f: &str| {
        rows.iter().find(|r| r["formula"] == f).unwrap()["value"]
            .as_f64()
            .unwrap()
    };
    assert!((value("F b") - 1.0).abs() < 1e-12);
    assert!((value("F(a & F b)") - 0.9).abs() < 1e-12);
    assert_eq!(report["tasks"][0]["name"], "seq");
}

#[test]
fn check_accepts_good_files() {
    let out = mqmt(&[
        "check",
        "--tasks",
        &data("interleaving.ltl"),
        "--map",
        &data("maps/map_5.txt"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("ok: 10 tasks"));
}

#[test]
fn bad_task_files_exit_2_with_file_line_and_column() {
    let deep = format!("t: {}a{}\n", "(".repeat(10_000), ")".repeat(10_000));
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "unbalanced.ltl",
            b"ok: F a\nt: F(a & F b\n".to_vec(),
            ":2:13: expected ')'",
        ),
        (
            "token.ltl",
            b"t: F a $ b\n".to_vec(),
            ":1:8: unexpected character '$'",
        ),
        (
            "always.ltl",
            b"t: G a\n".to_vec(),
            ":1:4: 'G' is not co-safe",
        ),
        (
            "neg.ltl",
            b"t: !F a\n".to_vec(),
            ":1:4: negated 'F' is not co-safe",
        ),
        ("deep.ltl", deep.into_bytes(), "nests deeper than"),
        ("empty.ltl", Vec::new(), ":1:1: no tasks"),
        (
            "garbage.ltl",
            vec![0x7f, 0x45, 0x4c, 0x46, 0xff, 0x00, 0x13, 0x9c],
            ":1:5: not UTF-8",
        ),
        ("nul.ltl", b"t: F a\0\x01\x02".to_vec(), "binary data"),
    ];
    for (name, bytes, want) in cases {
        let path = scratch(name, &bytes);
        for cmd in ["check", "subtasks"] {
            let out = mqmt(&[cmd, "--tasks", path.to_str().unwrap()]);
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{cmd} {name}: {stderr}");
            // Positions follow the file name directly: `FILE:LINE:COL: message`.
            let want = if want.starts_with(':') {
                format!("{}{want}", path.display())
            } else {
                want.to_string()
            };
            assert!(stderr.contains(&want), "{cmd} {name}: {stderr}");
            assert!(
                stderr.contains(path.to_str().unwrap()),
                "{cmd} {name} names the file: {stderr}"
            );
            assert!(!stderr.contains("panicked"), "{cmd} {name}: {stderr}");
        }
    }
}

#[test]
fn check_against_a_map_names_missing_propositions() {
    let path = scratch("missing.ltl", b"fine: F(a & F b)\nlost: F(zebra & F a)\n");
    let out = mqmt(&[
        "check",
        "--tasks",
        path.to_str().unwrap(),
        "--map",
        &data("maps/map_0.txt"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr.contains(":2:9: proposition 'zebra' does not appear on the map"),
        "{stderr}"
    );
    assert!(
        stderr.contains(":2:7: task 'lost' (F(zebra & F a)) can never be finished"),
        "{stderr}"
    );
}

#[test]
fn bad_map_files_exit_2_with_file_line_and_column() {
    let map = scratch("bad.map", b"XXXX\nXAQX\nXXXX\n");
    let out = mqmt(&[
        "subtasks",
        "--tasks",
        &data("sequence.ltl"),
        "--map",
        map.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr.contains("bad.map:2:3: 'Q' has no legend entry"),
        "{stderr}"
    );
}

#[test]
fn every_subcommand_has_help() {
    for cmd in [
        &["--help"][..],
        &["check", "--help"],
        &["subtasks", "--help"],
    ] {
        let out = mqmt(cmd);
        assert!(out.status.success());
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage: mqmt"));
    }
    assert_eq!(mqmt(&["no-such-command"]).status.code(), Some(2));
}

#[test]
fn a_closed_stdout_is_not_a_panic() {
    use std::process::Stdio;
    let wide = (0..12)
        .map(|i| format!("F p{i}"))
        .collect::<Vec<_>>()
        .join(" & ");
    let tasks = scratch("wide.ltl", format!("t: {wide}\n").as_bytes());
    let mut child = Command::new(env!("CARGO_BIN_EXE_mqmt"))
        .args(["subtasks", "--tasks", tasks.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}

#[test]
fn render_draws_rooms_walls_and_the_optimal_path() {
    use lab::render::{PATH, WALL, cell_center, image_size, prop_color};
    use world::{GridMap, World, WorldConfig, feature_props, optimum};
    let root = env!("CARGO_MANIFEST_DIR");
    let map_path = format!("{root}/maps/home-21.map");
    let tasks_path = format!("{root}/tasks/home-sequential-train.ltl");
    let out = scratch("water.png", b"");
    let run = mqmt(&[
        "render",
        "--map",
        &map_path,
        "--tasks",
        &tasks_path,
        "--task",
        "water",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let img = image::open(&out).unwrap().to_rgb8();

    let map = GridMap::parse(&map_path, &std::fs::read_to_string(&map_path).unwrap()).unwrap();
    assert_eq!(img.dimensions(), image_size(&map));
    let pixel = |(x, y): (i32, i32)| img.get_pixel(x as u32, y as u32).0;
    let rgb = |c: plotters::style::RGBColor| [c.0, c.1, c.2];
    // A corner wall, a room cell's corner (clear of its name), the path.
    assert_eq!(pixel(cell_center(0, 0)), rgb(WALL));
    let kitchen = map.props().iter().position(|p| p == "Kitchen").unwrap();
    let (x, y) = cell_center(1, 1);
    assert_eq!(pixel((x - 8, y - 8)), rgb(prop_color(kitchen)));
    let mut arena = ltl::Arena::new();
    let set = ltl::TaskSet::parse(
        &mut arena,
        "t",
        &std::fs::read_to_string(&tasks_path).unwrap(),
    )
    .unwrap();
    let tasks = set.formulas();
    let props = feature_props(&map, &arena, &tasks);
    let world = World::new(&map, &mut arena, &tasks, &props, &WorldConfig::default()).unwrap();
    let water = set.tasks.iter().position(|t| t.name == "water").unwrap();
    let best = optimum(&world, water, world.start()).unwrap();
    for pair in best.path.windows(2) {
        let (a, b) = (
            cell_center(world.row_col(pair[0]).0, world.row_col(pair[0]).1),
            cell_center(world.row_col(pair[1]).0, world.row_col(pair[1]).1),
        );
        assert_eq!(
            pixel(((a.0 + b.0) / 2, (a.1 + b.1) / 2)),
            rgb(PATH),
            "between {a:?} and {b:?}"
        );
    }
}

#[test]
fn optimal_reports_steps_and_returns() {
    let report = json(&mqmt(&[
        "optimal",
        "--map",
        &data("maps/map_0.txt"),
        "--tasks",
        &data("sequence.ltl"),
        "--json",
    ]));
    let first = &report["tasks"][0];
    assert_eq!(first["name"], "seq0");
    assert_eq!(first["optimal_steps"], 7);
    assert!((first["optimal_return"].as_f64().unwrap() - 0.9f64.powi(6)).abs() < 1e-12);
    let impossible = scratch("impossible.ltl", b"never: F(zebra)\n");
    let report = json(&mqmt(&[
        "optimal",
        "--map",
        &data("maps/map_0.txt"),
        "--tasks",
        impossible.to_str().unwrap(),
        "--json",
    ]));
    assert!(report["tasks"][0]["optimal_steps"].is_null());
}

#[test]
fn train_writes_a_checkpoint_that_eval_and_adapt_read() {
    let dir = common::Scratch::new("train");
    let map = scratch("room.map", b"XXXXXXX\nXa....X\nX..A..X\nX....bX\nXXXXXXX\n");
    let tasks = scratch("room.ltl", b"ab: F(a & F b)\nb: F b\n");
    let run = mqmt(&[
        "train",
        "--inprocess",
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--steps",
        "1200",
        "--seed",
        "3",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for f in [
        "checkpoint.safetensors",
        "metrics.csv",
        "curve.png",
        "report.md",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert!(header.starts_with("step,epsilon,loss,updates,updates_per_sec,mean_normalized,success_rate,success_ab,normalized_ab"));
    assert_eq!(
        csv.lines().count(),
        1 + 3,
        "the untrained network's test, one every 1,000 steps and one at the end"
    );
    assert!(csv.lines().nth(1).unwrap().starts_with("0,"), "{csv}");
    let ck = dir.join("checkpoint.safetensors");
    let report = json(&mqmt(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--json",
    ]));
    let rows = report["tasks"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["optimal_steps"], 3);
    for key in [
        "name",
        "formula",
        "success",
        "steps",
        "discounted_return",
        "optimal_steps",
        "normalized",
    ] {
        assert!(rows[0].get(key).is_some(), "{key}");
    }
    let mean = report["mean_normalized"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&mean));
    assert!(report.get("subtasks").is_none());
    // Against the exact values: one entry per sub-task, over the cells
    // where the moves' values differ (all 15 free cells here).
    let fit = json(&mqmt(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--subtasks",
        "--json",
    ]));
    let subtasks = fit["subtasks"].as_array().unwrap();
    let formulas: Vec<&str> = subtasks
        .iter()
        .map(|s| s["formula"].as_str().unwrap())
        .collect();
    assert_eq!(formulas, ["F(a & F b)", "F b"]);
    for s in subtasks {
        assert_eq!(s["cells"], 15, "{s}");
        let share = s["optimal_share"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&share), "{s}");
        assert!(s["rms_error"].as_f64().unwrap() >= 0.0, "{s}");
    }
    // The policy's path can be drawn.
    let png = dir.join("policy.png");
    let out = mqmt(&[
        "render",
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--task",
        "ab",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(image::open(&png).is_ok());
    // A map with other propositions is refused.
    let other = scratch("other.map", b"XXXXX\nXAczX\nXXXXX\n");
    let out = mqmt(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--map",
        other.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("are not the checkpoint's"));
    // An absurd step cap is refused rather than allocated.
    let out = mqmt(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--max-steps",
        "4000000000",
    ]);
    assert_eq!(out.status.code(), Some(2));
    // A damaged checkpoint is a clear error, not a panic.
    let broken = scratch(
        "broken.safetensors",
        b"\x08\x00\x00\x00\x00\x00\x00\x00{}garbage",
    );
    let out = mqmt(&[
        "eval",
        "--checkpoint",
        broken.to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
    ]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Adaptation to new tasks on a larger map with the same propositions.
    let wide = scratch(
        "wide.map",
        b"XXXXXXXXX\nXb......X\nX...A...X\nX......aX\nXXXXXXXXX\n",
    );
    let unseen = scratch("unseen.ltl", b"ba: F(b & F a)\na: F a\n");
    let adapted = dir.join("adapted");
    let out = mqmt(&[
        "adapt",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--map",
        wide.to_str().unwrap(),
        "--tasks",
        unseen.to_str().unwrap(),
        "--steps",
        "300",
        "--out",
        adapted.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("zero-shot"), "{stderr}");
    assert!(stderr.contains("(1200 D_meta transitions"), "{stderr}");
    let csv = std::fs::read_to_string(adapted.join("metrics.csv")).unwrap();
    let steps: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(
        steps,
        ["0", "100", "200", "300"],
        "zero-shot, then every 100"
    );
    let report = json(&mqmt(&[
        "eval",
        "--checkpoint",
        adapted.join("checkpoint.safetensors").to_str().unwrap(),
        "--map",
        wide.to_str().unwrap(),
        "--tasks",
        unseen.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(report["tasks"].as_array().unwrap().len(), 2);
    // Bad adaptation settings are refused before any work.
    for (file, text, reason) in [
        ("typo-adapt.toml", &b"stepz = 1\n"[..], "stepz"),
        ("refit.toml", b"refit_every = 0\n", "refit_every"),
        ("clip.toml", b"[propensity]\nclip = -1.0\n", "clip"),
        ("lr.toml", b"lr = 0.0\n", "lr must be"),
    ] {
        let cfg = scratch(file, text);
        let out = mqmt(&[
            "adapt",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--map",
            wide.to_str().unwrap(),
            "--tasks",
            unseen.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2), "{file}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(reason), "{file}: {stderr}");
    }
}

#[test]
fn a_model_with_chains_follows_the_third_goal_on_a_map_it_never_saw() {
    let dir = common::Scratch::new("chains");
    let train_map = scratch(
        "chains-train.map",
        b"XXXXXXXX\nXaA.b.cX\nXc.b..aX\nXXXXXXXX\n",
    );
    let tasks = scratch("chains.ltl", b"abc: F(a & F(b & F c))\n");
    // Chains are values of the privileged planner features.
    let cfg = scratch(
        "chains.toml",
        b"features = \"planner\"\nchains = 4\nlearning_starts = 100\n[learner]\nlr = 1e-4\nadam_eps = 1.5e-4\n[learner.model]\nhead = \"gated\"\nhidden = [128, 128]\n",
    );
    let run = mqmt(&[
        "train",
        "--inprocess",
        "--config",
        cfg.to_str().unwrap(),
        "--map",
        train_map.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--steps",
        "400",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // Through the nearer a the nearest b is left of it, but c lies right:
    // a, b, c at 2 + 2 + 1 steps to the right, against 1 + 1 + 7 by the
    // two-goal route through the nearer a.
    let unseen = scratch("chains-unseen.map", b"XXXXXXXXXX\nXbaA.a.bcX\nXXXXXXXXXX\n");
    let report = json(&mqmt(&[
        "eval",
        "--checkpoint",
        dir.join("checkpoint.safetensors").to_str().unwrap(),
        "--map",
        unseen.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--json",
    ]));
    let row = &report["tasks"][0];
    assert_eq!(row["optimal_steps"], 5, "{report}");
    // Whatever the (positive) weight a chain gets, its route orders the
    // moves, so the greedy policy is optimal.
    assert_eq!(row["steps"], 5, "{report}");
}

#[test]
fn train_refuses_bad_settings() {
    for (file, text, reason) in [
        (
            "bad.toml",
            &b"steps = 10\nenvs = 0\n"[..],
            "envs must be at least 1",
        ),
        (
            "huge.toml",
            b"[learner.model]\nhidden = [100000, 100000]\n",
            "hidden may have",
        ),
        ("typo.toml", b"stepz = 10\n", "stepz"),
        (
            "chains.toml",
            b"chains = 100000\n",
            "chains may be at most 64",
        ),
        (
            "depth.toml",
            b"encoding_depth = 9\n",
            "encoding_depth must lie in 1..=4",
        ),
        (
            "metric.toml",
            b"metric_gamma = 0\n",
            "metric_gamma must lie in (0, 1]",
        ),
    ] {
        let cfg = scratch(file, text);
        let out = mqmt(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            "/nonexistent/never",
        ]);
        assert_eq!(out.status.code(), Some(2), "{file}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(reason),
            "{file}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn the_lpopl_protocol_writes_percentile_curves() {
    let dir = common::Scratch::new("lpopl");
    let out = mqmt(&[
        "lpopl",
        "--suite",
        "sequence",
        "--maps",
        "0,5",
        "--seeds",
        "1",
        "--steps",
        "1100",
        "--workers",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(dir.join("curve_sequence.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "step,random_p25,random_p50,random_p75,adversarial_p25,adversarial_p50,adversarial_p75"
    );
    // The untrained network's test first, then every 1,000 steps and the end.
    assert!(
        lines[1].starts_with("0,")
            && lines[2].starts_with("1000,")
            && lines[3].starts_with("1100,"),
        "{csv}"
    );
    assert!(image::open(dir.join("curve_sequence.png")).is_ok());
    // Each kept run carries its training loss next to its test.
    let run = std::fs::read_to_string(dir.join("runs/sequence_map5_seed0.csv")).unwrap();
    let rows: Vec<Vec<&str>> = run.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows[0], ["step", "mean_normalized", "loss"], "{run}");
    let last = rows.last().unwrap();
    let loss: f64 = last[2].parse().unwrap();
    assert!(last[0] == "1100" && loss.is_finite() && loss > 0.0, "{run}");
    // And a TensorBoard run of its own, with the same tests.
    let tb = dir.join("runs/sequence_map5_seed0");
    common::tensorboard_agrees(&tb, &[("train", &tb.join("metrics.csv"))], false);
    let summary = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    assert!(
        summary.contains("| sequence | random maps 0–4 |")
            && summary.contains("| sequence | adversarial maps 5–9 |")
    );
    let bad = mqmt(&["lpopl", "--maps", "3-12"]);
    assert_eq!(bad.status.code(), Some(2));
}

#[test]
fn an_experiment_writes_its_report_and_a_rerun_skips_finished_cells() {
    let dir = common::Scratch::new("experiment");
    let args = [
        "experiment",
        "--suite",
        "home-sequential",
        "--seeds",
        "1",
        "--algorithms",
        "lpopl-rs,dqn,untrained",
        "--train-steps",
        "240",
        "--adapt-steps",
        "100",
        "--workers",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ];
    let first = mqmt(&args);
    let log = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{log}");
    assert!(!log.contains("skipped"), "{log}");
    for f in [
        "report.md",
        "adaptation.csv",
        "adaptation.png",
        "training.csv",
        "training.png",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for needle in [
        "| lpopl-rs | 1 |",
        "| dqn | 1 |",
        "| untrained | 1 |",
        "Fig. 5",
        "zero-shot",
    ] {
        assert!(report.contains(needle), "{needle}:\n{report}");
    }
    let csv = std::fs::read_to_string(dir.join("adaptation.csv")).unwrap();
    assert!(
        csv.starts_with("step,lpopl-rs_mean,lpopl-rs_sd,dqn_mean,dqn_sd"),
        "{csv}"
    );
    // The untrained reference never learns: its adaptation curve is flat.
    let cell: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("cells/untrained/train-240/seed-0/cell.json")).unwrap(),
    )
    .unwrap();
    let scores: Vec<f64> = cell["adapt_curve"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[1].as_f64().unwrap())
        .collect();
    assert!(
        scores.len() >= 2 && scores.iter().all(|&v| v == scores[0]),
        "{scores:?}"
    );
    // Each cell is a TensorBoard run: training and adaptation scalars as
    // its CSVs hold them.
    let cell_dir = dir.join("cells/lpopl-rs/train-240/seed-0");
    common::tensorboard_agrees(
        &cell_dir,
        &[
            ("train", &cell_dir.join("metrics.csv")),
            ("adapt", &cell_dir.join("adapt-metrics.csv")),
        ],
        false,
    );
    let second = mqmt(&args);
    let log = String::from_utf8_lossy(&second.stderr);
    assert!(second.status.success(), "{log}");
    assert_eq!(log.matches("done before, skipped").count(), 3, "{log}");
    assert_eq!(
        std::fs::read_to_string(dir.join("adaptation.csv")).unwrap(),
        csv,
        "the same cells give the same figures"
    );
    // A change of settings reruns the cells it touches.
    let mut changed = args;
    changed[changed.len() - 5] = "120";
    assert_eq!(args[args.len() - 6], "--adapt-steps");
    let third = mqmt(&changed);
    let log = String::from_utf8_lossy(&third.stderr);
    assert!(third.status.success(), "{log}");
    assert_eq!(
        log.matches("done before with other settings, run again")
            .count(),
        3,
        "{log}"
    );
    let cell: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("cells/dqn/train-240/seed-0/cell.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cell["settings"]["adapt"]["steps"], 120, "{cell}");
    // --report-only takes the cells as they are, and runs none.
    std::fs::remove_file(dir.join("report.md")).unwrap();
    let mut only = args.to_vec();
    only.push("--report-only");
    let fourth = mqmt(&only);
    let log = String::from_utf8_lossy(&fourth.stderr);
    assert!(fourth.status.success(), "{log}");
    assert!(
        !log.contains("run again") && dir.join("report.md").exists(),
        "{log}"
    );
    only[6] = "mqmt";
    assert_eq!(only[5], "--algorithms");
    let fifth = mqmt(&only);
    let log = String::from_utf8_lossy(&fifth.stderr);
    assert!(
        !fifth.status.success() && log.contains("not run yet"),
        "{log}"
    );
    // Unknown names are refused with the list of known ones.
    let out = mqmt(&[
        "experiment",
        "--suite",
        "home-sequential",
        "--algorithms",
        "ppo",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("mqmt-no-shaping"));
}

/// The `args:` lists of a Kubernetes manifest (block or inline form).
fn manifest_args(yaml: &str) -> Vec<Vec<String>> {
    let mut found = Vec::new();
    let lines: Vec<&str> = yaml.lines().collect();
    for (i, line) in lines.iter().enumerate() {
        let t = line.trim_start();
        let Some(rest) = t.strip_prefix("args:") else {
            continue;
        };
        let rest = rest.trim();
        if let Some(inline) = rest.strip_prefix('[') {
            let inner = inline.trim_end_matches(']');
            found.push(inner.split(',').map(|a| a.trim().to_string()).collect());
            continue;
        }
        let indent = line.len() - t.len();
        let items = lines[i + 1..]
            .iter()
            .take_while(|l| {
                let lt = l.trim_start();
                lt.starts_with("- ") && l.len() - lt.len() >= indent
            })
            .map(|l| l.trim_start()[2..].trim().to_string())
            .collect();
        found.push(items);
    }
    found
}

#[test]
fn every_command_line_in_the_kubernetes_manifests_is_one_the_binary_takes() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/base");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap().flatten() {
        let yaml = std::fs::read_to_string(entry.path()).unwrap();
        for args in manifest_args(&yaml) {
            // The flags parse (clap refuses an unknown flag or a bad value
            // before it gets to --help).
            let mut full = args.clone();
            full.push("--help".into());
            let refs: Vec<&str> = full.iter().map(String::as_str).collect();
            let out = mqmt(&refs);
            assert!(
                out.status.success(),
                "{}: mqmt {}: {}",
                entry.path().display(),
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
            seen.push(args[0].clone());
        }
    }
    seen.sort();
    seen.dedup();
    // The coordinator, the learner and rollout workers, and the actors.
    assert_eq!(seen, ["actor", "serve", "worker"], "{seen:?}");
    // Every MQMT_ variable they set is one a role reads.
    let help: String = seen
        .iter()
        .map(|role| String::from_utf8_lossy(&mqmt(&[role, "--help"]).stdout).into_owned())
        .collect();
    for entry in std::fs::read_dir(&dir).unwrap().flatten() {
        let yaml = std::fs::read_to_string(entry.path()).unwrap();
        for var in yaml
            .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .filter(|w| w.starts_with("MQMT_"))
        {
            assert!(
                help.contains(&format!("env: {var}")),
                "{}: {var} is read by no role",
                entry.path().display()
            );
        }
    }
    // And the check itself can fail.
    let out = mqmt(&["worker", "--role-typo=learner", "--help"]);
    assert!(!out.status.success());
}

/// `mqmt bench --quick --json` runs every measurement (real processes: a
/// shard, a publisher, a short train run) and gives exactly its keys, each
/// a positive number. How fast is for `docs/performance.md`, not a test.
#[test]
fn bench_measures_every_path_and_reports_its_keys() {
    let out = mqmt(&["bench", "--quick", "--json"]);
    let v = json(&out);
    let obj = v.as_object().unwrap();
    let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
    keys.sort();
    assert_eq!(
        keys,
        [
            "actor_steps_per_sec",
            "env_steps_per_sec",
            "grpc_transitions_per_sec",
            "ipc_transitions_per_sec",
            "learner_gflops",
            "learner_updates_per_sec",
            "sgemm_gflops",
            "train_env_steps_per_sec",
            "weight_broadcast_ms",
        ]
    );
    for (k, x) in obj {
        let x = x.as_f64().unwrap_or(f64::NAN);
        assert!(x.is_finite() && x > 0.0, "{k} = {x}");
    }
}

/// A role process whose spawner is already gone when it starts (its
/// parent is not the pid the spawner gave it) exits at once with code 3,
/// rather than living on under init: a worker killed just after spawning
/// an actor had left the actor running, retrying a learner that was gone.
#[test]
fn a_role_started_after_its_parent_died_exits_at_once() {
    let started = std::time::Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_mqmt"))
        .args([
            "actor",
            "--job-dir",
            "/nonexistent",
            "--service",
            "mqmt/none",
            "--learner",
            "127.0.0.1:1",
        ])
        // Not this process's parent: the test's own pid is.
        .env("MQMT_PARENT_PID", "1")
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(started.elapsed() < std::time::Duration::from_secs(5));
    // With the right parent it goes on, and fails on its job directory.
    let out = Command::new(env!("CARGO_BIN_EXE_mqmt"))
        .args([
            "actor",
            "--job-dir",
            "/nonexistent",
            "--service",
            "mqmt/none",
            "--learner",
            "127.0.0.1:1",
        ])
        .env("MQMT_PARENT_PID", std::process::id().to_string())
        .output()
        .unwrap();
    assert_ne!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_server_beyond_loopback_needs_a_token_or_insecure() {
    let dir = common::Scratch::new("protected");
    let data = dir.join("data").display().to_string();
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_mqmt"))
            .args(args)
            .env_remove("MQMT_TOKEN")
            .output()
            .unwrap()
    };
    let serve = [
        "serve",
        "--listen",
        "0.0.0.0:0",
        "--local-workers",
        "0",
        "--data",
        &data,
    ];
    let out = run(&serve);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("0.0.0.0:0") && err.contains("--insecure") && err.contains("--token-file"),
        "{err}"
    );
    assert!(
        !dir.join("data").exists(),
        "refused before it touched anything"
    );
    let out = run(&["worker", "--advertise", "10.0.0.7", "--work", &data]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("10.0.0.7") && err.contains("--insecure"),
        "{err}"
    );
    // With --insecure, or with a token, it serves.
    for extra in [&["--insecure"][..], &[]] {
        let ready = dir.join("ready");
        let _ = std::fs::remove_file(&ready);
        let token = dir.join("token");
        std::fs::write(&token, "secret\n").unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_mqmt"));
        cmd.args(serve)
            .args(["--ready-file", ready.to_str().unwrap()])
            .args(extra);
        if extra.is_empty() {
            cmd.args(["--token-file", token.to_str().unwrap()]);
        }
        let mut child = cmd.env_remove("MQMT_TOKEN").spawn().unwrap();
        let clock = std::time::Instant::now();
        while !ready.exists() && clock.elapsed() < std::time::Duration::from_secs(60) {
            assert!(
                child.try_wait().unwrap().is_none(),
                "serve {extra:?} exited"
            );
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        assert!(ready.exists(), "serve {extra:?} never listened");
        child.kill().unwrap();
        child.wait().unwrap();
    }
}

#[test]
fn a_run_keeps_each_test_on_disk_while_it_runs() {
    let dir = common::Scratch::new("live-metrics");
    let map = scratch("live.map", b"XXXXXXX\nXa....X\nX..A..X\nX....bX\nXXXXXXX\n");
    let tasks = scratch("live.ltl", b"ab: F(a & F b)\n");
    let cfg = scratch("live.toml", b"eval_every = 100\n");
    let mut child = Command::new(env!("CARGO_BIN_EXE_mqmt"))
        .args(["train", "--inprocess", "--steps", "10000000", "--config"])
        .arg(&cfg)
        .args([
            "--map",
            map.to_str().unwrap(),
            "--tasks",
            tasks.to_str().unwrap(),
        ])
        .args(["--out", dir.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let csv = dir.join("metrics.csv");
    let clock = std::time::Instant::now();
    let rows = loop {
        let text = std::fs::read_to_string(&csv).unwrap_or_default();
        // Whole lines only: the last may be half written as we read.
        let whole = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
        let rows: Vec<String> = whole.lines().map(str::to_string).collect();
        if rows.len() >= 4 || clock.elapsed() > std::time::Duration::from_secs(120) {
            break rows;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert!(
        child.try_wait().unwrap().is_none(),
        "the run is still going"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(rows.len() >= 4, "{rows:?}");
    assert!(rows[0].starts_with("step,epsilon,loss") && rows[0].ends_with("normalized_ab"));
    // Whole rows only, one test each, in step order from the untrained one.
    let steps: Vec<u64> = rows[1..]
        .iter()
        .map(|r| {
            assert_eq!(r.split(',').count(), rows[0].split(',').count(), "{r}");
            r.split(',').next().unwrap().parse().unwrap()
        })
        .collect();
    assert_eq!(steps[0], 0, "{steps:?}");
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");
    // TensorBoard's reader finds the same tests in the event file.
    let said = common::tensorboard_agrees(&dir, &[("train", &csv)], true);
    assert!(said.contains("train: "), "{said}");
}

#[test]
fn map_generate_writes_a_home_that_optimal_and_render_read() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("generated-41.map");
    let out = mqmt(&[
        "map",
        "generate",
        "--seed",
        "41",
        "--size",
        "23",
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&path).unwrap();
    // The same seed on standard output is the same file.
    let again = mqmt(&["map", "generate", "--seed", "41", "--size", "23"]);
    assert_eq!(String::from_utf8_lossy(&again.stdout), text);
    let grid: Vec<&str> = text.lines().filter(|l| l.starts_with('X')).collect();
    assert_eq!(grid.len(), 23);
    let tasks = Path::new(env!("CARGO_MANIFEST_DIR")).join("tasks/home-sequential-unseen.ltl");
    let report = json(&mqmt(&[
        "optimal",
        "--map",
        path.to_str().unwrap(),
        "--tasks",
        tasks.to_str().unwrap(),
        "--json",
    ]));
    for t in report["tasks"].as_array().unwrap() {
        assert!(t["optimal_steps"].as_u64().unwrap() > 0, "{t}");
    }
    let png = dir.join("generated-41.png");
    let out = mqmt(&[
        "render",
        "--map",
        path.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    // A size out of range is the user's error.
    let out = mqmt(&["map", "generate", "--seed", "1", "--size", "40"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("17 to 31"));
}

#[test]
fn homes_writes_its_cells_and_reads_them_back() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-homes");
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let args = [
        "homes",
        "--pools",
        "2",
        "--seeds",
        "1",
        "--steps",
        "1600",
        "--test-homes",
        "2",
        "--adapt-steps",
        "10",
        "--out",
        out,
    ];
    let first = mqmt(&args);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let cell = dir.join("cells/pool-2/seed-0/cell.json");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&cell).unwrap()).unwrap();
    assert_eq!(
        json["untrained"]["held_out"].as_f64(),
        Some(0.0),
        "the floor"
    );
    assert!(dir.join("report.md").exists() && dir.join("generalisation.png").exists());
    // Its trained network is beside it, and reads back as one.
    let network = std::fs::read(dir.join("cells/pool-2/seed-0/network.safetensors")).unwrap();
    let params = net::vin::from_bytes(&network).unwrap();
    assert_ne!(params, net::vin::init());
    // `mqmt render` draws its path on a map, and refuses a file that is
    // not a network.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (map, tasks) = (
        root.join("maps/home-25.map"),
        root.join("tasks/home-sequential-unseen.ltl"),
    );
    let png = dir.join("path.png");
    let cell_net = dir.join("cells/pool-2/seed-0/network.safetensors");
    let render = |net: &Path| {
        mqmt(&[
            "render",
            "--map",
            map.to_str().unwrap(),
            "--tasks",
            tasks.to_str().unwrap(),
            "--task",
            "trash",
            "--network",
            net.to_str().unwrap(),
            "--out",
            png.to_str().unwrap(),
        ])
    };
    let drawn = render(&cell_net);
    assert!(
        drawn.status.success(),
        "{}",
        String::from_utf8_lossy(&drawn.stderr)
    );
    let bad = render(&root.join("README.md"));
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not a safetensors file"));
    // The rerun trains nothing: the same table, the cell read back.
    let again = mqmt(&args);
    assert!(again.status.success());
    assert_eq!(first.stdout, again.stdout);
    assert!(String::from_utf8_lossy(&again.stderr).contains("read back"));
    // Bad input is the user's: exit 2, naming the flag.
    let bad = mqmt(&["homes", "--pools", "0", "--out", out]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--pools"));
    let bad = mqmt(&["diagnose", "ceiling", "--batch", "0"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--batch"));
}
