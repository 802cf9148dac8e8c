//! What the integration tests share.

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
