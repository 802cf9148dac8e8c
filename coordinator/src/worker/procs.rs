//! A job's processes as the worker holds them: children of this program
//! with their logs, or actor slots that containers follow.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use mqmt_proto::transport;
use tokio::process::{Child, Command};

use super::Failure;
use crate::slots::Slot;

/// The last lines of a log, for a failure's reason.
pub(super) fn log_tail(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .rev()
        .take(3)
        .collect();
    lines.into_iter().rev().collect::<Vec<_>>().join(" / ")
}

pub(super) struct Proc {
    pub(super) name: String,
    pub(super) child: Child,
    pub(super) log: PathBuf,
}

impl Proc {
    pub(super) fn spawn(name: &str, args: &[String], log: &Path) -> std::io::Result<Proc> {
        let exe = std::env::current_exe()?;
        let file = std::fs::File::create(log)?;
        let child = Command::new(exe)
            .args(args)
            // Its parent, for `exit_with_parent`: it may be killed before
            // the child starts.
            .env(job::roles::PARENT_PID, std::process::id().to_string())
            // The worker's own metrics address: a role binding it too
            // would fail (roles get `--metrics-file`).
            .env_remove(mqmt_proto::metrics::LISTEN_ENV)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .kill_on_drop(true)
            // Its own process group: a ^C or a group-wide SIGTERM reaches
            // the worker, which drains its children in order.
            .process_group(0)
            .spawn()?;
        Ok(Proc {
            name: name.to_string(),
            child,
            log: log.to_path_buf(),
        })
    }

    /// The end of its log, for a failure's reason.
    pub(super) fn tail(&self) -> String {
        log_tail(&self.log)
    }

    /// The address it announces in `path`, or why it never did.
    pub(super) async fn announced(
        &mut self,
        path: &Path,
        timeout: Duration,
    ) -> Result<String, Failure> {
        let child = std::sync::Mutex::new(&mut self.child);
        let alive = || {
            let mut c = child.lock().unwrap_or_else(|p| p.into_inner());
            matches!(c.try_wait(), Ok(None))
        };
        let got = transport::wait_announced(path, timeout, alive).await;
        got.map_err(|reason| Failure::NotReady {
            role: self.name.clone(),
            reason,
            tail: self.tail(),
        })
    }

    /// Its end with `status`, as a failure.
    pub(super) fn exited(&self, status: &std::process::ExitStatus) -> Failure {
        self.ended(format!("exited with {status}"))
    }

    /// Its end, `how` in words, as a failure.
    pub(super) fn ended(&self, how: String) -> Failure {
        Failure::Exited {
            role: self.name.clone(),
            how,
            tail: self.tail(),
        }
    }

    pub(super) fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    pub(super) async fn stop(&mut self) {
        let _ = self.child.start_kill();
        let _ = tokio::time::timeout(Duration::from_secs(5), self.child.wait()).await;
    }

    /// Asks it to stop (SIGTERM: it drains, and a learner checkpoints),
    /// and kills it if it has not after `grace`.
    pub(super) async fn terminate(&mut self, grace: Duration) {
        if let Some(pid) = self.child.id() {
            let pid = nix::unistd::Pid::from_raw(pid as i32);
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
            if tokio::time::timeout(grace, self.child.wait()).await.is_ok() {
                return;
            }
        }
        self.stop().await;
    }
}

/// One of the job's actors: a child of this worker, or a slot that an
/// actor container follows (`--external-actors`).
pub(super) enum Actor {
    Child(Proc),
    Slot { name: String, slot: Slot },
}

impl Actor {
    pub(super) fn name(&self) -> &str {
        match self {
            Actor::Child(p) => &p.name,
            Actor::Slot { name, .. } => name,
        }
    }

    /// How it exited, once it has: success, and a description.
    pub(super) fn exited(&mut self) -> Option<(bool, String)> {
        match self {
            Actor::Child(p) => match p.child.try_wait() {
                Ok(Some(status)) => Some((status.success(), status.to_string())),
                _ => None,
            },
            Actor::Slot { slot, .. } => slot
                .exited()
                .map(|code| (code == 0, format!("exit status: {code}"))),
        }
    }

    pub(super) fn tail(&self) -> String {
        match self {
            Actor::Child(p) => p.tail(),
            Actor::Slot { slot, .. } => log_tail(&slot.log),
        }
    }

    pub(super) async fn stop(&mut self) {
        match self {
            Actor::Child(p) => p.stop().await,
            Actor::Slot { slot, .. } => slot.withdraw(),
        }
    }
}

pub(super) async fn stop_all(procs: &mut [Actor]) {
    for p in procs.iter_mut() {
        if let Actor::Child(c) = p {
            let _ = c.child.start_kill();
        }
    }
    for p in procs {
        p.stop().await;
    }
}
