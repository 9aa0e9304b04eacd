//! `flowret bench retrieve`: the query overhead of a whole `flowret retrieve` run (job engine,
//! SQL planning, the scalar UDF's kernel pass, the window ranking, the join back to the
//! ingested episodes, writing the manifest and summary) over the bare kernel on the same
//! vectors.
//!
//! The root is synthetic but real in form: `frames` (key columns and `episode_len`),
//! `episodes` and `embeddings` Parquet files as the stages write them, with the random vectors
//! of `flowret bench knn` (the FAISS peer's data) as `z`, under a model whose weights are a
//! real (untrained) VAE so the run resolves it like any other.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray,
    UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use serde::Serialize;

use super::knn::{self, KnnBenchOptions};
use super::{failed, BenchError};
use crate::retrieval::kernel::{self, TargetSet};
use crate::retrieval::vectors;
use crate::schema;
use crate::stages::retrieve::{AutoRule, Delta, Method, RetrieveOptions, Strategy, Unit};
use crate::store::parquet::write_batch;
use crate::store::{layout, Root};

/// Frames per synthetic episode.
const EPISODE_STEPS: usize = 100;
/// Rows per embeddings (and frames) file: units of the size the embed stage writes for a
/// typical shard.
const FILE_ROWS: usize = 100_000;
// Files hold whole episodes, so each file's `episodes` rows are those that start in it.
const _: () = assert!(FILE_ROWS.is_multiple_of(EPISODE_STEPS));

/// What to measure.
#[derive(Debug, Clone)]
pub struct RetrieveBenchOptions {
    /// Where the random vectors come from (the knn benchmark's data and peer).
    pub data: KnnBenchOptions,
    /// Folder for the synthetic root (built once per size).
    pub root_dir: PathBuf,
    pub delta: f64,
    pub repeat: usize,
    /// Also time each `--delta auto` rule's whole run beside top delta's.
    pub rules: bool,
    /// Also time `--unit subtrajectory`'s whole run beside top delta's.
    pub subtrajectory: bool,
}

/// Another retrieval's whole run beside top delta's on the same root: a `--delta auto` rule,
/// or sub-trajectory retrieval.
#[derive(Debug, Clone, Serialize)]
pub struct PairedRun {
    /// The rule's name, or `subtrajectory`.
    pub rule: &'static str,
    /// The share the rule kept.
    pub delta: f64,
    pub retrieved: u64,
    /// Best wall time of the rule's whole run.
    pub seconds: f64,
    /// The median over the repeats of the rule's run time over the top-delta run just before
    /// it (the two run seconds apart).
    pub paired_ratio_median: f64,
}

/// The measurement.
#[derive(Debug, Clone, Serialize)]
pub struct RetrieveBenchReport {
    pub n: usize,
    pub m: usize,
    pub d: usize,
    pub delta: f64,
    pub retrieved: u64,
    /// Best time of the bare kernel (packing the targets and the nearest-target pass).
    pub kernel_seconds: f64,
    /// Best wall time of the whole `retrieve` run.
    pub retrieve_seconds: f64,
    /// The run's own query time (SQL, kernel, ranking, join) from its summary.
    pub query_seconds: f64,
    /// `retrieve_seconds / kernel_seconds`.
    pub overhead: f64,
    /// The median over the repeats of each whole run's time over the bare kernel's just before
    /// it: the two sides of one pair run seconds apart, so a machine whose speed drifts over
    /// the benchmark (where the two bests may come from runs minutes apart) moves both alike.
    pub paired_overhead_median: f64,
    /// With `--rules`: each automatic cut's run beside top delta's.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub auto_rules: Vec<PairedRun>,
    /// With `--subtrajectory`: `--unit subtrajectory`'s run beside top delta's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub subtrajectory: Option<PairedRun>,
}

fn strings(v: impl Iterator<Item = String>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v))
}

/// Writes `dataset`'s frames and embeddings (`z` = `values`) under `root`.
fn write_dataset(
    root: &Root,
    model: &str,
    dataset: &str,
    values: &[f32],
    d: usize,
) -> Result<(), BenchError> {
    let n = values.len() / d;
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    for (unit, start) in (0..n).step_by(FILE_ROWS).enumerate() {
        let rows = FILE_ROWS.min(n - start);
        let idx = start..start + rows;
        let episode = |i: usize| format!("{dataset}-{:06}", i / EPISODE_STEPS);
        let step: ArrayRef = Arc::new(UInt32Array::from_iter_values(
            idx.clone().map(|i| (i % EPISODE_STEPS) as u32),
        ));
        let split = strings(idx.clone().map(|_| "train".to_string()));
        let episode_id = strings(idx.clone().map(episode));
        let unit_name = format!("{unit:05}");
        // Frames: the key columns (no pictures: the retrieval joins on keys and reads only
        // `episode_len`).
        let frame_fields: Vec<Field> = schema::frame_key_fields().into_iter().take(6).collect();
        let frames_schema = Arc::new(Schema::new_with_metadata(
            frame_fields,
            schema::table_metadata(layout::FRAMES),
        ));
        let len = |i: usize| EPISODE_STEPS.min(n - i / EPISODE_STEPS * EPISODE_STEPS) as u32;
        let frames = RecordBatch::try_new(
            frames_schema.clone(),
            vec![
                split.clone(),
                episode_id.clone(),
                step.clone(),
                Arc::new(UInt32Array::from_iter_values(idx.clone().map(len))),
                Arc::new(BooleanArray::from_iter(
                    idx.clone().map(|i| Some(i % EPISODE_STEPS == 0)),
                )),
                Arc::new(BooleanArray::from_iter(
                    idx.clone()
                        .map(|i| Some(i % EPISODE_STEPS + 1 == len(i) as usize)),
                )),
            ],
        )
        .map_err(failed)?;
        write_batch(
            root,
            &layout::table_part(layout::FRAMES, dataset, &unit_name),
            &frames,
        )
        .map_err(failed)?;
        // Episodes: one row per episode that starts in this file (files hold whole episodes).
        let first_steps: Vec<usize> = idx.clone().step_by(EPISODE_STEPS).collect();
        let episodes_schema = Arc::new(Schema::new_with_metadata(
            schema::episode_key_fields(),
            schema::table_metadata(layout::EPISODES),
        ));
        let source = format!("{dataset}-{unit_name}.synthetic");
        let episodes = RecordBatch::try_new(
            episodes_schema.clone(),
            vec![
                strings(first_steps.iter().map(|_| "train".to_string())),
                strings(first_steps.iter().map(|&i| episode(i))),
                strings(first_steps.iter().map(|_| source.clone())),
                Arc::new(UInt64Array::from_iter_values(
                    first_steps.iter().map(|&i| (i / EPISODE_STEPS) as u64),
                )),
                Arc::new(UInt64Array::from_iter_values(first_steps.iter().map(|_| 0))),
                Arc::new(UInt32Array::from_iter_values(
                    first_steps.iter().map(|&i| len(i)),
                )),
                Arc::new(StringArray::new_null(first_steps.len())),
                strings(first_steps.iter().map(|_| "bench".to_string())),
                Arc::new(Float32Array::new_null(first_steps.len())),
            ],
        )
        .map_err(failed)?;
        write_batch(
            root,
            &layout::table_part(layout::EPISODES, dataset, &unit_name),
            &episodes,
        )
        .map_err(failed)?;
        let emb_schema = Arc::new(Schema::new_with_metadata(
            schema::embedding_fields(d),
            schema::table_metadata(layout::EMBEDDINGS),
        ));
        let z = FixedSizeListArray::try_new(
            item.clone(),
            d as i32,
            Arc::new(Float32Array::from(
                values[start * d..(start + rows) * d].to_vec(),
            )),
            None,
        )
        .map_err(failed)?;
        let emb = RecordBatch::try_new(
            emb_schema.clone(),
            vec![
                split,
                episode_id,
                step,
                strings(idx.clone().map(|_| "image".to_string())),
                Arc::new(UInt32Array::from_iter_values(
                    idx.clone()
                        .map(|i| (len(i) - 1 - (i % EPISODE_STEPS) as u32).min(1)),
                )),
                Arc::new(Float32Array::from_iter_values(idx.clone().map(|_| 2.0))),
                Arc::new(Float32Array::from_iter_values(idx.clone().map(|_| 1.0))),
                strings(idx.clone().map(|_| model.to_string())),
                Arc::new(z),
            ],
        )
        .map_err(failed)?;
        write_batch(
            root,
            &layout::embedding_part(model, dataset, &unit_name),
            &emb,
        )
        .map_err(failed)?;
    }
    Ok(())
}

/// Builds the synthetic root in `dir` once (an unfinished one is rebuilt); returns its model id.
fn build_root(dir: &Path, prior: &[f32], target: &[f32], d: usize) -> Result<String, BenchError> {
    // Named for the root's layout: a root of an older layout (without `episodes`, or without
    // the model's `model.json`) is rebuilt.
    let done = dir.join("_bench_root_complete_v3");
    let vae = crate::model::vae::Vae::new(super::vae::config(64, d), 0).map_err(failed)?;
    let model = crate::model::store::model_id(&vae).map_err(failed)?;
    if done.exists() {
        return Ok(model);
    }
    let _ = std::fs::remove_dir_all(dir);
    let root = Root::open(&dir.display().to_string()).map_err(failed)?;
    crate::model::store::write_weights(&root, &vae).map_err(failed)?;
    // The model's info and the latest pointer, as `train-vae` leaves them: a run reads the
    // model's kind from `model.json` (without it, it would load and hash the weights to learn
    // it, a cost no trained root has).
    let info = serde_json::json!({ "model_id": model, "config": vae.config, "synthetic": "bench" });
    crate::model::store::write_info(&root, &model, &info).map_err(failed)?;
    crate::model::store::set_latest(&root, &model, vae.config.input.kind()).map_err(failed)?;
    write_dataset(&root, &model, "bench_prior", prior, d)?;
    write_dataset(&root, &model, "bench_target", target, d)?;
    std::fs::write(&done, b"").map_err(|e| failed(format!("{}: {e}", done.display())))?;
    Ok(model)
}

/// Runs the benchmark.
pub fn run(o: &RetrieveBenchOptions) -> Result<RetrieveBenchReport, BenchError> {
    let (prior_path, target_path) = knn::data_files(&o.data)?;
    let (prior, d) = vectors::read_parquet(&prior_path, &o.data.column).map_err(failed)?;
    let (target, _) = vectors::read_parquet(&target_path, &o.data.column).map_err(failed)?;
    let (n, m) = (prior.len() / d, target.len() / d);
    let dir = o.root_dir.join(format!("n{n}-m{m}-d{d}"));
    let model = build_root(&dir, &prior, &target, d)?;
    let options = RetrieveOptions {
        target: "bench_target".into(),
        priors: vec!["bench_prior".into()],
        delta: Delta::Share(o.delta),
        method: Method::Flow,
        strategy: Strategy::TopDelta,
        min_flow: Some(0.0),
        model: Some(model),
        run: Some("bench".into()),
        ..Default::default()
    };
    // One whole run from a clean slate (no earlier manifest or ledger record to skip on).
    let whole_run = |options: &RetrieveOptions| {
        let _ = std::fs::remove_dir_all(dir.join(layout::RETRIEVALS));
        let _ =
            std::fs::remove_dir_all(dir.join(layout::JOBS).join(crate::stages::retrieve::STAGE));
        let t = Instant::now();
        let report = crate::app::retrieve(
            &dir.display().to_string(),
            options,
            &crate::app::JobSettings::default(),
        )
        .map_err(failed)?;
        let seconds = t.elapsed().as_secs_f64();
        let s = report
            .summary
            .ok_or_else(|| failed("the run wrote no summary"))?;
        Ok::<_, BenchError>((seconds, s))
    };
    let mut retrieve_seconds = f64::INFINITY;
    let mut query_seconds = f64::INFINITY;
    let mut retrieved = 0;
    // The two sides alternate, each keeping its best, so a machine whose speed drifts between
    // runs (as shared VMs do) slows both alike instead of only the side timed while it is slow.
    let mut kernel_seconds = f64::INFINITY;
    let mut paired = Vec::with_capacity(o.repeat.max(1));
    for _ in 0..o.repeat.max(1) {
        let t = Instant::now();
        let set = TargetSet::new(&target, d).map_err(failed)?;
        let r = kernel::nearest(&prior, &set).map_err(failed)?;
        std::hint::black_box(r);
        let kernel_run = t.elapsed().as_secs_f64();
        kernel_seconds = kernel_seconds.min(kernel_run);
        let (retrieve_run, s) = whole_run(&options)?;
        retrieve_seconds = retrieve_seconds.min(retrieve_run);
        paired.push(retrieve_run / kernel_run);
        query_seconds = query_seconds.min(s.query_seconds);
        retrieved = s.retrieved;
    }
    // `other`'s whole run, each repeat right after a top-delta run.
    let paired_run = |rule: &'static str, other: &RetrieveOptions| {
        let mut best = f64::INFINITY;
        let mut ratios = Vec::with_capacity(o.repeat.max(1));
        let mut last = None;
        for _ in 0..o.repeat.max(1) {
            let (top, _) = whole_run(&options)?;
            let (seconds, s) = whole_run(other)?;
            best = best.min(seconds);
            ratios.push(seconds / top);
            last = Some(s);
        }
        let s = last.ok_or_else(|| failed("no run"))?;
        Ok::<_, BenchError>(PairedRun {
            rule,
            delta: s.delta,
            retrieved: s.retrieved,
            seconds: best,
            paired_ratio_median: median(&mut ratios),
        })
    };
    let mut auto_rules = Vec::new();
    for rule in [AutoRule::DensityRatio, AutoRule::Holdout] {
        if !o.rules {
            break;
        }
        let auto = RetrieveOptions {
            delta: Delta::Auto,
            auto_rule: rule,
            ..options.clone()
        };
        auto_rules.push(paired_run(rule.name(), &auto)?);
    }
    let subtrajectory = match o.subtrajectory {
        true => Some(paired_run(
            "subtrajectory",
            &RetrieveOptions {
                unit: Unit::Subtrajectory,
                ..options.clone()
            },
        )?),
        false => None,
    };
    Ok(RetrieveBenchReport {
        n,
        m,
        d,
        delta: o.delta,
        retrieved,
        kernel_seconds,
        retrieve_seconds,
        query_seconds,
        overhead: retrieve_seconds / kernel_seconds,
        paired_overhead_median: median(&mut paired),
        auto_rules,
        subtrajectory,
    })
}

/// The median of `v` (the mean of the middle two for an even count; NaN when empty).
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let mid = v.len() / 2;
    if v.len() % 2 == 1 {
        v[mid]
    } else {
        (v[mid - 1] + v[mid]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(super::median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(super::median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(super::median(&mut []).is_nan());
    }
}
