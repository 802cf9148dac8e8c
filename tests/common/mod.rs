//! What the integration tests share (each uses some of it).

#![allow(dead_code)]

/// A fresh scratch folder for one test, removed when the test passes and
/// kept (its path printed) when it fails, for a look at its logs. A test
/// declares it before the processes that write in it, so that they are
/// dropped, and stopped, first.
pub struct Scratch(std::path::PathBuf);

impl Scratch {
    /// `$TMPDIR/mqmt-NAME-PID`, emptied.
    pub fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("mqmt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a scratch folder");
        Scratch(dir)
    }
}

impl std::ops::Deref for Scratch {
    type Target = std::path::Path;

    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for Scratch {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for a look: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// The processes running now whose arguments satisfy `which`: each one's
/// pid and arguments.
pub fn processes(which: impl Fn(&[String]) -> bool) -> Vec<(i32, Vec<String>)> {
    let mut found = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return found;
    };
    for entry in dir.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if which(&args) {
            found.push((pid, args));
        }
    }
    found
}

/// The job id `mqmt submit` prints alone on its last line.
pub fn job_id(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .last()
        .unwrap_or_default()
        .to_string()
}

/// A `mqmt serve` with no workers (its jobs stay queued) on a free
/// loopback port, its data in a fresh folder; killed, and the folder
/// removed, on drop.
pub struct BareServe {
    child: std::process::Child,
    dir: std::path::PathBuf,
    /// `http://127.0.0.1:PORT`.
    pub url: String,
}

impl BareServe {
    /// Starts one for `bin` (the `mqmt` binary), named `name`.
    pub fn start(bin: &str, name: &str) -> BareServe {
        use std::time::{Duration, Instant};
        let dir = std::env::temp_dir().join(format!("mqmt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a scratch folder");
        let ready = dir.join("addr");
        let child = std::process::Command::new(bin)
            .args(["serve", "--listen", "127.0.0.1:0", "--local-workers", "0"])
            .arg("--data")
            .arg(dir.join("data"))
            .arg("--ready-file")
            .arg(&ready)
            .env_remove("MQMT_TOKEN")
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(dir.join("serve.log")).expect("a log"))
            .spawn()
            .expect("mqmt serve starts");
        let mut serve = BareServe {
            child,
            dir,
            url: String::new(),
        };
        let start = Instant::now();
        loop {
            // Written whole (by a rename) once the server listens.
            if let Ok(a) = std::fs::read_to_string(&ready)
                && !a.is_empty()
            {
                serve.url = format!("http://{}", a.trim());
                return serve;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "no server");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for BareServe {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A `/proc/PID/status` field (`pid` a number or `self`): its first
/// word, e.g. `VmRSS` in kB or `Uid`'s real id.
pub fn proc_status(pid: &str, key: &str) -> Option<String> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next())
        .map(str::to_string)
}

/// A `/proc/PID/status` memory field (`VmRSS`, `VmHWM`) in MiB.
pub fn proc_mib(pid: &str, key: &str) -> f64 {
    proc_status(pid, key)
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Whether this process runs as root.
pub fn is_root() -> bool {
    proc_status("self", "Uid").as_deref() == Some("0")
}

/// The updates of the checkpoint a worker's event line says the job went
/// on from ("…; going on from the checkpoint at N env steps and U updates
/// (d/m)"): `Some(U)`, `Some(0)` for "the start", `None` for anything
/// else.
pub fn went_on_from(line: &str) -> Option<u64> {
    let from = line.split("; going on from ").nth(1)?;
    if from.starts_with("the start") {
        return Some(0);
    }
    from.split(" env steps and ")
        .nth(1)?
        .split(' ')
        .next()?
        .parse()
        .ok()
}

/// Sends `signal` (`-9`, `-TERM`) to process `pid` with `kill`; whether it
/// was delivered (the process may have gone already).
pub fn signal(pid: impl std::fmt::Display, signal: &str) -> bool {
    std::process::Command::new("kill")
        .args([signal, &pid.to_string()])
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Checks a run folder's TensorBoard event files against its metrics CSVs
/// with TensorBoard's own reader (`tests/py/tb_check.py`; `.ci/run`
/// installs the `tensorboard` package). `phases` pairs each phase with its
/// CSV; with `prefix` the events may stop short of the CSV's last row.
/// Returns what the script printed.
pub fn tensorboard_agrees(
    dir: &std::path::Path,
    phases: &[(&str, &std::path::Path)],
    prefix: bool,
) -> String {
    let mut cmd = std::process::Command::new("python3");
    cmd.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/tb_check.py"))
        .arg(dir);
    for (phase, csv) in phases {
        cmd.arg(format!("{phase}={}", csv.display()));
    }
    if prefix {
        cmd.arg("--prefix");
    }
    let out = cmd
        .output()
        .expect("python3 with tensorboard (.ci/run installs it)");
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "TensorBoard's reader disagrees: {said}"
    );
    said
}
