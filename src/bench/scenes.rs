//! `flowret bench scenes`: how much of what FlowRetrieval retrieves is useful, per task phase,
//! on peg-world scenes flowret was not tuned on (fine textures, clutter, other light and
//! sensor noise, another camera), beside a simple flow baseline on the same frames in the same
//! run (`scripts/peers/flow_pca_baseline.py`: OpenCV's DIS at its medium preset, the field
//! area-resized to 32x32, PCA to 32 dimensions, nearest target, the same top delta).
//!
//! Per scene it writes the scenario (target, useful and adversarial demos; the useful ones in
//! the other environment's look), then runs `ingest`, `flow`, `train-vae`, `embed` and
//! `retrieve` as a user would, each a `flowret` process, and reads the shares from the
//! manifest joined to the frames' ground-truth labels.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::Serialize;

use super::{io, BenchError};
use crate::records::retrieval::AutoRule;
use crate::sim::look::Scene;

/// A further retrieval cut measured on each scene's root beside the main `--delta` (flowret's
/// rows only: the baseline runs at the main delta).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cut {
    /// `--delta D`.
    Share(f64),
    /// `--delta auto --auto-rule R`.
    Auto(AutoRule),
}

impl Cut {
    fn run_name(self) -> String {
        match self {
            Cut::Share(d) => format!("flow-delta-{d}"),
            Cut::Auto(r) => format!("flow-{}", r.name()),
        }
    }

    fn label(self) -> String {
        match self {
            Cut::Share(d) => format!("flowret, delta {d}"),
            Cut::Auto(r) => format!("flowret, auto {}", r.name()),
        }
    }

    fn args(self) -> Vec<String> {
        match self {
            Cut::Share(d) => vec!["--delta".into(), d.to_string()],
            Cut::Auto(r) => vec![
                "--delta".into(),
                "auto".into(),
                "--auto-rule".into(),
                r.name().into(),
            ],
        }
    }
}

impl std::str::FromStr for Cut {
    type Err = String;

    /// A share (`0.2`) or an automatic rule's name (`density-ratio`, `holdout`).
    fn from_str(s: &str) -> Result<Self, String> {
        if let Ok(d) = s.parse::<f64>() {
            return Ok(Cut::Share(d));
        }
        <AutoRule as crate::choice::Choice>::from_name(s)
            .map(Cut::Auto)
            .map_err(|_| format!("{s:?} is neither a share nor density-ratio / holdout"))
    }
}

/// Phases after the grasp: where the useful and the adversarial demos move differently.
const AFTER_GRASP: [&str; 2] = ["transport", "place"];

/// What to measure.
#[derive(Debug, Clone)]
pub struct ScenesBenchOptions {
    pub scenes: Vec<Scene>,
    /// Folder the scenes' roots are made under (one per scene, kept).
    pub root: PathBuf,
    pub target: usize,
    pub useful: usize,
    pub adversarial: usize,
    /// The flow's frame gap, for flowret and the baseline alike.
    pub k: u32,
    /// What of each picture flowret's flow stage sees (`flow --color`).
    pub color: crate::flow::color::ColorMode,
    pub delta: f64,
    /// Further cuts retrieved on each root (flowret's rows only).
    pub cuts: Vec<Cut>,
    pub vae_steps: u64,
    pub seed: u64,
    pub threads: Option<usize>,
    /// Python with numpy, pyarrow and opencv for the baseline.
    pub python: String,
    pub peer: PathBuf,
}

/// One method's retrieved set on one scene.
#[derive(Debug, Clone, Serialize)]
pub struct SceneRow {
    pub scene: String,
    pub method: String,
    pub retrieved: u64,
    pub useful_share: Option<f64>,
    /// Useful share of the retrieved frames in the transport and place phases.
    pub after_grasp: Option<f64>,
    pub by_phase: BTreeMap<String, Option<f64>>,
}

/// The measurement: two rows per scene (flowret, then the baseline).
#[derive(Debug, Clone, Serialize)]
pub struct ScenesBenchReport {
    pub k: u32,
    pub delta: f64,
    pub target: usize,
    pub useful: usize,
    pub adversarial: usize,
    pub rows: Vec<SceneRow>,
}

/// Runs `flowret args...`; its standard output, or an error with its standard error.
fn flowret(exe: &Path, args: &[String]) -> Result<String, BenchError> {
    let out = Command::new(exe)
        .args(args)
        .output()
        .map_err(io(format!("starting flowret {}", args.join(" "))))?;
    if !out.status.success() {
        return Err(BenchError::Failed(format!(
            "flowret {} exited with {}: {}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim_end()
        )));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The retrieved frames' useful share per phase of run `run`, from the manifest and the
/// frames' labels.
fn shares_sql(run: &str) -> String {
    format!(
        "SELECT f.\"steps/label_phase\" AS phase, count(*) AS n, \
avg(CASE WHEN f.\"steps/label_role\" = 'useful' THEN 1.0 ELSE 0.0 END) AS share \
FROM manifest m JOIN frames f ON f.dataset = m.dataset AND f.split = m.split \
AND f.episode_id = m.episode_id AND f.step = m.step \
WHERE m.role = 'retrieved' AND m.run = {} GROUP BY 1 ORDER BY 1",
        crate::sql::literal(run)
    )
}

fn flowret_row(
    exe: &Path,
    scene: Scene,
    root: &str,
    run: &str,
    method: String,
) -> Result<SceneRow, BenchError> {
    let text = flowret(
        exe,
        &[
            "sql".to_string(),
            "--root".into(),
            root.into(),
            "--format".into(),
            "json".into(),
            shares_sql(run),
        ],
    )?;
    let rows: Vec<serde_json::Value> = serde_json::from_str(text.trim())
        .map_err(|e| BenchError::Failed(format!("{root}: shares are not JSON: {e}: {text}")))?;
    let mut by_phase = BTreeMap::new();
    let (mut n, mut useful, mut n_after, mut useful_after) = (0.0, 0.0, 0.0, 0.0);
    for r in rows {
        let phase = r["phase"].as_str().unwrap_or("?").to_string();
        let (count, share) = (
            r["n"].as_f64().unwrap_or(0.0),
            r["share"].as_f64().unwrap_or(0.0),
        );
        n += count;
        useful += count * share;
        if AFTER_GRASP.contains(&phase.as_str()) {
            n_after += count;
            useful_after += count * share;
        }
        by_phase.insert(phase, Some(share));
    }
    let ratio = |a: f64, b: f64| (b > 0.0).then(|| a / b);
    Ok(SceneRow {
        scene: scene.name().into(),
        method,
        retrieved: n as u64,
        useful_share: ratio(useful, n),
        after_grasp: ratio(useful_after, n_after),
        by_phase,
    })
}

fn baseline_row(o: &ScenesBenchOptions, scene: Scene, root: &str) -> Result<SceneRow, BenchError> {
    let out = Command::new(&o.python)
        .arg(&o.peer)
        .args(["--root", root, "--k", &o.k.to_string()])
        .args(["--delta", &o.delta.to_string()])
        .output()
        .map_err(io(format!("starting {} {}", o.python, o.peer.display())))?;
    let v = super::peer_json(&o.peer, &out)?;
    let by_phase = v["by_phase"]
        .as_object()
        .map(|m| m.iter().map(|(k, x)| (k.clone(), x.as_f64())).collect())
        .unwrap_or_default();
    Ok(SceneRow {
        scene: scene.name().into(),
        method: "dis-pca baseline".into(),
        retrieved: v["retrieved"].as_u64().unwrap_or(0),
        useful_share: v["useful_share"].as_f64(),
        after_grasp: v["after_grasp"].as_f64(),
        by_phase,
    })
}

/// Runs every scene; the roots stay under `o.root` for inspection with `flowret sql`.
pub fn run(exe: &Path, o: &ScenesBenchOptions) -> Result<ScenesBenchReport, BenchError> {
    let mut rows = Vec::new();
    for &scene in &o.scenes {
        let dir = o.root.join(scene.name());
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(io(dir.display().to_string()))?;
        let root = dir.display().to_string();
        let source = dir.join("_source");
        let src = source.display().to_string();
        let threads: Vec<String> = o
            .threads
            .map(|t| vec!["--threads".to_string(), t.to_string()])
            .unwrap_or_default();
        let with_threads = |args: &[&str]| {
            let mut v: Vec<String> = args.iter().map(|a| a.to_string()).collect();
            v.extend(threads.iter().cloned());
            v
        };
        let counts = [
            o.target.to_string(),
            o.useful.to_string(),
            o.adversarial.to_string(),
        ];
        let (seed, k, steps, delta) = (
            o.seed.to_string(),
            o.k.to_string(),
            o.vae_steps.to_string(),
            o.delta.to_string(),
        );
        let target_src = format!("{src}/peg_world_target/1.0.0");
        let prior_src = format!("{src}/peg_world_prior/1.0.0");
        for args in [
            [
                "demo-data",
                "--out",
                &src,
                "--scene",
                scene.name(),
                "--seed",
                &seed,
                "--target",
                &counts[0],
                "--useful",
                &counts[1],
                "--adversarial",
                &counts[2],
            ]
            .map(String::from)
            .to_vec(),
            with_threads(&[
                "ingest",
                "--root",
                &root,
                "--dataset",
                "peg_target",
                "--format",
                "rlds",
                &target_src,
            ]),
            with_threads(&[
                "ingest",
                "--root",
                &root,
                "--dataset",
                "peg_prior",
                "--format",
                "rlds",
                &prior_src,
            ]),
            with_threads(&[
                "flow",
                "--root",
                &root,
                "--k",
                &k,
                "--color",
                crate::choice::Choice::name(o.color),
            ]),
            // The demo's VAE schedule.
            with_threads(&[
                "train-vae",
                "--root",
                &root,
                "--steps",
                &steps,
                "--batch",
                "32",
                "--lr",
                "1e-3",
            ]),
            with_threads(&["embed", "--root", &root]),
            with_threads(&[
                "retrieve",
                "--root",
                &root,
                "--target",
                "peg_target",
                "--prior",
                "peg_prior",
                "--delta",
                &delta,
                "--method",
                "flow",
                "--run",
                "flow",
            ]),
        ] {
            flowret(exe, &args)?;
        }
        let method = match o.color {
            crate::flow::color::ColorMode::Luma => "flowret".to_string(),
            c => format!("flowret, --color {c}"),
        };
        rows.push(flowret_row(exe, scene, &root, "flow", method)?);
        rows.push(baseline_row(o, scene, &root)?);
        for cut in &o.cuts {
            let mut args = with_threads(&[
                "retrieve",
                "--root",
                &root,
                "--target",
                "peg_target",
                "--prior",
                "peg_prior",
                "--method",
                "flow",
                "--run",
                &cut.run_name(),
            ]);
            args.extend(cut.args());
            flowret(exe, &args)?;
            rows.push(flowret_row(
                exe,
                scene,
                &root,
                &cut.run_name(),
                cut.label(),
            )?);
        }
    }
    Ok(ScenesBenchReport {
        k: o.k,
        delta: o.delta,
        target: o.target,
        useful: o.useful,
        adversarial: o.adversarial,
        rows,
    })
}

/// The report as a Markdown table: useful share overall, after the grasp and per phase.
pub fn format(r: &ScenesBenchReport) -> String {
    let phases: Vec<&String> = {
        let mut p: Vec<&String> = r.rows.iter().flat_map(|x| x.by_phase.keys()).collect();
        p.sort();
        p.dedup();
        p
    };
    let share = |s: Option<f64>| s.map_or("-".to_string(), |v| format!("{v:.3}"));
    let mut out = format!(
        "scenes: {} target, {} useful, {} adversarial demos; k = {}, top delta {}\n\n",
        r.target, r.useful, r.adversarial, r.k, r.delta
    );
    out.push_str("| scene | method | retrieved | useful share | after the grasp |");
    for p in &phases {
        out.push_str(&format!(" {p} |"));
    }
    out.push_str("\n|---|---|---|---|---|");
    out.push_str(&"---|".repeat(phases.len()));
    out.push('\n');
    for row in &r.rows {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} |",
            row.scene,
            row.method,
            row.retrieved,
            share(row.useful_share),
            share(row.after_grasp)
        ));
        for p in &phases {
            out.push_str(&format!(
                " {} |",
                share(row.by_phase.get(*p).copied().flatten())
            ));
        }
        out.push('\n');
    }
    out
}
