//! `mqmt train` on a local service: a coordinator in this process, one
//! worker starting a replay shard, a learner and `--actors` actors as child
//! processes; the job trains, then adapts to the new tasks and map, and
//! its checkpoints, metrics, plots and report land in `runs/<job>/`.

use std::path::{Path, PathBuf};

use ::world::GridMap;
use job::{Setup, layout, settings, validate};
use ltl::{Arena, TaskSet};
use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{Job, JobSpec, JobState, SubmitJobRequest};

use super::client::{download_to, follow, read_text as read, result_table, status_error};
use super::grpc;
use super::joblog::JobLog;
use super::train::{Args, HOME_ADAPT_MAP, HOME_ADAPT_TASKS, HOME_MAP, HOME_TASKS};
use super::{CliError, CliResult, emit};
use job::roles::ServeArgs;

/// The job `args` describe.
fn spec(args: &Args) -> Result<JobSpec, CliError> {
    let mut spec = match (&args.map, &args.tasks) {
        (Some(m), Some(t)) => JobSpec {
            map_name: m.clone(),
            map_text: read(m)?,
            tasks_name: t.clone(),
            tasks_text: read(t)?,
            ..JobSpec::default()
        },
        _ => JobSpec {
            name: "home-sequential".into(),
            map_name: "home-21.map (embedded)".into(),
            map_text: HOME_MAP.into(),
            tasks_name: "home-sequential-train.ltl (embedded)".into(),
            tasks_text: HOME_TASKS.into(),
            adapt_map_name: "home-25.map (embedded)".into(),
            adapt_map_text: HOME_ADAPT_MAP.into(),
            adapt_tasks_name: "home-sequential-unseen.ltl (embedded)".into(),
            adapt_tasks_text: HOME_ADAPT_TASKS.into(),
            ..JobSpec::default()
        },
    };
    if let (Some(m), Some(t)) = (&args.adapt_map, &args.adapt_tasks) {
        spec.adapt_map_name = m.clone();
        spec.adapt_map_text = read(m)?;
        spec.adapt_tasks_name = t.clone();
        spec.adapt_tasks_text = read(t)?;
    }
    let mut table: toml::Table = match &args.config {
        Some(p) => toml::from_str(&read(p)?).map_err(|e| CliError::Input(format!("{p}: {e}")))?,
        None => toml::Table::new(),
    };
    if let Some(e) = args.envs {
        table.insert("envs".into(), toml::Value::Integer(e as i64));
    }
    spec.config_toml = toml::to_string(&table).map_err(anyhow::Error::from)?;
    spec.config_name = args.config.clone().unwrap_or_default();
    spec.steps = args.steps.unwrap_or(0);
    spec.seed = args.seed.unwrap_or(0);
    spec.adapt_steps = args.adapt_steps.unwrap_or(0);
    spec.actors = args.actors;
    Ok(spec)
}

/// Each phase's test before any update (the untrained network for
/// training, θ_meta zero-shot for adaptation): the floor its result is
/// read against.
fn floors(log: &JobLog) -> String {
    let mut out = String::new();
    for (phase, what) in [
        ("train", "untrained network"),
        ("adapt", "zero-shot, before adapting"),
    ] {
        if let Some(m) = log.rows(phase).iter().find(|m| m.step == 0) {
            out += &format!(
                "{phase} at step 0 ({what}): mean normalised reward {:.3}, success {:.0}%\n",
                m.mean_normalized(),
                100.0 * m.success_rate()
            );
        }
    }
    out
}

fn setup_of(
    map_name: &str,
    map: &str,
    tasks_name: &str,
    tasks: &str,
    props: Option<&[String]>,
    cfg: &job::TrainConfig,
) -> anyhow::Result<Setup> {
    let map = GridMap::parse(map_name, map).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut arena = Arena::new();
    let tasks =
        TaskSet::parse(&mut arena, tasks_name, tasks).map_err(|e| anyhow::anyhow!("{e}"))?;
    let props = match props {
        Some(p) => p.to_vec(),
        None => layout(&map, &arena, &tasks),
    };
    Ok(Setup::new(arena, tasks, map, &props, cfg)?)
}

/// Writes the plots and reports of a finished job into `out` (its
/// metrics CSVs are there already, written as the tests came).
fn write_outputs(out: &Path, spec: &JobSpec, log: &JobLog) -> anyhow::Result<Vec<PathBuf>> {
    let (cfg, adapt_cfg) = settings(spec).map_err(|e| anyhow::anyhow!(e))?;
    let mut written = Vec::new();
    let train = setup_of(
        &spec.map_name,
        &spec.map_text,
        &spec.tasks_name,
        &spec.tasks_text,
        None,
        &cfg,
    )?;
    let phases = [("train", "curve.png", "report.md")];
    for (phase, png, md) in phases {
        let r = log.rows(phase);
        let source = format!("{} with {}", spec.map_name, spec.tasks_name);
        lab::report::write_run(
            &out.join(png),
            &out.join(md),
            "training",
            &source,
            &cfg,
            &train,
            r,
        )?;
        written.extend([out.join(png), out.join(md)]);
    }
    if !spec.adapt_map_text.is_empty() {
        let props = layout(&train.map, &train.arena, &train.tasks);
        let run_cfg = adapt_cfg.run_config(&cfg);
        let setup = setup_of(
            &spec.adapt_map_name,
            &spec.adapt_map_text,
            &spec.adapt_tasks_name,
            &spec.adapt_tasks_text,
            Some(&props),
            &run_cfg,
        )?;
        let r = log.rows("adapt");
        let source = format!("{} with {}", spec.adapt_map_name, spec.adapt_tasks_name);
        lab::report::write_run(
            &out.join("adapt-curve.png"),
            &out.join("adapt-report.md"),
            "adaptation",
            &source,
            &run_cfg,
            &setup,
            r,
        )?;
        written.extend([out.join("adapt-curve.png"), out.join("adapt-report.md")]);
    }
    Ok(written)
}

pub fn run(args: &Args) -> CliResult {
    let spec = spec(args)?;
    validate(&spec).map_err(|e| CliError::Input(e.to_string()))?;
    let runs = PathBuf::from("runs");
    // A service of this run's own: a job left from an earlier run that
    // was stopped must not run first. It moves to `runs/<job>/service/`
    // at the end (the job store, the worker's logs).
    let data = runs.join(format!(".service-{}", std::process::id()));
    let prefix = format!("mqmt{}_", std::process::id());
    let serve_args = ServeArgs {
        listen: "127.0.0.1:0".into(),
        data: data.display().to_string(),
        local_workers: 1,
        actors: args.actors.max(1),
        max_restarts: 3,
        prefix: prefix.clone(),
        ..ServeArgs::default()
    };
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let result = rt.block_on(async {
        let listener = grpc::bind(&serve_args.listen).await?;
        let url = format!(
            "http://{}",
            listener.local_addr().map_err(anyhow::Error::from)?
        );
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let config = coordinator::server::Config::from_args(&serve_args)?;
        let server = tokio::spawn(async move {
            coordinator::server::run(config, listener, async {
                let _ = stopped.await;
            })
            .await
        });
        let token = serve_args.token.token()?;
        let mut client =
            CoordinatorClient::new(grpc::authed(grpc::channel(&url)?, token.as_deref())?)
                .max_decoding_message_size(grpc::MAX_MESSAGE);
        let job = client
            .submit_job(SubmitJobRequest {
                spec: Some(spec.clone()),
            })
            .await
            .map_err(|s| status_error("submit", s))?
            .into_inner();
        eprintln!(
            "job {} on a local service ({} actors): training on {} with {}{}",
            job.id,
            args.actors.max(1),
            spec.map_name,
            spec.tasks_name,
            if spec.adapt_map_text.is_empty() {
                String::new()
            } else {
                format!(
                    ", then adapting on {} to {}",
                    spec.adapt_map_name, spec.adapt_tasks_name
                )
            }
        );
        let out = match &args.out {
            Some(o) => PathBuf::from(o),
            None => runs.join(&job.id),
        };
        // Each test's row and scalars are on disk as it comes:
        // `tensorboard --logdir runs/` shows the curves while it runs.
        let mut log = JobLog::create(&out)?;
        eprintln!(
            "metrics and TensorBoard events go to {} as the job runs",
            out.display()
        );
        let done: Job = follow(&mut client, &job.id, Some(&mut log)).await?;
        let mut written = log.written();
        // The newest checkpoint of each phase (the periodic ones before
        // it stay in the service's store).
        for (phase, name) in [
            ("train", "checkpoint.safetensors"),
            ("adapt", "adapted.safetensors"),
        ] {
            let Some(c) = done.checkpoints.iter().rev().find(|c| c.phase == phase) else {
                continue;
            };
            let path = out.join(name);
            download_to(&mut client, &done.id, c.version, &path).await?;
            written.push(path);
        }
        written.extend(write_outputs(&out, &spec, &log)?);
        let floors = floors(&log);
        let _ = stop.send(());
        let _ = server.await;
        Ok::<_, CliError>((done, written, out, floors))
    });
    drop(rt);
    replay::shm::remove_shm(&prefix);
    let (done, written, out, floors) = result?;
    let kept = out.join("service");
    if std::fs::rename(&data, &kept).is_ok() {
        eprintln!("the service's job store and logs are in {}", kept.display());
    }
    emit(&result_table(&done))?;
    emit(&floors)?;
    let list: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    if done.state() == JobState::Succeeded {
        eprintln!("job {} succeeded; wrote {}", done.id, list.join(", "));
        Ok(())
    } else {
        Err(CliError::Other(anyhow::anyhow!(
            "job {} {}: {}",
            done.id,
            if done.state() == JobState::Cancelled {
                "was cancelled"
            } else {
                "failed"
            },
            done.reason
        )))
    }
}
