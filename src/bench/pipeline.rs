//! `flowret bench pipeline`: every stage of FlowRetrieval through the job engine, as a user
//! runs them (one `flowret` process per command), on a generated peg-world prior of about N
//! frames, with each stage's wall time, CPU time, peak resident memory (of that stage's own
//! process, from the kernel's accounting of the child), frames per second and the bytes per
//! frame of every table it wrote.
//!
//! Run at several sizes, it checks what must hold as the data grow: the per-frame cost of
//! every stage and its peak memory stay within fixed factors of the smallest run's, and no
//! stage's memory reaches [`MEMORY_LIMIT_BYTES`].

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use serde::Serialize;

use super::{io, BenchError};

/// Mean frames of a peg-world prior episode (measured: 102,673 frames over 3,000 demos, and
/// 14,066 over 410 at full scale), used to size the demo counts for a frame budget.
const PEG_WORLD_FRAMES_PER_EPISODE: f64 = 34.3;
/// Prior frames per TFRecord shard: one ingest and one flow unit each, so a unit's work and
/// memory stay the same whatever N is.
const FRAMES_PER_SHARD: f64 = 12_500.0;
/// Target demos: the paper's ~10.
const TARGET_DEMOS: usize = 10;
/// Largest growth of a stage's per-frame cost from the smallest run to the largest.
pub const MAX_PER_FRAME_GROWTH: f64 = 1.25;
/// Largest growth of a stage's peak memory from the smallest run to the largest.
pub const MAX_MEMORY_GROWTH: f64 = 1.5;
/// Peak memory no stage may reach (8 GiB: a third of this 24 GiB machine, and what a
/// cluster worker is commonly given per task).
pub const MEMORY_LIMIT_BYTES: u64 = 8 << 30;
/// Frame gap of the demo pipeline (peg world moves ~5% of the frame per step; see
/// `pipelines/demo.toml`).
const PEG_WORLD_K: usize = 2;

/// Options of the pipeline benchmark.
#[derive(Debug, Clone)]
pub struct PipelineBenchOptions {
    /// Prior sizes to run, in frames (about; the demos are whole episodes).
    pub frames: Vec<u64>,
    /// Folder the roots are made under (one sub-folder per size, emptied first).
    pub root: PathBuf,
    /// Keep each size's root afterwards (default: removed once measured).
    pub keep: bool,
    /// Training steps of the motion VAE (a fixed budget, whatever N).
    pub vae_steps: u64,
    /// Worker threads of each stage (`None`: every core).
    pub threads: Option<usize>,
}

/// One stage at one size.
#[derive(Debug, Clone, Serialize)]
pub struct StageRow {
    pub stage: String,
    /// The commands it ran (more than one for ingest: target and prior).
    pub commands: Vec<String>,
    /// Wall time from start until its outputs are on disk (a `sync` after it exits).
    pub wall_seconds: f64,
    pub cpu_seconds: f64,
    /// Frames the stage processed (the whole prior and target, or the manifest's for the
    /// policy samples; train-vae reads a fixed budget of rows whatever N).
    pub frames: u64,
    pub frames_per_s: f64,
    /// Wall seconds per million frames of the whole dataset, the figure compared across
    /// sizes.
    pub seconds_per_million_frames: f64,
    /// Largest peak resident memory of the stage's processes.
    pub peak_rss_bytes: u64,
    /// Bytes per frame of the dataset of each table the stage wrote.
    pub tables: Vec<TableBytes>,
}

/// On-disk size of one table.
#[derive(Debug, Clone, Serialize)]
pub struct TableBytes {
    pub table: String,
    pub bytes: u64,
    pub bytes_per_frame: f64,
}

/// One size's run.
#[derive(Debug, Clone, Serialize)]
pub struct SizeRun {
    pub requested_frames: u64,
    /// Prior and target frames generated.
    pub frames: u64,
    pub episodes: u64,
    pub prior_shards: usize,
    pub stages: Vec<StageRow>,
}

/// One check of the largest run against the smallest.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub stage: String,
    pub what: String,
    pub value: f64,
    pub limit: f64,
    pub holds: bool,
}

/// The benchmark's figures.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineBenchReport {
    pub threads: usize,
    pub vae_steps: u64,
    pub runs: Vec<SizeRun>,
    /// Empty with one size.
    pub checks: Vec<Check>,
    pub all_hold: bool,
    /// What grows with N and is held in memory, by design.
    pub held_in_memory: Vec<String>,
}

/// What the kernel accounted to one finished child.
struct ChildUsage {
    cpu_seconds: f64,
    peak_rss_bytes: u64,
}

/// Waits for `pid` and returns its exit status and resource usage (`wait4`: the child's own
/// CPU time and high-water resident set, exact, with no sampling).
fn wait_with_usage(pid: u32) -> Result<(i32, ChildUsage), BenchError> {
    let mut status: libc::c_int = 0;
    // SAFETY: `rusage` is plain old data that wait4 fills; zeroed is a valid value of it.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `pid` is our own unreaped child; the pointers are to live locals.
    let r = unsafe { libc::wait4(pid as libc::pid_t, &mut status, 0, &mut usage) };
    if r < 0 {
        return Err(BenchError::Io {
            what: format!("waiting for process {pid}"),
            source: std::io::Error::last_os_error(),
        });
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    Ok((
        code,
        ChildUsage {
            cpu_seconds: secs(usage.ru_utime) + secs(usage.ru_stime),
            // Linux reports ru_maxrss in KiB.
            peak_rss_bytes: usage.ru_maxrss as u64 * 1024,
        },
    ))
}

/// Writes every dirty page of the machine to disk and waits for it (`sync(2)`).
fn flush_to_disk() {
    // SAFETY: sync takes no arguments and cannot fail.
    unsafe { libc::sync() }
}

struct Ran {
    seconds: f64,
    usage: ChildUsage,
    stdout: String,
}

/// Runs `exe args...` to completion, its output to files under `logs`.
fn run_flowret(exe: &Path, args: &[String], logs: &Path, name: &str) -> Result<Ran, BenchError> {
    std::fs::create_dir_all(logs).map_err(io(logs.display().to_string()))?;
    let out_path = logs.join(format!("{name}.stdout"));
    let err_path = logs.join(format!("{name}.stderr"));
    let out = std::fs::File::create(&out_path).map_err(io(out_path.display().to_string()))?;
    let err = std::fs::File::create(&err_path).map_err(io(err_path.display().to_string()))?;
    // Whatever an earlier stage left unwritten is flushed before the clock starts, and this
    // stage's own write-back is inside its time: a stage whose output fits the page cache
    // would otherwise hand its disk writes to the next stage, and a small run would look
    // cheaper per frame than a large one for that alone.
    flush_to_disk();
    let t = Instant::now();
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .map_err(io(format!("starting {} {}", exe.display(), args.join(" "))))?;
    let (code, usage) = wait_with_usage(child.id())?;
    // The child is reaped; `Child` has nothing left to wait for.
    drop(child);
    flush_to_disk();
    let seconds = t.elapsed().as_secs_f64();
    let stdout = std::fs::read_to_string(&out_path).unwrap_or_default();
    if code != 0 {
        let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
        return Err(BenchError::Failed(format!(
            "flowret {} exited with {code}: {}",
            args.join(" "),
            stderr.trim_end()
        )));
    }
    Ok(Ran {
        seconds,
        usage,
        stdout,
    })
}

fn json_u64(stdout: &str, key: &str) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).ok()?;
    v.get(key)?.as_u64()
}

/// Demo counts for a prior of about `frames` frames, half useful, half adversarial.
fn demo_counts(frames: u64) -> (usize, usize, usize) {
    let prior_demos = (frames as f64 / PEG_WORLD_FRAMES_PER_EPISODE)
        .round()
        .max(2.0) as usize;
    let useful = prior_demos / 2;
    let shards = (frames as f64 / FRAMES_PER_SHARD).ceil().max(1.0) as usize;
    (useful, prior_demos - useful, shards)
}

fn run_size(
    exe: &Path,
    o: &PipelineBenchOptions,
    requested: u64,
    threads: usize,
) -> Result<SizeRun, BenchError> {
    let root = o.root.join(format!("frames-{requested}"));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).map_err(io(root.display().to_string()))?;
    let logs = root.join("_bench_logs");
    let source = root.join("_source");
    let r = root.display().to_string();
    let t = threads.to_string();
    let (useful, adversarial, shards) = demo_counts(requested);
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<String>>();

    let mut stages = Vec::new();
    // Each stage: its commands, and the tables whose folders it writes.
    let generate = vec![s(&[
        "demo-data",
        "--out",
        &source.display().to_string(),
        "--seed",
        "0",
        "--target",
        &TARGET_DEMOS.to_string(),
        "--useful",
        &useful.to_string(),
        "--adversarial",
        &adversarial.to_string(),
        "--prior-shards",
        &shards.to_string(),
    ])];
    let ingest = vec![
        s(&[
            "ingest",
            "--root",
            &r,
            "--dataset",
            "target",
            "--format",
            "rlds",
            &source.join("peg_world_target/1.0.0").display().to_string(),
            "--threads",
            &t,
            "--json",
        ]),
        s(&[
            "ingest",
            "--root",
            &r,
            "--dataset",
            "prior",
            "--format",
            "rlds",
            &source.join("peg_world_prior/1.0.0").display().to_string(),
            "--threads",
            &t,
            "--json",
        ]),
    ];
    let flow = vec![s(&[
        "flow",
        "--root",
        &r,
        "--k",
        &PEG_WORLD_K.to_string(),
        "--threads",
        &t,
        "--json",
    ])];
    let train = vec![s(&[
        "train-vae",
        "--root",
        &r,
        "--steps",
        &o.vae_steps.to_string(),
        "--batch",
        "32",
        "--lr",
        "1e-3",
        "--checkpoint-every",
        "50",
        "--eval-every",
        "50",
        "--threads",
        &t,
        "--json",
    ])];
    let embed = vec![s(&["embed", "--root", &r, "--threads", &t, "--json"])];
    let retrieve = vec![s(&[
        "retrieve",
        "--root",
        &r,
        "--target",
        "target",
        "--prior",
        "prior",
        "--delta",
        "0.35",
        "--method",
        "flow",
        "--threads",
        &t,
        "--json",
    ])];
    // The policy stage's sample preparation (the training itself has a fixed budget whatever
    // N), with train-policy's default sample flags.
    let samples = vec![s(&[
        "policy-samples",
        "--root",
        &r,
        "--manifest",
        "flow-top-delta-target",
        "--threads",
        &t,
        "--json",
    ])];
    let plan: Vec<(&str, Vec<Vec<String>>, Vec<&str>)> = vec![
        ("demo-data", generate, vec!["_source"]),
        ("ingest", ingest, vec!["frames", "episodes"]),
        ("flow", flow, vec!["flows"]),
        ("train-vae", train, vec!["models", "vae_loss"]),
        ("embed", embed, vec!["embeddings"]),
        ("retrieve", retrieve, vec!["retrievals"]),
        ("policy-samples", samples, vec!["policy_samples"]),
    ];
    let mut frames = 0u64;
    let mut episodes = 0u64;
    let mut manifest_frames = 0u64;
    for (stage, commands, tables) in plan {
        let (mut wall, mut cpu, mut peak) = (0.0, 0.0, 0u64);
        for (i, args) in commands.iter().enumerate() {
            let ran = run_flowret(exe, args, &logs, &format!("{stage}-{i}"))?;
            wall += ran.seconds;
            cpu += ran.usage.cpu_seconds;
            peak = peak.max(ran.usage.peak_rss_bytes);
            if stage == "demo-data" {
                frames = json_u64(&ran.stdout, "frames").unwrap_or(0);
                episodes = json_u64(&ran.stdout, "episodes").unwrap_or(0);
            }
        }
        if stage == "retrieve" {
            manifest_frames = manifest_rows(&root).unwrap_or(0);
        }
        let stage_frames = match stage {
            "policy-samples" => manifest_frames,
            "train-vae" => o.vae_steps * 32,
            _ => frames,
        };
        let tables = tables
            .iter()
            .map(|name| {
                let bytes = super::dir_bytes(&root.join(name));
                TableBytes {
                    table: name.to_string(),
                    bytes,
                    bytes_per_frame: bytes as f64 / frames.max(1) as f64,
                }
            })
            .collect();
        stages.push(StageRow {
            stage: stage.to_string(),
            commands: commands.iter().map(|c| c.join(" ")).collect(),
            wall_seconds: wall,
            cpu_seconds: cpu,
            frames: stage_frames,
            frames_per_s: stage_frames as f64 / wall.max(1e-9),
            seconds_per_million_frames: wall / (frames.max(1) as f64 / 1e6),
            peak_rss_bytes: peak,
            tables,
        });
    }
    if !o.keep {
        let _ = std::fs::remove_dir_all(&root);
    }
    Ok(SizeRun {
        requested_frames: requested,
        frames,
        episodes,
        prior_shards: shards,
        stages,
    })
}

/// Rows of the retrieval manifest (target and retrieved), from its summary.
fn manifest_rows(root: &Path) -> Option<u64> {
    let text =
        std::fs::read_to_string(root.join("retrievals/flow-top-delta-target/summary.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(v.get("n_target")?.as_u64()? + v.get("retrieved")?.as_u64()?)
}

/// The checks of the largest run against the smallest.
fn checks(runs: &[SizeRun]) -> Vec<Check> {
    let (Some(small), Some(large)) = (runs.first(), runs.last()) else {
        return vec![];
    };
    let mut out = Vec::new();
    for l in &large.stages {
        out.push(Check {
            stage: l.stage.clone(),
            what: format!("peak memory under {} GiB", MEMORY_LIMIT_BYTES >> 30),
            value: l.peak_rss_bytes as f64 / (1u64 << 30) as f64,
            limit: (MEMORY_LIMIT_BYTES >> 30) as f64,
            holds: l.peak_rss_bytes < MEMORY_LIMIT_BYTES,
        });
        if runs.len() < 2 {
            continue;
        }
        let Some(s) = small.stages.iter().find(|s| s.stage == l.stage) else {
            continue;
        };
        let cost = l.seconds_per_million_frames / s.seconds_per_million_frames.max(1e-12);
        out.push(Check {
            stage: l.stage.clone(),
            what: "per-frame cost, largest over smallest".into(),
            value: cost,
            limit: MAX_PER_FRAME_GROWTH,
            holds: cost <= MAX_PER_FRAME_GROWTH,
        });
        let mem = l.peak_rss_bytes as f64 / (s.peak_rss_bytes.max(1)) as f64;
        out.push(Check {
            stage: l.stage.clone(),
            what: "peak memory, largest over smallest".into(),
            value: mem,
            limit: MAX_MEMORY_GROWTH,
            holds: mem <= MAX_MEMORY_GROWTH,
        });
    }
    out
}

/// Runs every size in order, smallest first.
pub fn run(exe: &Path, o: &PipelineBenchOptions) -> Result<PipelineBenchReport, BenchError> {
    if o.frames.is_empty() {
        return Err(BenchError::Failed(
            "--frames: give at least one size".into(),
        ));
    }
    let threads = o.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let mut sizes = o.frames.clone();
    sizes.sort_unstable();
    let mut runs = Vec::new();
    for n in sizes {
        runs.push(run_size(exe, o, n, threads)?);
    }
    let checks = checks(&runs);
    Ok(PipelineBenchReport {
        threads,
        vae_steps: o.vae_steps,
        all_hold: checks.iter().all(|c| c.holds),
        checks,
        runs,
        held_in_memory: vec![
            "the job plan: one entry per unit (source file), a few hundred bytes each".into(),
            "retrieve: the target set's embeddings (fixed by the target demos, not N)".into(),
        ],
    })
}

/// The report as tables: one row per stage and size, then the checks.
pub fn format(r: &PipelineBenchReport) -> String {
    let mut out = format!(
        "{:<10} {:<15} {:>9} {:>9} {:>11} {:>10} {:>9}  tables (bytes/frame)\n",
        "frames", "stage", "wall s", "cpu s", "frames/s", "s/1M fr", "peak MiB"
    );
    for run in &r.runs {
        for s in &run.stages {
            let tables: Vec<String> = s
                .tables
                .iter()
                .map(|t| format!("{} {:.0}", t.table, t.bytes_per_frame))
                .collect();
            out.push_str(&format!(
                "{:<10} {:<15} {:>9.1} {:>9.1} {:>11.0} {:>10.1} {:>9.0}  {}\n",
                run.frames,
                s.stage,
                s.wall_seconds,
                s.cpu_seconds,
                s.frames_per_s,
                s.seconds_per_million_frames,
                s.peak_rss_bytes as f64 / (1u64 << 20) as f64,
                tables.join(", ")
            ));
        }
    }
    if !r.checks.is_empty() {
        out.push_str("\ncheck                                        stage            value   limit  holds\n");
        for c in &r.checks {
            out.push_str(&format!(
                "{:<44} {:<15} {:>7.2} {:>7.2}  {}\n",
                c.what, c.stage, c.value, c.limit, c.holds
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_counts_scale_with_the_frame_budget() {
        let (u, a, shards) = demo_counts(100_000);
        assert_eq!(u + a, 2915);
        assert!(u.abs_diff(a) <= 1);
        assert_eq!(shards, 8);
        let (u, a, shards) = demo_counts(1_000_000);
        assert_eq!(u + a, 29_155);
        assert_eq!(shards, 80);
    }

    #[test]
    fn a_child_s_cpu_time_and_peak_memory_are_its_own() {
        let child = Command::new("sh")
            .args(["-c", "exit 3"])
            .spawn()
            .expect("sh");
        let (code, usage) = wait_with_usage(child.id()).expect("wait4");
        assert_eq!(code, 3);
        assert!(usage.peak_rss_bytes > 0);
        assert!(usage.cpu_seconds >= 0.0);
    }
}
