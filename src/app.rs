//! One function per CLI command: `main` parses arguments and calls these; they return what to
//! print, so every command is usable (and tested) as a library call too.

use std::path::PathBuf;
use std::sync::Arc;

use serde::Serialize;

use crate::job::{self, OnError, RunOptions, RunSummary, ShardSpec, StageStatus};
use crate::sources::hdf5::Hdf5Layout;
use crate::sql::{self, OutputFormat};
use crate::stages::ingest::hdf5::Hdf5Ingest;
use crate::stages::ingest::{RldsIngest, SourceFormat};
use crate::store::Root;

/// Errors of a command, with the context the user needs.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    #[error("{path}: {source}")]
    Output {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] crate::store::parquet::WriteError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Ingest(#[from] crate::stages::ingest::IngestError),
    #[error(transparent)]
    Job(#[from] job::JobError),
    #[error(transparent)]
    Shard(#[from] job::shard::ShardError),
    #[error(transparent)]
    Sql(#[from] sql::SqlError),
    #[error(transparent)]
    Synth(#[from] crate::sources::synth::SynthError),
    #[error(transparent)]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error(transparent)]
    Flow(#[from] crate::flow::eval::EvalError),
    #[error(transparent)]
    FlowStage(#[from] crate::stages::flow::FlowStageError),
    #[error(transparent)]
    TrainVae(#[from] crate::stages::train_vae::TrainVaeError),
    #[error(transparent)]
    Embed(#[from] crate::stages::embed::EmbedError),
    #[error(transparent)]
    Retrieve(#[from] crate::stages::retrieve::RetrieveError),
    #[error(transparent)]
    Models(#[from] crate::model::store::ModelStoreError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error(transparent)]
    TrainPolicy(#[from] crate::stages::train_policy::TrainPolicyError),
    #[error(transparent)]
    EvalPolicy(#[from] crate::stages::eval_policy::EvalError),
    #[error(transparent)]
    Export(#[from] crate::export::ExportError),
    #[error(transparent)]
    Summary(#[from] crate::records::retrieval::SummaryError),
    #[error("{0}")]
    Estimator(String),
    #[error("flow-vis: {0}")]
    FlowVis(String),
    #[error("--size {0:?}: expected WxH, e.g. 128x96")]
    Size(String),
}

crate::choice_enum! {
    /// Scale of the peg-world demo data.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Scale {
        /// 10 target, 40 useful, 40 adversarial demos: the pipeline in minutes on 2 cores.
        Small = "small",
        /// The paper's composition: 10 target, 200 useful, 200 adversarial demos.
        Full = "full",
    }
}

/// `flowret demo-data`: writes the peg-world scenario as RLDS under `out`.
pub fn demo_data(
    out: &std::path::Path,
    seed: u64,
    scale: Scale,
    size: u32,
) -> Result<crate::sim::scenario::ScenarioReport, AppError> {
    demo_data_counts(
        out,
        seed,
        scale,
        size,
        [None, None, None],
        None,
        crate::sim::look::Scene::Peg,
    )
}

/// `flowret demo-data` with the role counts (target, useful, adversarial) and the prior's
/// shard count overridden where given.
pub fn demo_data_counts(
    out: &std::path::Path,
    seed: u64,
    scale: Scale,
    size: u32,
    counts: [Option<usize>; 3],
    prior_shards: Option<usize>,
    scene: crate::sim::look::Scene,
) -> Result<crate::sim::scenario::ScenarioReport, AppError> {
    let mut o = match scale {
        Scale::Small => crate::sim::scenario::ScenarioOptions::small(seed),
        Scale::Full => crate::sim::scenario::ScenarioOptions::full(seed),
    };
    o.size = size;
    let [t, u, a] = counts;
    o.target = t.unwrap_or(o.target);
    o.useful = u.unwrap_or(o.useful);
    o.adversarial = a.unwrap_or(o.adversarial);
    o.prior_shards = prior_shards.unwrap_or(o.prior_shards).max(1);
    o.scene = scene;
    Ok(crate::sim::scenario::write(out, &o)?)
}

/// Arguments of `flowret ingest`.
#[derive(Debug, Clone)]
pub struct IngestArgs {
    pub root: String,
    pub dataset: String,
    pub format: SourceFormat,
    pub paths: Vec<PathBuf>,
    pub mapping: Option<String>,
    pub shard: Option<String>,
    pub on_error: OnError,
    pub threads: Option<usize>,
    pub progress: bool,
    /// fsync each committed file (power-loss durability on local roots).
    pub fsync: bool,
    /// HDF5 only: flip camera pictures vertically (LIBERO's opengl convention to upright).
    pub flip_images: bool,
}

/// What `flowret ingest` reports.
#[derive(Debug, Clone, Serialize)]
pub struct IngestReport {
    #[serde(flatten)]
    pub run: RunSummary,
    /// Shard files `dataset_info.json` lists that are not on disk.
    pub missing_shards: Vec<String>,
}

/// Runs an ingest job.
pub fn ingest(args: &IngestArgs) -> Result<IngestReport, AppError> {
    let root = Root::open(&args.root)?.with_fsync(args.fsync);
    let opts = run_options(
        args.shard.as_deref(),
        args.on_error,
        args.threads,
        args.progress,
    )?;
    let (run, missing) = match args.format {
        SourceFormat::Rlds => {
            let stage =
                RldsIngest::new(&root, &args.dataset, &args.paths, args.mapping.as_deref())?;
            (
                job::run(&root, &stage, &opts)?,
                stage
                    .missing
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect(),
            )
        }
        SourceFormat::Libero | SourceFormat::Robomimic => {
            let layout = if args.format == SourceFormat::Libero {
                Hdf5Layout::Libero
            } else {
                Hdf5Layout::Robomimic
            };
            let stage =
                Hdf5Ingest::new(&root, &args.dataset, layout, args.flip_images, &args.paths)?;
            (job::run(&root, &stage, &opts)?, vec![])
        }
        SourceFormat::Lerobot => {
            let stage = crate::stages::ingest::lerobot::LeRobotIngest::new(
                &root,
                &args.dataset,
                &args.paths,
            )?;
            (job::run(&root, &stage, &opts)?, vec![])
        }
    };
    Ok(IngestReport {
        run,
        missing_shards: missing,
    })
}

/// Arguments of `flowret flow`.
#[derive(Debug, Clone)]
pub struct FlowArgs {
    pub root: String,
    pub options: crate::stages::flow::FlowOptions,
    pub dis: DisArgs,
    pub shard: Option<String>,
    pub on_error: OnError,
    pub threads: Option<usize>,
    pub progress: bool,
    pub fsync: bool,
}

/// Runs the flow stage.
pub fn flow(args: &FlowArgs) -> Result<RunSummary, AppError> {
    let root = Root::open_existing(&args.root)?.with_fsync(args.fsync);
    let opts = run_options(
        args.shard.as_deref(),
        args.on_error,
        args.threads,
        args.progress,
    )?;
    let dis = args.dis.build()?;
    let stage = crate::stages::flow::FlowStage::new(&root, dis, args.options.clone())?;
    Ok(job::run(&root, &stage, &opts)?)
}

/// Common job settings of a command: sharding, error policy, threads, durability, output.
#[derive(Debug, Clone, Default)]
pub struct JobSettings {
    pub shard: Option<String>,
    pub on_error: OnError,
    pub threads: Option<usize>,
    pub progress: bool,
    pub fsync: bool,
}

impl JobSettings {
    fn run_options(&self) -> Result<RunOptions, AppError> {
        run_options(
            self.shard.as_deref(),
            self.on_error,
            self.threads,
            self.progress,
        )
    }
}

/// The engine's options; the shard from `--shard` or the Kubernetes / Slurm environment.
fn run_options(
    shard: Option<&str>,
    on_error: OnError,
    threads: Option<usize>,
    progress: bool,
) -> Result<RunOptions, AppError> {
    Ok(RunOptions {
        shard: ShardSpec::resolve(shard, |k| std::env::var(k).ok())?,
        on_error,
        threads,
        progress,
    })
}

/// What `flowret train-vae` did: the engine's summary and the model it trained (read back
/// from the model's `model.json`, also when the run was already done).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    pub run: RunSummary,
    pub run_id: String,
    pub model: Option<crate::stages::train_vae::ModelInfo>,
}

/// Runs (or resumes, or skips) a VAE training run.
pub fn train_vae(
    root: &str,
    options: crate::stages::train_vae::TrainVaeOptions,
    job: &JobSettings,
) -> Result<TrainReport, AppError> {
    use crate::stages::train_vae::{trained_model, TrainVaeStage};
    let root = Root::open_existing(root)?.with_fsync(job.fsync);
    let stage = TrainVaeStage::new(&root, options, job.progress)?;
    let run = job::run(&root, &stage, &job.run_options()?)?;
    let run_id = stage.run_id().to_string();
    let model = match trained_model(&root, &run_id)? {
        Some(id) => crate::model::store::read_info(&root, &id)?,
        None => None,
    };
    Ok(TrainReport { run, run_id, model })
}

/// Human-readable lines for a training report.
pub fn format_train(r: &TrainReport) -> String {
    let mut out = format_run(&r.run);
    if let Some(m) = &r.model {
        let (w, h) = (m.config.input_size().1, m.config.input_size().0);
        let (source, unit) = match &m.config.input {
            crate::model::vae::VaeInput::Flow => (
                format!(
                    "{w}x{h} from {}x{} flows",
                    m.config.flow_width, m.config.flow_height
                ),
                " px²",
            ),
            crate::model::vae::VaeInput::ImageAction {
                camera, action_dim, ..
            } => (
                format!(
                    "{w}x{h} {} pictures and {action_dim} action values",
                    camera.as_deref().unwrap_or("primary-camera")
                ),
                "",
            ),
        };
        out.push_str(&format!(
            "model {} ({} parameters, {} MFLOP forward per sample, input {source}): final train loss {:.5}",
            m.model_id,
            m.parameters,
            m.forward_flops_per_sample / 1_000_000,
            m.final_train_loss
        ));
        if let (Some(v), Some(b)) = (m.val_mse_px2, m.baseline_mse_px2) {
            out.push_str(&format!(
                "; validation MSE {v:.4}{unit} vs {b:.4}{unit} for the mean input ({:.1}% of it) over {} rows",
                100.0 * v / b,
                m.validation_rows
            ));
        }
        out.push_str(&format!(
            "\nloss log: vae_loss/model={0}/loss.parquet (SQL table vae_loss), curve: models/{0}/loss.png\n",
            m.model_id
        ));
    }
    out
}

/// What `flowret train-policy` did: the samples job, the training job and the policy's
/// summary (read back from `policy.json`, also when the run was already done).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PolicyReport {
    pub samples: RunSummary,
    pub run: RunSummary,
    pub run_id: String,
    pub policy: Option<crate::stages::train_policy::PolicyInfo>,
}

/// Prepares the manifest's samples and runs (or resumes, or skips) a policy training run.
pub fn train_policy(
    root: &str,
    options: crate::stages::train_policy::TrainPolicyOptions,
    job: &JobSettings,
) -> Result<PolicyReport, AppError> {
    use crate::records::policy::load_policy;
    use crate::stages::train_policy::prepare;
    let root = Root::open_existing(root)?.with_fsync(job.fsync);
    let name = options.policy_name().to_string();
    let run_opts = job.run_options()?;
    let (stage, samples) = prepare(&root, options, &run_opts)?;
    let run = job::run(&root, &stage, &run_opts)?;
    let policy = if run.units_failed == 0 {
        Some(load_policy(&root, &name)?.1)
    } else {
        None
    };
    Ok(PolicyReport {
        samples,
        run,
        run_id: stage.run_id().to_string(),
        policy,
    })
}

/// Prepares this worker's share of the policy samples `train-policy` with `options` reads
/// (the sharded half of training; the training run itself is one process).
pub fn policy_samples(
    root: &str,
    options: &crate::stages::train_policy::TrainPolicyOptions,
    job: &JobSettings,
) -> Result<RunSummary, AppError> {
    let root = Root::open_existing(root)?.with_fsync(job.fsync);
    Ok(crate::stages::train_policy::prepare_samples(
        &root,
        options,
        &job.run_options()?,
    )?)
}

/// Human-readable lines for a policy training report.
pub fn format_policy(r: &PolicyReport) -> String {
    let mut out = format_run(&r.samples);
    out.push_str(&format_run(&r.run));
    if let Some(p) = &r.policy {
        out.push_str(&format!(
            "policy {} ({} parameters, {} MFLOP forward per sample) on manifest {} ({}): {} target + {} retrieved samples, lambda {}, final action-chunk MSE {:.4} (normalised), flow MSE {:.4} (scaled)\nweights: policies/{0}/policy.safetensors, loss log: policy_loss/policy={0}/loss.parquet (SQL table policy_loss), curve: policies/{0}/loss.png\n",
            p.policy,
            p.parameters,
            p.forward_flops_per_sample / 1_000_000,
            p.manifest,
            p.method,
            p.target_samples,
            p.retrieved_samples,
            p.options.flow_weight,
            p.final_bc_mse,
            p.final_flow_mse
        ));
    }
    out
}

/// Writes the retrieval report of `runs` (every run when empty); returns the page's path.
pub fn report(root: &str, runs: &[String]) -> Result<String, AppError> {
    Ok(crate::report::write_report(
        &Root::open_existing(root)?,
        runs,
    )?)
}

/// Evaluates a trained policy in closed loop.
pub fn eval_policy(
    root: &str,
    options: &crate::stages::eval_policy::EvalOptions,
) -> Result<crate::stages::eval_policy::EvalReport, AppError> {
    let root = Root::open_existing(root)?;
    Ok(crate::stages::eval_policy::evaluate(&root, options)?)
}

/// Human-readable lines for an evaluation.
pub fn format_eval(r: &crate::stages::eval_policy::EvalReport) -> String {
    format!(
        "eval-policy {} in {}: {} of {} episodes succeeded ({:.0}%, 95% CI {:.0}-{:.0}%), {} ended on the wrong peg; executing {} actions per chunk\nreport: policies/{0}/eval/{1}.json, rollouts: {}\n",
        r.policy,
        r.env,
        r.successes,
        r.episodes,
        100.0 * r.success_rate,
        100.0 * r.ci95.0,
        100.0 * r.ci95.1,
        r.wrong_peg,
        r.execute,
        r.strips.join(", ")
    )
}

/// Embeds flows (or frames) with a model (`None`: the latest trained of `kind`, flow by
/// default).
pub fn embed(
    root: &str,
    model: Option<&str>,
    kind: Option<crate::model::vae::InputKind>,
    datasets: &[String],
    job: &JobSettings,
) -> Result<RunSummary, AppError> {
    let root = Root::open_existing(root)?.with_fsync(job.fsync);
    let stage = crate::stages::embed::EmbedStage::new(&root, model, kind, datasets)?;
    Ok(job::run(&root, &stage, &job.run_options()?)?)
}

/// What `flowret retrieve` did: the job run and the run's summary.
#[derive(Debug, Clone, Serialize)]
pub struct RetrieveReport {
    pub run: RunSummary,
    pub summary: Option<crate::stages::retrieve::RetrievalSummary>,
}

/// Runs one retrieval (a no-op when the same run is done with the same inputs and SQL).
pub fn retrieve(
    root: &str,
    options: &crate::stages::retrieve::RetrieveOptions,
    job: &JobSettings,
) -> Result<RetrieveReport, AppError> {
    use crate::stages::retrieve::RetrieveStage;
    let root = Root::open_existing(root)?.with_fsync(job.fsync);
    let stage = RetrieveStage::new(&root, options)?;
    let run = job::run(&root, &stage, &job.run_options()?)?;
    let summary = crate::records::retrieval::read_summary(&root, stage.run_name())?;
    Ok(RetrieveReport { run, summary })
}

/// The SQL a retrieval would run, parameters bound.
pub fn retrieve_sql(
    root: &str,
    options: &crate::stages::retrieve::RetrieveOptions,
) -> Result<String, AppError> {
    let root = Root::open_existing(root)?;
    Ok(crate::stages::retrieve::RetrieveStage::new(&root, options)?
        .sql()
        .to_string())
}

/// Human-readable lines for a retrieval.
pub fn format_retrieve(r: &RetrieveReport) -> String {
    let mut out = format_run(&r.run);
    if let Some(s) = &r.summary {
        out.push_str(&format!(
            "run {}: {} of {} candidate prior frames retrieved ({}, eta {}), {} target frames; per dataset: {}\nmanifest: retrievals/{}/manifest.parquet (SQL table manifest), summary: retrievals/{}/summary.json; query {:.2}s\n",
            s.run,
            s.retrieved,
            s.n_prior.map_or("?".into(), |n| n.to_string()),
            match (s.threshold, s.strategy) {
                (Some(t), _) => format!("normalised score >= {t}"),
                (None, crate::stages::retrieve::Strategy::TopDelta) => match s.cut.get("rule") {
                    Some(rule) => format!(
                        "delta {:.4} chosen by the {} rule",
                        s.delta,
                        rule.as_str().unwrap_or("?")
                    ),
                    None => format!("delta {}", s.delta),
                },
                (None, crate::stages::retrieve::Strategy::Knn) => format!("{} per target frame", s.k),
            },
            s.eta.map_or("-".into(), |e| format!("{e:.4}")),
            s.n_target,
            s.retrieved_per_dataset
                .iter()
                .map(|(d, n)| format!("{d} {n}"))
                .collect::<Vec<_>>()
                .join(", "),
            s.run,
            s.run,
            s.query_seconds,
        ));
    }
    out
}

/// Removes embeddings of models other than `keep` (default: the latest trained).
pub fn gc(
    root: &str,
    keep: &[String],
    dry_run: bool,
) -> Result<crate::stages::embed::GcSummary, AppError> {
    let root = Root::open_existing(root)?;
    Ok(crate::stages::embed::gc(&root, keep, dry_run)?)
}

/// `flowret export --format lerobot`: the run's manifest as a LeRobot v3.0 dataset.
pub fn export_lerobot(
    root: &str,
    options: &crate::export::lerobot::LeRobotOptions,
) -> Result<crate::export::lerobot::LeRobotReport, AppError> {
    let root = Root::open_existing(root)?;
    let mut report = crate::export::lerobot::export(&root, options)?;
    report.out = options.out.display().to_string();
    Ok(report)
}

/// The table of an export: what was written where.
pub fn format_export(r: &crate::export::lerobot::LeRobotReport) -> String {
    let roles: Vec<String> = r
        .frames_by_role
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    format!(
        "run {} ({}) exported as LeRobot v3.0 to {}: {} frames ({}) in {} episodes ({} target, {} retrieved), {} tasks, {} data files ({} bytes); camera {:?} at {} fps, state {} / action {} values{}; {:.1}s\n",
        r.run,
        r.method,
        r.out,
        r.frames,
        roles.join(", "),
        r.episodes,
        r.target_episodes,
        r.retrieved_episodes,
        r.tasks,
        r.data_files,
        r.bytes,
        r.camera,
        r.fps,
        r.state_dim,
        r.action_dim,
        r.flow_side
            .map(|s| format!(", flow {s}x{s}x2"))
            .unwrap_or_default(),
        r.seconds
    )
}

/// `flowret flow-vis`: one stored flow as a PNG of four panels side by side: frame `t`, frame
/// `t + k_effective` (both at the flow resolution), the flow's Middlebury colours laid over
/// frame `t`, and the colours alone. Returns the PNG's width and height.
pub fn flow_vis(
    root: &str,
    dataset: &str,
    episode_id: &str,
    step: u32,
    out: &std::path::Path,
) -> Result<(u32, u32), AppError> {
    let root = Root::open_existing(root)?;
    let vis_err = AppError::FlowVis;
    let (ctx, _) = sql::open_session(&root)?;
    let p = crate::report::frame_panels(&ctx, dataset, episode_id, step)?;
    let (w, h) = (p.width, p.height);
    let panels = [p.frame, p.next, p.overlay, p.colour];
    let (pw, ph) = (w as usize * panels.len(), h as usize);
    let mut sheet = vec![0u8; pw * ph * 3];
    for (k, p) in panels.iter().enumerate() {
        for y in 0..ph {
            let src = &p[y * w as usize * 3..(y + 1) * w as usize * 3];
            let dst = (y * pw + k * w as usize) * 3;
            sheet[dst..dst + src.len()].copy_from_slice(src);
        }
    }
    image::save_buffer(
        out,
        &sheet,
        pw as u32,
        ph as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| vis_err(format!("{}: {e}", out.display())))?;
    Ok((pw as u32, ph as u32))
}

/// Parses a flow resolution: `N` (N x N) or `WxH`.
pub fn parse_flow_size(s: &str) -> Result<(u32, u32), AppError> {
    match s.parse::<u32>() {
        Ok(n) if n > 0 => Ok((n, n)),
        _ => parse_size(s),
    }
}

/// Runs one SQL query over the root and formats the result; warnings go to the second value.
pub fn sql(
    root: &str,
    query: &str,
    format: OutputFormat,
) -> Result<(String, Vec<String>), AppError> {
    let (ctx, warnings) = sql::open_session(&Root::open_existing(root)?)?;
    let batches = crate::store::runtime().block_on(sql::query(&ctx, query))?;
    Ok((sql::format(&batches, format)?, warnings))
}

/// Runs one SQL query and writes its result to `out` (Parquet, or the text of `format`);
/// returns the rows written and the schema warnings.
pub fn sql_to_file(
    root: &str,
    query: &str,
    format: OutputFormat,
    out: &std::path::Path,
) -> Result<(u64, Vec<String>), AppError> {
    let (ctx, warnings) = sql::open_session(&Root::open_existing(root)?)?;
    let (batches, schema) = crate::store::runtime().block_on(async {
        let df = ctx.sql(query).await.map_err(sql::SqlError::from)?;
        let schema: arrow::datatypes::SchemaRef = Arc::new(df.schema().as_arrow().clone());
        let batches = df.collect().await.map_err(sql::SqlError::from)?;
        Ok::<_, sql::SqlError>((batches, schema))
    })?;
    let rows = batches.iter().map(|b| b.num_rows() as u64).sum();
    if format == OutputFormat::Parquet {
        crate::store::parquet::write_local_file(out, &schema, &batches)?;
    } else {
        let text = sql::format(&batches, format)?;
        std::fs::write(out, text).map_err(|source| AppError::Output {
            path: out.display().to_string(),
            source,
        })?;
    }
    Ok((rows, warnings))
}

/// Per-stage unit and row counts of the root.
pub fn status(root: &str) -> Result<Vec<StageStatus>, AppError> {
    let root = Root::open_existing(root)?;
    Ok(job::status(&root)?)
}

/// Renders `status` for a terminal.
pub fn format_status(root: &str, stages: &[StageStatus]) -> String {
    let mut out = format!("dataset root {root}\n");
    if stages.is_empty() {
        out.push_str("no stage has run yet\n");
        return out;
    }
    out.push_str(&format!(
        "{:<12} {:>8} {:>8} {:>8} {:>8} {:>12} {:>12}\n",
        "stage", "planned", "done", "pending", "failed", "rows", "quarantined"
    ));
    for s in stages {
        out.push_str(&format!(
            "{:<12} {:>8} {:>8} {:>8} {:>8} {:>12} {:>12}\n",
            s.stage, s.units_planned, s.done, s.pending, s.failed, s.rows, s.quarantined
        ));
    }
    let indices = |v: &[u32]| {
        if v.is_empty() {
            "none".to_string()
        } else {
            v.iter().map(u32::to_string).collect::<Vec<_>>().join(",")
        }
    };
    for s in stages {
        for w in s.workers.iter().filter(|w| w.count > 1) {
            out.push_str(&format!(
                "{} {}: {} workers, {} finished, running or killed: {}, not started: {}\n",
                s.stage,
                w.scope,
                w.count,
                w.finished.len(),
                indices(&w.running),
                indices(&w.not_started)
            ));
        }
    }
    out
}

/// Renders an ingest report for a terminal.
pub fn format_ingest(r: &IngestReport) -> String {
    let mut out = format_run(&r.run);
    if !r.missing_shards.is_empty() {
        out.push_str(&format!(
            "warning: {} shard files listed in dataset_info.json are not present\n",
            r.missing_shards.len()
        ));
    }
    out
}

/// One line about a stage run, and where its quarantined records went.
pub fn format_run(s: &RunSummary) -> String {
    let mut out = format!(
        "{} {}: {} units ({} owned by shard {}), {} already done, {} run, {} failed; {} rows written, {} records quarantined in {:.2}s\n",
        s.stage, s.scope, s.units_total, s.units_owned, s.shard, s.units_skipped, s.units_run, s.units_failed, s.rows_written, s.quarantined, s.seconds
    );
    if s.quarantined > 0 || s.units_failed > 0 {
        out.push_str(&format!(
            "see _jobs/{}/errors.jsonl (or `flowret sql \"SELECT * FROM job_errors\"`)\n",
            s.stage
        ));
    }
    out
}

/// The share of useful (vs adversarial) demos among each retrieval run's frames, per task
/// phase: the README's recipe, printed by the demo.
pub const DEMO_RETRIEVAL_SHARE_SQL: &str = "SELECT m.run, f.\"steps/label_phase\" AS phase, \
count(*) FILTER (WHERE f.\"steps/label_role\" = 'useful') AS useful, \
count(*) FILTER (WHERE f.\"steps/label_role\" = 'adversarial') AS adversarial, \
round(avg(CASE WHEN f.\"steps/label_role\" = 'useful' THEN 1.0 ELSE 0.0 END), 3) AS useful_share \
FROM manifest m JOIN frames f ON f.dataset = m.dataset AND f.split = m.split \
AND f.episode_id = m.episode_id AND f.step = m.step \
WHERE m.role = 'retrieved' GROUP BY ROLLUP (m.run, f.\"steps/label_phase\") HAVING m.run IS NOT NULL \
ORDER BY m.run, phase NULLS LAST";

/// One row of the methods table: a policy, what it trained on and how it did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PolicyResult {
    pub policy: String,
    pub manifest: String,
    pub method: String,
    pub target_share: f64,
    pub flow_weight: f64,
    pub target_samples: usize,
    pub retrieved_samples: usize,
    /// Share of the retrieved samples from useful demos (where frames carry role labels).
    pub useful_share: Option<f64>,
    pub eval: crate::stages::eval_policy::EvalReport,
}

/// The methods table's rows for the evaluations `evals` (those that have run), in order.
pub fn policy_results(
    ctx: &datafusion::prelude::SessionContext,
    root: &Root,
    evals: &[crate::stages::eval_policy::EvalOptions],
) -> Result<Vec<PolicyResult>, AppError> {
    let shares = crate::report::useful_share_by_run(ctx)?;
    let mut out = Vec::new();
    for e in evals {
        let Some(eval) = crate::stages::eval_policy::read_report(root, &e.policy, e.env)? else {
            continue;
        };
        let Some(info) = crate::records::policy::read_info::<
            crate::stages::train_policy::TrainPolicyOptions,
        >(root, &e.policy)?
        else {
            continue;
        };
        let co_trained = info.options.target_share < 1.0;
        out.push(PolicyResult {
            policy: e.policy.clone(),
            useful_share: if co_trained {
                shares.get(&info.manifest).copied()
            } else {
                None
            },
            manifest: info.manifest,
            method: info.method,
            target_share: info.options.target_share,
            flow_weight: info.options.flow_weight,
            target_samples: info.target_samples,
            retrieved_samples: info.retrieved_samples,
            eval,
        });
    }
    Ok(out)
}

/// The methods table as aligned text.
pub fn format_results(rows: &[PolicyResult]) -> String {
    let mut out = format!(
        "{:<18} {:>9} {:>12} {:>7} {:>8} {:>10} {:>13} {:>10}  {}\n",
        "method",
        "success",
        "95% CI",
        "lambda",
        "target",
        "retrieved",
        "useful share",
        "wrong peg",
        "manifest"
    );
    for r in rows {
        let (targets, retrieved) = if r.target_share < 1.0 {
            (
                r.target_samples.to_string(),
                r.retrieved_samples.to_string(),
            )
        } else {
            (r.target_samples.to_string(), "-".to_string())
        };
        out.push_str(&format!(
            "{:<18} {:>8.0}% {:>12} {:>7} {:>8} {:>10} {:>13} {:>10}  {}\n",
            r.policy,
            100.0 * r.eval.success_rate,
            format!("{:.0}-{:.0}%", 100.0 * r.eval.ci95.0, 100.0 * r.eval.ci95.1),
            r.flow_weight,
            targets,
            retrieved,
            r.useful_share
                .map_or("-".to_string(), |u| format!("{:.2}", u)),
            format!("{}/{}", r.eval.wrong_peg, r.eval.episodes),
            if r.target_share < 1.0 {
                r.manifest.clone()
            } else {
                format!("{} (targets only)", r.manifest)
            }
        ));
    }
    out
}

/// Optical-flow estimator options shared by the flow commands and the `flow` stage: a preset,
/// and overrides of its parameters.
#[derive(Debug, Clone)]
pub struct DisArgs {
    /// Named setting the overrides below start from.
    pub preset: crate::flow::dis::Preset,
    /// Pyramid level the patch search stops at (0: full resolution).
    pub finest_level: Option<usize>,
    /// Patch side, pixels.
    pub patch: Option<usize>,
    /// Distance between patch origins, pixels.
    pub stride: Option<usize>,
    /// Gauss-Newton iterations per patch on the coarser levels.
    pub iterations: Option<usize>,
    /// Variational refinement fixed-point iterations per level (0: off).
    pub refine_iterations: Option<usize>,
    /// SOR sweeps per fixed-point iteration of the variational refinement.
    pub sor_iterations: Option<usize>,
    /// Gauss-Newton iterations per patch on the finest level searched.
    pub finest_iterations: Option<usize>,
    /// Consecutive Gauss-Newton steps whose SSD does not fall after which a patch stops (0:
    /// never; 1 is OpenCV's rule).
    pub patience: Option<usize>,
    /// Share of the first minimum's SSD a displacement found after the SSD rose must get under
    /// to replace it (1: the least SSD visited wins; 0: the first minimum always stays).
    pub escape_ratio: Option<f32>,
}

impl DisArgs {
    /// A preset with no overrides.
    pub fn preset(preset: crate::flow::dis::Preset) -> Self {
        DisArgs {
            preset,
            finest_level: None,
            patch: None,
            stride: None,
            iterations: None,
            refine_iterations: None,
            sor_iterations: None,
            finest_iterations: None,
            patience: None,
            escape_ratio: None,
        }
    }

    /// The estimator these options describe.
    pub fn build(&self) -> Result<crate::flow::dis::Dis, AppError> {
        let mut d = self.preset.dis();
        d.finest_level = self.finest_level.unwrap_or(d.finest_level);
        d.patch = self.patch.unwrap_or(d.patch);
        d.stride = self.stride.unwrap_or(d.stride);
        d.iterations = self.iterations.unwrap_or(d.iterations);
        d.finest_iterations = self.finest_iterations.unwrap_or(d.finest_iterations);
        d.patience = self.patience.unwrap_or(d.patience);
        d.escape_ratio = self.escape_ratio.unwrap_or(d.escape_ratio);
        if let Some(n) = self.refine_iterations {
            d.refinement.fixed_point_iterations = n;
        }
        if let Some(n) = self.sor_iterations {
            d.refinement.sor_iterations = n;
        }
        if !(0.0..=1.0).contains(&d.escape_ratio) {
            return Err(AppError::Estimator(format!(
                "--escape-ratio {}: a share of the first minimum's SSD, from 0 to 1",
                d.escape_ratio
            )));
        }
        if d.patch < 2 || d.stride == 0 {
            return Err(AppError::Estimator(format!(
                "--patch {} --stride {}: the patch needs at least 2 pixels and the stride 1",
                d.patch, d.stride
            )));
        }
        Ok(d)
    }
}

/// Folder under a demo root where `flowret demo` writes the peg-world source data.
pub const DEMO_SOURCE_DIR: &str = "_source";

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(u32, u32), AppError> {
    let (w, h) = s.split_once('x').ok_or_else(|| AppError::Size(s.into()))?;
    match (w.parse(), h.parse()) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(AppError::Size(s.into())),
    }
}
