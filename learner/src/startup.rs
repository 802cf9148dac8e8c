//! Settings a process reads only at start-up (candle's thread count,
//! glibc's allocator), given by starting the process again with them.

use std::os::unix::process::CommandExt;

/// One compute thread: mqmt's parallelism is its processes (actors,
/// learner, shards, `lpopl --workers`), and its matrices are small, so
/// candle's threads cost more than they bring (CHANGELOG.md: one compute
/// thread). candle reads it on every call.
pub const ONE_COMPUTE_THREAD: (&str, &str) = ("RAYON_NUM_THREADS", "1");

/// Starts this process again (`exec`: the same pid and arguments) with
/// each of `vars` that is not set already, so that a setting read at
/// start-up takes effect. Returns `None` at once when every one is set;
/// otherwise it returns only if the process could not be started again,
/// with the reason.
pub fn restart_with_defaults(vars: &[(&str, &str)]) -> Option<std::io::Error> {
    let unset: Vec<_> = vars
        .iter()
        .filter(|(name, _)| std::env::var_os(name).is_none())
        .collect();
    if unset.is_empty() {
        return None;
    }
    let exe = match std::env::current_exe() {
        Ok(exe) => exe,
        Err(e) => return Some(e),
    };
    let mut cmd = std::process::Command::new(exe);
    cmd.args(std::env::args_os().skip(1));
    for (name, value) in unset {
        cmd.env(name, value);
    }
    Some(cmd.exec())
}
