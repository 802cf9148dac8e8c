//! `mqmt train` on a local service: a coordinator in this process, one
//! worker starting a replay shard, a learner and `--actors` actors as child
//! processes; the job trains, then adapts to the new tasks and map, and
//! its checkpoints, metrics, plots and report land in `runs/<job>/`.

use std::path::{Path, PathBuf};

use job::validate;
use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{Job, JobSpec, JobState, SubmitJobRequest};

use super::client::{download_to, follow, read_text as read, status_error};
use super::grpc;
use super::train::Args;
use super::{CliError, CliResult, emit};
use job::roles::ServeArgs;
use lab::remote::{JobLog, floors, result_table, write_outputs};

/// The job `args` describe.
fn spec(args: &Args) -> Result<JobSpec, CliError> {
    let input = |e: job::JobError| CliError::Input(e.to_string());
    let mut spec = match (&args.map, &args.tasks) {
        (Some(m), Some(t)) => job::spec::from_files(m, t, None, None).map_err(input)?,
        _ => lab::home::default_job(),
    };
    if let (Some(m), Some(t)) = (&args.adapt_map, &args.adapt_tasks) {
        let own = job::spec::from_files(m, t, None, None).map_err(input)?;
        (spec.adapt_map_name, spec.adapt_map_text) = (own.map_name, own.map_text);
        (spec.adapt_tasks_name, spec.adapt_tasks_text) = (own.tasks_name, own.tasks_text);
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
        let done = run_job(args, &spec, (&url, token.as_deref()), &runs).await;
        let _ = stop.send(());
        let _ = server.await;
        done
    });
    drop(rt);
    replay::shm::remove_shm(&prefix);
    let (done, written, out, floors) = result?;
    let kept = out.join("service");
    if std::fs::rename(&data, &kept).is_ok() {
        tracing::info!("the service's job store and logs are in {}", kept.display());
    }
    emit(&result_table(&done))?;
    emit(&floors)?;
    let list: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    if done.state() == JobState::Succeeded {
        tracing::info!("job {} succeeded; wrote {}", done.id, list.join(", "));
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

/// Submits `spec` to the service at `url` (with its token) and follows it
/// to its end,
/// writing its tests, checkpoints, plots and reports into `runs/<job>/`
/// (or `--out`); returns the job, the files written, the folder and each
/// phase's floor.
async fn run_job(
    args: &Args,
    spec: &JobSpec,
    (url, token): (&str, Option<&str>),
    runs: &Path,
) -> Result<(Job, Vec<PathBuf>, PathBuf, String), CliError> {
    let mut client = CoordinatorClient::new(grpc::authed(grpc::channel(url)?, token)?)
        .max_decoding_message_size(grpc::MAX_MESSAGE);
    let job = client
        .submit_job(SubmitJobRequest {
            spec: Some(spec.clone()),
        })
        .await
        .map_err(|s| status_error("submit", s))?
        .into_inner();
    tracing::info!(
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
    tracing::info!(
        "metrics and TensorBoard events go to {} as the job runs",
        out.display()
    );
    let done: Job = follow(&mut client, &job.id, Some(&mut log)).await?;
    let mut written = log.written();
    // The newest checkpoint of each phase (the periodic ones before it
    // stay in the service's store).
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
    written.extend(write_outputs(&out, spec, &log)?);
    let floors = floors(&log);
    Ok((done, written, out, floors))
}
