//! Actors in containers of their own (a Kubernetes pod's actor containers
//! beside its replay container): the worker publishes each actor slot's
//! command in a directory both see ([`Slot`]), and `mqmt actor --follow
//! DIR --slot I` ([`follow`]) runs whatever its slot says, as its own child, and writes back how it
//! went. The worker still supervises: a crashed actor's slot gets a new
//! command (a new generation), a finished job's slot is withdrawn.
//!
//! Files, for slot I (each written whole, by rename):
//! - `actor-I.cmd`: the log file's path on its first line, a number used
//!   once on the second (the same command published twice is two runs),
//!   then one argument per line (written by the worker);
//! - `actor-I.state`: the command's hash, then `running` or `exited CODE`
//!   (written by the follower).

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

/// FNV-1a: the same on both sides, in every process.
fn hash(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    // Each file its own temporary name: the worker and the follower
    // write theirs at the same time.
    let mut name = path.as_os_str().to_owned();
    name.push(".tmp");
    let tmp = PathBuf::from(name);
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

/// Asks an actor to stop (SIGTERM: it flushes its last batch), and kills
/// it if it has not within 5 s.
fn stop(child: &mut std::process::Child) {
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// The worker's side of one slot.
pub struct Slot {
    cmd: PathBuf,
    state: PathBuf,
    hash: u64,
    /// The actor's log (written by the follower).
    pub log: PathBuf,
}

impl Slot {
    /// Publishes `args` as slot `i`'s command.
    pub fn publish(dir: &Path, i: u32, log: &Path, args: &[String]) -> std::io::Result<Slot> {
        std::fs::create_dir_all(dir)?;
        let state = dir.join(format!("actor-{i}.state"));
        // The previous command's outcome is not this one's.
        let _ = std::fs::remove_file(&state);
        let mut text = format!("{}\n{:016x}\n", log.display(), rand::random::<u64>());
        for a in args {
            if a.contains('\n') {
                return Err(std::io::Error::other("an argument with a newline"));
            }
            text.push_str(a);
            text.push('\n');
        }
        let cmd = dir.join(format!("actor-{i}.cmd"));
        write_atomic(&cmd, &text)?;
        Ok(Slot {
            cmd,
            state,
            hash: hash(&text),
            log: log.to_path_buf(),
        })
    }

    /// The command's exit code once its follower says it has exited.
    pub fn exited(&self) -> Option<i32> {
        let text = std::fs::read_to_string(&self.state).ok()?;
        let mut lines = text.lines();
        if lines.next()?.parse::<u64>().ok()? != self.hash {
            return None;
        }
        lines.next()?.strip_prefix("exited ")?.parse().ok()
    }

    /// Takes the command back: the follower stops it.
    pub fn withdraw(&self) {
        if std::fs::read_to_string(&self.cmd).is_ok_and(|t| hash(&t) == self.hash) {
            let _ = std::fs::remove_file(&self.cmd);
        }
    }
}

/// Runs slot `slot`'s commands in `dir`, one at a time, as children of
/// the program `exe`, until `shutdown`.
pub fn follow(
    dir: &Path,
    slot: u32,
    exe: &Path,
    shutdown: &CancellationToken,
) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let cmd_path = dir.join(format!("actor-{}.cmd", slot));
    let state_path = dir.join(format!("actor-{}.state", slot));
    let mut current: Option<(u64, std::process::Child)> = None;
    let mut done: Option<u64> = None;
    tracing::info!("following slot {} in {}", slot, dir.display());
    loop {
        let text = std::fs::read_to_string(&cmd_path).ok();
        let wanted = text.as_deref().map(hash);
        // A withdrawn or replaced command: stop what runs.
        if let Some((h, child)) = current.as_mut()
            && (wanted != Some(*h) || shutdown.is_cancelled())
        {
            stop(child);
            current = None;
        }
        if shutdown.is_cancelled() {
            return Ok(());
        }
        if let Some((h, child)) = current.as_mut()
            && let Ok(Some(status)) = child.try_wait()
        {
            let code = status.code().unwrap_or(-1);
            let _ = write_atomic(&state_path, &format!("{h}\nexited {code}\n"));
            done = Some(*h);
            current = None;
        }
        if let (None, Some(text), Some(h)) = (&current, &text, wanted)
            && done != Some(h)
        {
            let mut lines = text.lines();
            let log = lines.next().unwrap_or("/dev/null");
            let _nonce = lines.next();
            let argv: Vec<&str> = lines.collect();
            let spawned = std::fs::File::create(log).and_then(|f| {
                std::process::Command::new(exe)
                    .args(&argv)
                    // Its parent, for `exit_with_parent`.
                    .env(job::roles::PARENT_PID, std::process::id().to_string())
                    .env_remove(mqmt_proto::metrics::LISTEN_ENV)
                    .stdin(Stdio::null())
                    .stdout(f.try_clone()?)
                    .stderr(f)
                    .spawn()
            });
            match spawned {
                Ok(child) => {
                    let _ = write_atomic(&state_path, &format!("{h}\nrunning\n"));
                    current = Some((h, child));
                }
                Err(e) => {
                    tracing::warn!("slot {}: cannot start: {e}", slot);
                    let _ = write_atomic(&state_path, &format!("{h}\nexited 127\n"));
                    done = Some(h);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}
