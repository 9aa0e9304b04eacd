//! `flowret bench flow`: accuracy and speed of flowret's DIS presets beside OpenCV's DIS presets
//! (the peer script `scripts/peers/dis_flow_eval.py`), on the same ground-truth pairs resized to the same sizes,
//! in the same run. Speed is timed on the estimator alone on both sides, on one thread and on
//! two: two peer processes side by side (the peer script pins OpenCV to one thread), and two
//! flowret workers side by side the same way, each timing every pair itself, their rates
//! added. (Splitting the few pairs between two threads instead measured the pairs' unequal
//! costs as much as the estimator: 1.25 - 1.9x the one-thread rate where the two workers make
//! about 2x.)

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::Serialize;

use super::BenchError;
use crate::flow::color::ColorMode;
use crate::flow::dis::Preset;
use crate::flow::eval::evaluate;

/// Options of the flow benchmark.
#[derive(Debug, Clone)]
pub struct FlowBenchOptions {
    /// Folder of ground-truth pairs (FlyingChairs or mmflow naming).
    pub pairs: PathBuf,
    /// Sizes to resize the pairs to, (width, height).
    pub sizes: Vec<(u32, u32)>,
    /// The peer script and the Python that runs it; `None` skips the peer.
    pub peer: Option<(String, PathBuf)>,
    /// Timed repetitions (best taken), on both sides.
    pub repeat: usize,
}

/// One estimator setting at one size.
#[derive(Debug, Clone, Serialize)]
pub struct FlowBenchRow {
    pub estimator: String,
    pub preset: String,
    pub width: u32,
    pub height: u32,
    pub mean_epe: Option<f64>,
    pub pairs_per_s_1_thread: f64,
    pub pairs_per_s_2_threads: f64,
}

/// A flowret preset against the peer preset that just matches its accuracy.
#[derive(Debug, Clone, Serialize)]
pub struct FlowBenchMatch {
    pub width: u32,
    pub height: u32,
    pub flowret_preset: String,
    pub flowret_epe: f64,
    /// `None` when every peer preset is more accurate.
    pub peer_preset: Option<String>,
    pub peer_epe: Option<f64>,
    /// flowret's pairs per second over the peer's, one thread.
    pub speed_ratio_1_thread: Option<f64>,
    /// The same with two threads (two peer processes).
    pub speed_ratio_2_threads: Option<f64>,
}

/// The benchmark's figures.
#[derive(Debug, Clone, Serialize)]
pub struct FlowBenchReport {
    pub pairs_dir: String,
    pub pairs: usize,
    pub rows: Vec<FlowBenchRow>,
    pub matches: Vec<FlowBenchMatch>,
}

/// The peer's presets.
pub const PEER_PRESETS: [&str; 3] = ["ultrafast", "fast", "medium"];

fn peer_run(
    python: &str,
    script: &Path,
    pairs: &Path,
    (w, h): (u32, u32),
    preset: &str,
    repeat: usize,
    processes: usize,
) -> Result<(Option<f64>, f64), BenchError> {
    let spawn = || {
        Command::new(python)
            .arg(script)
            .arg("--pairs")
            .arg(pairs)
            .args(["--size", &format!("{w}x{h}"), "--preset", preset])
            .args(["--repeat", &repeat.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| BenchError::Failed(format!("{python} {}: {e}", script.display())))
    };
    let children = (0..processes)
        .map(|_| spawn())
        .collect::<Result<Vec<_>, _>>()?;
    let (mut epe, mut rate) = (None, 0.0);
    for c in children {
        let out = c
            .wait_with_output()
            .map_err(|e| BenchError::Failed(format!("{}: {e}", script.display())))?;
        if !out.status.success() {
            return Err(BenchError::Failed(format!(
                "{} --preset {preset} failed: {}",
                script.display(),
                String::from_utf8_lossy(&out.stderr)
            )));
        }
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).map_err(|e| {
            BenchError::Failed(format!("{}: output is not JSON: {e}", script.display()))
        })?;
        epe = v["mean_epe"].as_f64();
        rate += v["pairs_per_s"].as_f64().unwrap_or(0.0);
    }
    Ok((epe, rate))
}

/// Pairs per second of two one-thread workers running side by side, each over every pair: the
/// peer's two-process measurement, in threads.
fn side_by_side(
    dis: &crate::flow::dis::Dis,
    pairs: &Path,
    size: (u32, u32),
    repeat: usize,
) -> Result<f64, BenchError> {
    let rates = std::thread::scope(|s| {
        let workers: Vec<_> = (0..2)
            .map(|_| s.spawn(|| evaluate(dis, pairs, Some(size), ColorMode::Luma, 1, repeat)))
            .collect();
        workers
            .into_iter()
            .map(|w| match w.join() {
                Ok(r) => r
                    .map(|r| r.pairs_per_s)
                    .map_err(|e| BenchError::Failed(e.to_string())),
                Err(_) => Err(BenchError::Failed("a flow worker panicked".into())),
            })
            .collect::<Result<Vec<f64>, _>>()
    })?;
    Ok(rates.iter().sum())
}

/// Runs the benchmark.
pub fn run(o: &FlowBenchOptions) -> Result<FlowBenchReport, BenchError> {
    let mut rows = Vec::new();
    let mut pairs = 0;
    // One untimed pass first, so the first timed row does not pay for cold caches and clocks.
    if let Some(&size) = o.sizes.first() {
        evaluate(
            &Preset::Fast.dis(),
            &o.pairs,
            Some(size),
            ColorMode::Luma,
            1,
            o.repeat,
        )
        .map_err(|e| BenchError::Failed(e.to_string()))?;
    }
    for &(w, h) in &o.sizes {
        for preset in Preset::ALL {
            let dis = preset.dis();
            let one = evaluate(&dis, &o.pairs, Some((w, h)), ColorMode::Luma, 1, o.repeat)
                .map_err(|e| BenchError::Failed(e.to_string()))?;
            let two = side_by_side(&dis, &o.pairs, (w, h), o.repeat)?;
            pairs = one.pairs;
            rows.push(FlowBenchRow {
                estimator: "flowret DIS".into(),
                preset: preset.name().into(),
                width: w,
                height: h,
                mean_epe: one.mean_epe,
                pairs_per_s_1_thread: one.pairs_per_s,
                pairs_per_s_2_threads: two,
            });
        }
        if let Some((python, script)) = &o.peer {
            for preset in PEER_PRESETS {
                let (epe, one) = peer_run(python, script, &o.pairs, (w, h), preset, o.repeat, 1)?;
                let (_, two) = peer_run(python, script, &o.pairs, (w, h), preset, o.repeat, 2)?;
                rows.push(FlowBenchRow {
                    estimator: "OpenCV DIS".into(),
                    preset: preset.into(),
                    width: w,
                    height: h,
                    mean_epe: epe,
                    pairs_per_s_1_thread: one,
                    pairs_per_s_2_threads: two,
                });
            }
        }
    }
    let matches = matches(&rows);
    Ok(FlowBenchReport {
        pairs_dir: o.pairs.display().to_string(),
        pairs,
        rows,
        matches,
    })
}

/// For each flowret row, the peer row of the same size closest in accuracy among those whose
/// EPE is equal or worse (the peer setting that just matches it).
fn matches(rows: &[FlowBenchRow]) -> Vec<FlowBenchMatch> {
    let ours = rows.iter().filter(|r| r.estimator.starts_with("flowret"));
    ours.filter_map(|r| {
        let epe = r.mean_epe?;
        let peer = rows
            .iter()
            .filter(|p| {
                !p.estimator.starts_with("flowret") && (p.width, p.height) == (r.width, r.height)
            })
            .filter(|p| p.mean_epe.is_some_and(|e| e >= epe))
            .min_by(|a, b| {
                a.mean_epe
                    .unwrap_or(f64::INFINITY)
                    .total_cmp(&b.mean_epe.unwrap_or(f64::INFINITY))
            });
        Some(FlowBenchMatch {
            width: r.width,
            height: r.height,
            flowret_preset: r.preset.clone(),
            flowret_epe: epe,
            peer_preset: peer.map(|p| p.preset.clone()),
            peer_epe: peer.and_then(|p| p.mean_epe),
            speed_ratio_1_thread: peer.map(|p| r.pairs_per_s_1_thread / p.pairs_per_s_1_thread),
            speed_ratio_2_threads: peer.map(|p| r.pairs_per_s_2_threads / p.pairs_per_s_2_threads),
        })
    })
    .collect()
}

/// The report as a table for people.
pub fn format(r: &FlowBenchReport) -> String {
    let mut out = format!("{} pairs from {}\n", r.pairs, r.pairs_dir);
    out.push_str(&format!(
        "{:<12} {:<10} {:>9} {:>9} {:>14} {:>14}\n",
        "estimator", "preset", "size", "EPE px", "pairs/s 1 thr", "pairs/s 2 thr"
    ));
    for row in &r.rows {
        out.push_str(&format!(
            "{:<12} {:<10} {:>9} {:>9} {:>14.1} {:>14.1}\n",
            row.estimator,
            row.preset,
            format!("{}x{}", row.width, row.height),
            row.mean_epe
                .map(|e| format!("{e:.3}"))
                .unwrap_or("-".into()),
            row.pairs_per_s_1_thread,
            row.pairs_per_s_2_threads
        ));
    }
    out.push_str("\nflowret preset vs the closest OpenCV preset of equal or worse EPE:\n");
    for m in &r.matches {
        match (
            &m.peer_preset,
            m.speed_ratio_1_thread,
            m.speed_ratio_2_threads,
        ) {
            (Some(p), Some(r1), Some(r2)) => out.push_str(&format!(
                "  {}x{} {:<9} EPE {:.3} vs {:<9} EPE {:.3}: speed {:.2}x (1 thread), {:.2}x (2)\n",
                m.width,
                m.height,
                m.flowret_preset,
                m.flowret_epe,
                p,
                m.peer_epe.unwrap_or(f64::NAN),
                r1,
                r2
            )),
            _ => out.push_str(&format!(
                "  {}x{} {:<9} EPE {:.3}: every OpenCV preset is more accurate\n",
                m.width, m.height, m.flowret_preset, m.flowret_epe
            )),
        }
    }
    out
}
