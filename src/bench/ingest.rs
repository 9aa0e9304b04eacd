//! `flowret bench ingest`: ingest throughput on a generated RLDS set beside `cat` of the same
//! files to /dev/null, in the same run, with the ingest process's peak memory.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{io, BenchError};
use crate::sources::synth::{self, SynthOptions};

/// Options of the ingest benchmark.
#[derive(Debug, Clone)]
pub struct IngestBenchOptions {
    /// Where the generated dataset lives (reused when it already matches).
    pub data_dir: PathBuf,
    /// Where the benchmark's dataset root is created (emptied first).
    pub root_dir: PathBuf,
    /// Target size of the generated set in MiB.
    pub size_mib: u64,
    pub shards: usize,
    pub steps_per_episode: usize,
    /// Ingest worker threads; `None` for every core.
    pub threads: Option<usize>,
}

/// The benchmark's figures.
#[derive(Debug, Clone, Serialize)]
pub struct IngestBenchReport {
    pub files: usize,
    pub input_bytes: u64,
    pub episodes: u64,
    pub frames: u64,
    pub threads: usize,
    pub cat_seconds: f64,
    pub cat_mib_per_s: f64,
    pub ingest_seconds: f64,
    pub ingest_mib_per_s: f64,
    pub frames_per_s: f64,
    /// Ingest throughput divided by `cat`'s.
    pub ratio_vs_cat: f64,
    /// Peak resident memory of the ingest process.
    pub peak_rss_mib: f64,
    pub output_bytes: u64,
    /// The same with the page cache dropped before each side (`null` where not permitted).
    pub cold: Option<ColdFigures>,
}

const MIB: f64 = (1u64 << 20) as f64;
/// How often the ingest process's peak memory is sampled.
const RSS_POLL: Duration = Duration::from_millis(20);

fn shard_paths(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.to_string_lossy().contains(".tfrecord-"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Peak resident set (VmHWM) of a process, in KiB.
fn vm_hwm_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn time_cat(files: &[PathBuf]) -> Result<f64, BenchError> {
    let t = Instant::now();
    let status = Command::new("cat")
        .args(files)
        .stdout(Stdio::null())
        .status()
        .map_err(io("running cat"))?;
    if !status.success() {
        return Err(BenchError::Failed(format!("cat exited with {status}")));
    }
    Ok(t.elapsed().as_secs_f64())
}

/// Generates (or reuses) the set, times `cat` and `flowret ingest` on it, and reports both.
pub fn run(exe: &Path, o: &IngestBenchOptions) -> Result<IngestBenchReport, BenchError> {
    // Size the set: one episode's bytes, measured by writing one.
    let probe_dir = o.data_dir.with_extension("probe");
    let probe = SynthOptions {
        shards: 1,
        episodes_per_shard: 1,
        steps_per_episode: o.steps_per_episode,
        ..SynthOptions::default()
    };
    let probe_files = synth::write_rlds(&probe_dir, &probe)?;
    let episode_bytes = std::fs::metadata(&probe_files[0])
        .map_err(io("probe shard"))?
        .len()
        .max(1);
    let _ = std::fs::remove_dir_all(&probe_dir);
    let total_episodes = ((o.size_mib << 20) / episode_bytes).max(o.shards as u64) as usize;
    let per_shard = total_episodes.div_ceil(o.shards);
    let synth_opts = SynthOptions {
        shards: o.shards,
        episodes_per_shard: per_shard,
        steps_per_episode: o.steps_per_episode,
        ..SynthOptions::default()
    };
    let stamp = o.data_dir.join(".flowret-bench-params");
    let params = format!("{synth_opts:?}");
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(params.as_str()) {
        let _ = std::fs::remove_dir_all(&o.data_dir);
        synth::write_rlds(&o.data_dir, &synth_opts)?;
        std::fs::write(&stamp, &params).map_err(io("bench stamp"))?;
    }
    let files = shard_paths(&o.data_dir);
    let input_bytes: u64 = files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum();

    // Warm the page cache once so both sides read the same (cached) bytes, then time `cat`
    // before and after ingest and keep the faster, the stricter baseline.
    time_cat(&files)?;
    let cat_before = time_cat(&files)?;

    let threads = o.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let warm = time_ingest(exe, &o.root_dir, &o.data_dir, threads)?;
    let cat_after = time_cat(&files)?;
    let cat_seconds = cat_before.min(cat_after);
    let frames = warm.rows;
    let ingest_seconds = warm.seconds;
    // From disk: the page cache dropped before each side, where the OS lets us.
    let cold = if drop_caches() {
        let cat = time_cat(&files)?;
        drop_caches();
        let ingest = time_ingest(exe, &o.root_dir, &o.data_dir, threads)?;
        let mib = input_bytes as f64 / MIB;
        Some(ColdFigures {
            cat_mib_per_s: mib / cat,
            ingest_mib_per_s: mib / ingest.seconds,
            ratio_vs_cat: cat / ingest.seconds,
        })
    } else {
        None
    };
    let output_bytes: u64 = super::dir_bytes(&o.root_dir);
    let mib = input_bytes as f64 / MIB;
    Ok(IngestBenchReport {
        files: files.len(),
        input_bytes,
        episodes: (per_shard * o.shards) as u64,
        frames,
        threads,
        cat_seconds,
        cat_mib_per_s: mib / cat_seconds,
        ingest_seconds,
        ingest_mib_per_s: mib / ingest_seconds,
        frames_per_s: frames as f64 / ingest_seconds,
        ratio_vs_cat: cat_seconds / ingest_seconds,
        peak_rss_mib: warm.peak_kib as f64 / 1024.0,
        output_bytes,
        cold,
    })
}

/// Figures with the page cache dropped before each side.
#[derive(Debug, Clone, Serialize)]
pub struct ColdFigures {
    pub cat_mib_per_s: f64,
    pub ingest_mib_per_s: f64,
    pub ratio_vs_cat: f64,
}

/// Path of the kernel's page-cache drop switch.
const DROP_CACHES: &str = "/proc/sys/vm/drop_caches";

/// Flushes dirty pages and drops the page cache; false where not permitted.
fn drop_caches() -> bool {
    let synced = Command::new("sync")
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    synced && std::fs::write(DROP_CACHES, b"3").is_ok()
}

struct IngestRun {
    seconds: f64,
    rows: u64,
    peak_kib: u64,
}

/// Runs `flowret ingest` into an emptied root as a child process, sampling its peak memory.
fn time_ingest(
    exe: &Path,
    root: &Path,
    data: &Path,
    threads: usize,
) -> Result<IngestRun, BenchError> {
    let _ = std::fs::remove_dir_all(root);
    let t = Instant::now();
    let mut child = Command::new(exe)
        .args(["ingest", "--root"])
        .arg(root)
        .args([
            "--dataset",
            "bench",
            "--format",
            "rlds",
            "--mapping",
            "droid",
            "--json",
            "--threads",
            &threads.to_string(),
        ])
        .arg(data)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(io("starting flowret ingest"))?;
    let pid = child.id();
    let mut peak_kib = 0;
    loop {
        if let Some(k) = vm_hwm_kib(pid) {
            peak_kib = peak_kib.max(k);
        }
        if child
            .try_wait()
            .map_err(io("waiting for ingest"))?
            .is_some()
        {
            break;
        }
        std::thread::sleep(RSS_POLL);
    }
    let seconds = t.elapsed().as_secs_f64();
    let out = child.wait_with_output().map_err(io("ingest output"))?;
    if !out.status.success() {
        return Err(BenchError::Failed(format!(
            "ingest failed: {}",
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout)
        .map_err(|e| BenchError::Failed(format!("ingest --json output: {e}")))?;
    Ok(IngestRun {
        seconds,
        rows: summary["rows_written"].as_u64().unwrap_or(0),
        peak_kib,
    })
}
