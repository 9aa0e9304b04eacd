//! `flowret bench knn`: the retrieval kernel (each prior vector's distance to its nearest
//! target) beside FAISS's exact `IndexFlatL2` search (`scripts/peers/faiss_knn.py`) on the
//! very same vectors, read from the same Parquet files.
//!
//! Without `--prior`/`--target`, the peer draws its random data (NumPy's generator, `--seed`)
//! and writes it as Parquet once (`--write-parquet`), so both sides read identical files; the
//! peer then runs on those files like flowret does. Each side reports the best of `--repeat`
//! runs of the search alone (packing the targets included, reading the files not), and the
//! peer's distances are compared with ours element by element.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Float32Array, RecordBatch, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use serde::Serialize;

use super::{failed, BenchError};
use crate::retrieval::kernel::{self, Isa, TargetSet};
use crate::retrieval::vectors;
use crate::store::parquet::write_local_file;

/// What to measure.
#[derive(Debug, Clone)]
pub struct KnnBenchOptions {
    /// Prior and target Parquet files (or folders); `None`: random data from the peer.
    pub files: Option<(PathBuf, PathBuf)>,
    /// Size of the random data: prior rows, target rows, dimension, seed.
    pub random: (usize, usize, usize, u64),
    /// Where random data is written (one folder per size and seed, reused).
    pub data_dir: PathBuf,
    pub column: String,
    pub threads: Vec<usize>,
    pub repeat: usize,
    /// Distances (and nearest target index) in prior order, written as Parquet.
    pub out: Option<PathBuf>,
    /// `(python, script)` of the FAISS peer; `None` measures flowret alone.
    pub peer: Option<(String, PathBuf)>,
}

/// One side's measurement, with the peer script's field names.
#[derive(Debug, Clone, Serialize)]
pub struct KnnMeasurement {
    pub framework: String,
    pub threads: usize,
    pub n: usize,
    pub m: usize,
    pub d: usize,
    pub seconds: f64,
    pub pairs_per_s: f64,
    pub gflops: f64,
    /// Sum of the distances (f64).
    pub checksum: f64,
}

/// One thread count: flowret, the peer, their ratio and the largest relative difference of
/// their distances.
#[derive(Debug, Clone, Serialize)]
pub struct KnnBenchRow {
    #[serde(flatten)]
    pub flowret: KnnMeasurement,
    pub isa: String,
    pub peer: Option<KnnMeasurement>,
    /// flowret pairs/s over the peer's.
    pub ratio: Option<f64>,
    pub max_relative_difference: Option<f64>,
}

fn run_peer(python: &str, script: &Path, args: &[String]) -> Result<serde_json::Value, BenchError> {
    let out = Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .map_err(|e| failed(format!("{python} {}: {e}", script.display())))?;
    super::peer_json(script, &out)
}

/// Reads a `.npy` file of little-endian float32 (what the peer's `--out` writes).
fn read_npy_f32(path: &Path) -> Result<Vec<f32>, BenchError> {
    let bytes = std::fs::read(path).map_err(|e| failed(format!("{}: {e}", path.display())))?;
    let bad = |what: &str| failed(format!("{}: {what}", path.display()));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file"));
    }
    let (header_len, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        if bytes.len() < 12 {
            return Err(bad("truncated header"));
        }
        (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        )
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or_else(|| bad("truncated header"))?;
    if !String::from_utf8_lossy(header).contains("'<f4'") {
        return Err(bad("not little-endian float32"));
    }
    Ok(bytes[start + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

fn write_distances(path: &Path, result: &[kernel::Nearest]) -> Result<(), BenchError> {
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| failed(format!("{}: {e}", parent.display())))?;
    let schema = Arc::new(Schema::new(vec![
        Field::new("distance", DataType::Float32, false),
        Field::new("target", DataType::UInt32, false),
    ]));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Float32Array::from_iter_values(
                result.iter().map(|r| r.distance),
            )),
            Arc::new(UInt32Array::from_iter_values(
                result.iter().map(|r| r.target),
            )),
        ],
    )
    .map_err(failed)?;
    write_local_file(path, &schema, &[batch]).map_err(failed)?;
    Ok(())
}

/// The prior and target Parquet files: the options' own, or the peer's random data (drawn and
/// written once per size and seed).
pub fn data_files(o: &KnnBenchOptions) -> Result<(PathBuf, PathBuf), BenchError> {
    Ok(match &o.files {
        Some(f) => f.clone(),
        None => {
            let (n, m, d, seed) = o.random;
            let dir = o.data_dir.join(format!("n{n}-m{m}-d{d}-seed{seed}"));
            let (prior, target) = (dir.join("prior.parquet"), dir.join("target.parquet"));
            if !(prior.exists() && target.exists()) {
                let (python, script) = o.peer.as_ref().ok_or_else(|| {
                    failed("random data is drawn by the peer script; give --prior and --target, or leave the peer on")
                })?;
                let args = [
                    "--n",
                    &n.to_string(),
                    "--m",
                    &m.to_string(),
                    "--d",
                    &d.to_string(),
                    "--seed",
                    &seed.to_string(),
                    "--repeat",
                    "1",
                    "--write-parquet",
                    &dir.display().to_string(),
                ]
                .map(String::from);
                run_peer(python, script, &args)?;
            }
            (prior, target)
        }
    })
}

/// Runs the benchmark: one row per thread count.
pub fn run(o: &KnnBenchOptions) -> Result<Vec<KnnBenchRow>, BenchError> {
    let (prior_path, target_path) = data_files(o)?;
    let (prior, d) = vectors::read_parquet(&prior_path, &o.column).map_err(failed)?;
    let (target, dt) = vectors::read_parquet(&target_path, &o.column).map_err(failed)?;
    if d != dt {
        return Err(failed(format!(
            "prior vectors have {d} elements, targets {dt}"
        )));
    }
    let (n, m) = (prior.len() / d, target.len() / d);
    let mut rows = Vec::new();
    for &threads in &o.threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(failed)?;
        let mut best = f64::INFINITY;
        let mut result = Vec::new();
        for _ in 0..o.repeat.max(1) {
            let t = Instant::now();
            result = pool
                .install(|| {
                    let set = TargetSet::new(&target, d)?;
                    kernel::nearest(&prior, &set)
                })
                .map_err(failed)?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        let measurement = |framework: String, threads, seconds: f64, checksum| KnnMeasurement {
            framework,
            threads,
            n,
            m,
            d,
            seconds,
            pairs_per_s: (n * m) as f64 / seconds,
            gflops: 2.0 * (n * m * d) as f64 / seconds / 1e9,
            checksum,
        };
        let checksum = result.iter().map(|r| r.distance as f64).sum();
        let ours = measurement("flowret".into(), threads, best, checksum);
        if let Some(out) = &o.out {
            write_distances(out, &result)?;
        }
        let (peer, ratio, diff) = match &o.peer {
            None => (None, None, None),
            Some((python, script)) => {
                let npy =
                    std::env::temp_dir().join(format!("flowret-faiss-{}.npy", std::process::id()));
                let args = [
                    "--prior-parquet",
                    &prior_path.display().to_string(),
                    "--target-parquet",
                    &target_path.display().to_string(),
                    "--column",
                    &o.column,
                    "--threads",
                    &threads.to_string(),
                    "--repeat",
                    &o.repeat.max(1).to_string(),
                    "--out",
                    &npy.display().to_string(),
                ]
                .map(String::from);
                let v = run_peer(python, script, &args)?;
                let theirs = read_npy_f32(&npy)?;
                let _ = std::fs::remove_file(&npy);
                let diff = theirs
                    .iter()
                    .zip(&result)
                    .map(|(t, r)| ((t - r.distance).abs() / t.abs().max(1e-6)) as f64)
                    .fold(0f64, f64::max);
                let seconds = v["seconds"].as_f64().unwrap_or(f64::NAN);
                let framework = v["peer"].as_str().unwrap_or("faiss").to_string();
                let p = measurement(
                    framework,
                    threads,
                    seconds,
                    v["checksum"].as_f64().unwrap_or(f64::NAN),
                );
                let ratio = ours.pairs_per_s / p.pairs_per_s;
                (Some(p), Some(ratio), Some(diff))
            }
        };
        rows.push(KnnBenchRow {
            flowret: ours,
            isa: Isa::detect().name().into(),
            peer,
            ratio,
            max_relative_difference: diff,
        });
    }
    Ok(rows)
}

/// The rows as a table.
pub fn format(rows: &[KnnBenchRow]) -> String {
    let mut out = String::new();
    if let Some(r) = rows.first() {
        out.push_str(&format!(
            "nearest-target L2: n = {} prior x m = {} targets, d = {} ({})\n",
            r.flowret.n, r.flowret.m, r.flowret.d, r.isa
        ));
    }
    out.push_str("threads  flowret GFLOP/s  peer GFLOP/s  ratio  max rel. diff\n");
    for r in rows {
        out.push_str(&format!(
            "{:>7}  {:>15.1}  {:>12}  {:>5}  {:>13}\n",
            r.flowret.threads,
            r.flowret.gflops,
            r.peer
                .as_ref()
                .map_or("-".into(), |p| format!("{:.1}", p.gflops)),
            r.ratio.map_or("-".into(), |x| format!("{x:.2}x")),
            r.max_relative_difference
                .map_or("-".into(), |x| format!("{x:.1e}")),
        ));
    }
    out
}
