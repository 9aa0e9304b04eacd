//! flowret's files and folders under the system's temporary directory, named after the process
//! that made them (`flowret-<kind>-<pid>-<rest>`), so that a run can remove what a killed run
//! left there: a retrieval's scratch folder (its `scored` table, its spilled sorts) or a file
//! staged for an object-store upload. Without that, every preempted worker of a large job
//! would leave its scratch behind for good.
//!
//! A process is taken for dead when `/proc/<pid>` does not exist or shows a zombie
//! ([`process_running`]): the check covers processes of this host's process namespace, which is
//! what shares a node's temporary directory (a Slurm node, a pod's own `/tmp`). A leftover whose
//! pid a live process has since taken stays until that process ends.

use std::path::{Path, PathBuf};
use std::sync::Once;

/// What every name made here starts with.
pub const TEMP_PREFIX: &str = "flowret-";

/// The name prefix of this process's temporary entries of `kind`: `flowret-<kind>-<pid>-`.
pub fn temp_prefix(kind: &str) -> String {
    format!("{TEMP_PREFIX}{kind}-{}-", std::process::id())
}

/// The process id in a temporary entry's name made by [`temp_prefix`], `None` for other names.
pub fn temp_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix(TEMP_PREFIX)?;
    let mut parts = rest.splitn(3, '-');
    let kind = parts.next()?;
    let pid = parts.next()?;
    // A name must go on past the pid (`-<rest>`), and its kind must be a word: so names such as
    // `flowret-peers-<hash>` (a bench's cached scripts, owned by no process) never match.
    parts.next()?;
    if kind.is_empty() || !kind.bytes().all(|b| b.is_ascii_lowercase()) {
        return None;
    }
    if pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Whether `pid` is a running process of this host (this process always is). A zombie (killed,
/// not yet reaped: in a container whose first process does not reap orphans that can last)
/// counts as dead, as it runs nothing. Also the check of [`super::Root::remove_dead_staging`].
pub fn process_running(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // `pid (comm) S ...`: the state is the first field after the command's closing parenthesis
    // (the command itself may hold spaces and parentheses).
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next());
    !matches!(state, Some('Z' | 'X'))
}

/// Longest host name kept (Linux's `HOST_NAME_MAX`).
const MAX_HOST_NAME: usize = 64;

/// This host's name (the kernel's, `/proc/sys/kernel/hostname`, beside the `/proc` the
/// liveness check reads), restricted to the characters a file name may hold anywhere
/// (`[A-Za-z0-9._-]`, others read as `_`): what tells a staged file this host wrote from one
/// another host wrote in a folder both see. `localhost` when it cannot be read.
pub fn host_name() -> &'static str {
    static NAME: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    NAME.get_or_init(|| {
        let raw = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        let name: String = raw
            .trim()
            .chars()
            .take(MAX_HOST_NAME)
            .map(|c| match c {
                'A'..='Z' | 'a'..='z' | '0'..='9' | '.' | '-' | '_' => c,
                _ => '_',
            })
            .collect();
        if name.is_empty() {
            "localhost".to_string()
        } else {
            name
        }
    })
}

/// Removes the entries of `dir` named by [`temp_prefix`] whose process no longer runs; returns
/// how many it removed. Entries it cannot remove are left (another user's, say).
pub fn remove_dead_in(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name.to_str().and_then(temp_pid) else {
            continue;
        };
        if process_running(pid) {
            continue;
        }
        let path = e.path();
        let gone = match e.file_type() {
            Ok(t) if t.is_dir() => std::fs::remove_dir_all(&path).is_ok(),
            Ok(_) => std::fs::remove_file(&path).is_ok(),
            Err(_) => false,
        };
        removed += usize::from(gone);
    }
    removed
}

static SWEEP: Once = Once::new();

/// Sweeps the system's temporary directory once per process ([`remove_dead_in`]), before this
/// process makes its first temporary entry.
pub fn remove_dead_once() {
    SWEEP.call_once(|| {
        remove_dead_in(&std::env::temp_dir());
    });
}

/// A path for this process's temporary file of `kind`, unique within the process by `n`
/// (`flowret-<kind>-<pid>-<n>` under the temporary directory); sweeps dead runs' entries first.
pub fn temp_file_path(kind: &str, n: u64) -> PathBuf {
    remove_dead_once();
    std::env::temp_dir().join(format!("{}{n}", temp_prefix(kind)))
}

/// A temporary folder of `kind`, removed when dropped (`flowret-<kind>-<pid>-<random>`); sweeps
/// dead runs' entries first.
pub fn temp_folder(kind: &str) -> std::io::Result<tempfile::TempDir> {
    remove_dead_once();
    tempfile::Builder::new()
        .prefix(&temp_prefix(kind))
        .tempdir()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_host_name_is_one_a_file_name_can_hold() {
        let host = host_name();
        assert!(!host.is_empty() && host.len() <= MAX_HOST_NAME);
        assert!(host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_')));
    }

    #[test]
    fn names_carry_their_pid_and_other_names_none() {
        let p = temp_prefix("retrieve");
        assert_eq!(temp_pid(&format!("{p}Ab12cd")), Some(std::process::id()));
        assert_eq!(temp_pid("flowret-stage-4306-2"), Some(4306));
        assert_eq!(temp_pid("flowret-retrieve-77-x"), Some(77));
        for other in [
            "flowret-peers-1ea97b635b16d28a",
            "flowret-stage-4306",
            "flowret--4306-2",
            "flowret-Stage-4306-2",
            "flowret-stage--2",
            "flowret-stage-12a-2",
            "flowret-faiss-12.npy",
            "tmp.IoxpegO15O",
        ] {
            assert_eq!(temp_pid(other), None, "{other}");
        }
    }

    #[test]
    fn a_running_process_is_alive_and_an_unreaped_one_is_not() {
        let mut running = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .unwrap();
        assert!(process_running(running.id()));
        running.kill().unwrap();
        // Killed and not yet waited for: a zombie until `wait` reaps it.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while process_running(running.id()) && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        assert!(!process_running(running.id()));
        running.wait().unwrap();
        assert!(!process_running(running.id()));
    }

    #[test]
    fn a_dead_process_entries_go_and_live_ones_and_others_stay() {
        let dir = tempfile::tempdir().unwrap();
        // A pid past the kernel's largest (2^22, `pid_max`'s ceiling on 64-bit Linux) never runs.
        let dead = 1u32 << 23;
        std::fs::create_dir_all(
            dir.path()
                .join(format!("flowret-retrieve-{dead}-Xy/scored")),
        )
        .unwrap();
        std::fs::write(
            dir.path()
                .join(format!("flowret-retrieve-{dead}-Xy/scored/a.parquet")),
            b"x",
        )
        .unwrap();
        std::fs::write(dir.path().join(format!("flowret-stage-{dead}-3")), b"x").unwrap();
        let mine = dir.path().join(format!("{}1", temp_prefix("stage")));
        std::fs::write(&mine, b"x").unwrap();
        let peers = dir.path().join("flowret-peers-1ea97b635b16d28a");
        std::fs::create_dir(&peers).unwrap();
        assert_eq!(remove_dead_in(dir.path()), 2);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(
            left,
            vec![
                "flowret-peers-1ea97b635b16d28a".to_string(),
                mine.file_name().unwrap().to_str().unwrap().to_string()
            ]
        );
    }
}
