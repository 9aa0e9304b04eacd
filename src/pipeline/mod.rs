//! Pipeline files (`pipelines/*.toml`): the stages of a job written out, run in order by
//! `flowret run`, each skipping what is already done.
//!
//! Unknown keys and bad values are rejected with the file, the line and what is allowed.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::app::{self, AppError, IngestArgs, Scale};
use crate::flow::dis::Preset;
use crate::job::OnError;
use crate::stages::flow::Precision;
use crate::stages::ingest::SourceFormat;

/// Errors reading a pipeline file.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Includes the line and column, and for an unknown key the keys allowed there.
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: ${{root}} is used but the root {root} is not a local folder")]
    RemoteRoot { path: PathBuf, root: String },
    /// A stage the pipeline ran failed (its own message names what).
    #[error(transparent)]
    App(#[from] AppError),
}

/// A pipeline file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pipeline {
    /// Dataset root used when `--root` is not given.
    pub root: Option<String>,
    /// Data generators run first (skipped when their output exists).
    #[serde(default)]
    pub generate: Vec<Generate>,
    /// Ingest jobs, in order.
    #[serde(default)]
    pub ingest: Vec<Ingest>,
    /// Flow jobs, in order, after every ingest.
    #[serde(default)]
    pub flow: Vec<Flow>,
    /// VAE trainings, in order, after every flow job (keys: the `train-vae` options).
    #[serde(default)]
    pub train_vae: Vec<crate::stages::train_vae::TrainVaeOptions>,
    /// Embedding jobs, after every training.
    #[serde(default)]
    pub embed: Vec<Embed>,
    /// Retrieval runs, after every embedding job (keys: the `retrieve` options; `sql` is
    /// relative to this file, `model` defaults to the model this file trained).
    #[serde(default)]
    pub retrieve: Vec<crate::stages::retrieve::RetrieveOptions>,
    /// Policy trainings, after every retrieval (keys: the `train-policy` options; `manifest`
    /// names a retrieval run).
    #[serde(default)]
    pub train_policy: Vec<crate::stages::train_policy::TrainPolicyOptions>,
    /// Closed-loop evaluations, after every training (keys: the `eval-policy` options).
    #[serde(default)]
    pub eval_policy: Vec<crate::stages::eval_policy::EvalOptions>,
}

/// An `[[embed]]` table: `flowret embed` with its options.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Embed {
    /// Model id (default: the model the last `[[train_vae]]` of this file trained for
    /// `input`).
    pub model: Option<String>,
    /// The input kind of the default model: `flow` (default) or `image-action`.
    #[serde(default)]
    pub input: crate::model::vae::InputKind,
    /// Datasets (default: every dataset with flows, or with frames for image-action models).
    #[serde(default)]
    pub datasets: Vec<String>,
}

/// A `[[flow]]` table: `flowret flow` with its options.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Flow {
    /// Datasets (default: every dataset with frames).
    #[serde(default)]
    pub datasets: Vec<String>,
    pub camera: Option<String>,
    #[serde(default = "default_k")]
    pub k: usize,
    /// `N` or `WxH`.
    #[serde(default = "default_flow_size")]
    pub size: String,
    /// Block-mean factor to the stored grid (default: down to 64 px).
    #[serde(default)]
    pub store_pool: Option<u32>,
    #[serde(default = "default_precision")]
    pub precision: Precision,
    #[serde(default = "default_preset")]
    pub preset: Preset,
    /// `luma` (the default) or `fuse`, as `flowret flow --color`.
    #[serde(default)]
    pub color: crate::flow::color::ColorMode,
}

fn default_k() -> usize {
    crate::stages::flow::DEFAULT_K
}

fn default_flow_size() -> String {
    crate::stages::flow::DEFAULT_SIZE.to_string()
}

fn default_precision() -> Precision {
    Precision::F16
}

fn default_preset() -> Preset {
    Preset::Default
}

/// Generators of source data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeneratorKind {
    /// `flowret demo-data`: the peg-world scenario.
    PegWorld,
}

/// A `[[generate]]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Generate {
    pub kind: GeneratorKind,
    pub out: String,
    #[serde(default = "default_scale")]
    pub scale: ScaleName,
    #[serde(default)]
    pub seed: u64,
}

/// `small` or `full`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleName {
    Small,
    Full,
}

fn default_scale() -> ScaleName {
    ScaleName::Small
}

/// Source formats, as pipeline files name them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormatName {
    Rlds,
    Libero,
    Robomimic,
}

/// An `[[ingest]]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ingest {
    pub dataset: String,
    pub format: FormatName,
    pub paths: Vec<String>,
    pub mapping: Option<String>,
    #[serde(default)]
    pub flip_images: bool,
}

impl Pipeline {
    /// Parses pipeline text; `path` names the file in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, PipelineError> {
        toml::from_str(text).map_err(|e| PipelineError::Invalid {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })
    }

    /// Reads a pipeline file.
    pub fn from_file(path: &Path) -> Result<Self, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|source| PipelineError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }
}

/// Expands `${root}` and resolves other relative paths against the pipeline's folder.
fn resolve(s: &str, root: &str, base: &Path, file: &Path) -> Result<PathBuf, PipelineError> {
    if s.contains("${root}") {
        let local = crate::store::Root::open(root)
            .ok()
            .and_then(|r| r.local_path().map(Path::to_path_buf));
        let local = local.ok_or_else(|| PipelineError::RemoteRoot {
            path: file.to_path_buf(),
            root: root.to_string(),
        })?;
        return Ok(PathBuf::from(
            s.replace("${root}", &local.display().to_string()),
        ));
    }
    let p = PathBuf::from(s);
    Ok(if p.is_relative() { base.join(p) } else { p })
}

/// Runs every stage of `pipeline` (read from `file`) against `root` (or the file's own root);
/// returns the report to print.
pub fn run(pipeline: &Pipeline, file: &Path, root: Option<&str>) -> Result<String, PipelineError> {
    let root = root
        .map(str::to_string)
        .or_else(|| pipeline.root.clone())
        .unwrap_or_else(|| "target/flowret".into());
    let base = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut out = String::new();
    for g in &pipeline.generate {
        let dir = resolve(&g.out, &root, &base, file)?;
        match g.kind {
            GeneratorKind::PegWorld => {
                if dir.join("peg_world_prior/1.0.0/dataset_info.json").exists() {
                    out.push_str(&format!(
                        "generate peg_world: {} exists, skipped\n",
                        dir.display()
                    ));
                    continue;
                }
                let scale = match g.scale {
                    ScaleName::Small => Scale::Small,
                    ScaleName::Full => Scale::Full,
                };
                let r = app::demo_data(
                    &dir,
                    g.seed,
                    scale,
                    crate::sim::scenario::ScenarioOptions::small(g.seed).size,
                )?;
                out.push_str(&format!(
                    "generate peg_world: {} episodes, {} frames in {} (contact sheet: {})\n",
                    r.episodes,
                    r.frames,
                    dir.display(),
                    r.contact_sheet.display()
                ));
            }
        }
    }
    for i in &pipeline.ingest {
        let paths = i
            .paths
            .iter()
            .map(|p| resolve(p, &root, &base, file))
            .collect::<Result<Vec<_>, _>>()?;
        let args = IngestArgs {
            root: root.clone(),
            dataset: i.dataset.clone(),
            format: match i.format {
                FormatName::Rlds => SourceFormat::Rlds,
                FormatName::Libero => SourceFormat::Libero,
                FormatName::Robomimic => SourceFormat::Robomimic,
            },
            paths,
            mapping: i.mapping.clone(),
            shard: None,
            on_error: OnError::Skip,
            threads: None,
            progress: true,
            fsync: false,
            flip_images: i.flip_images,
        };
        out.push_str(&app::format_ingest(&app::ingest(&args)?));
    }
    for f in &pipeline.flow {
        let size = app::parse_flow_size(&f.size)?;
        let args = app::FlowArgs {
            root: root.clone(),
            options: crate::stages::flow::FlowOptions {
                datasets: f.datasets.clone(),
                camera: f.camera.clone(),
                k: f.k,
                size,
                store_pool: f
                    .store_pool
                    .unwrap_or_else(|| crate::stages::flow::default_store_pool(size)),
                precision: f.precision,
                color: f.color,
            },
            dis: app::DisArgs::preset(f.preset),
            shard: None,
            on_error: OnError::Skip,
            threads: None,
            progress: true,
            fsync: false,
        };
        out.push_str(&app::format_run(&app::flow(&args)?));
    }
    let job = app::JobSettings {
        progress: true,
        ..Default::default()
    };
    // The model each input kind's last training produced.
    let mut trained = std::collections::BTreeMap::new();
    for t in &pipeline.train_vae {
        let train_job = app::JobSettings {
            on_error: OnError::Fail,
            ..job.clone()
        };
        let report = app::train_vae(&root, t.clone(), &train_job)?;
        out.push_str(&app::format_train(&report));
        if let Some(m) = report.model {
            trained.insert(t.input.name(), m.model_id);
        }
    }
    for e in &pipeline.embed {
        let model = e
            .model
            .clone()
            .or_else(|| trained.get(e.input.name()).cloned());
        // A model named in the file may be of either kind; the default is of `input`'s.
        let kind = e.model.is_none().then_some(e.input);
        out.push_str(&app::format_run(&app::embed(
            &root,
            model.as_deref(),
            kind,
            &e.datasets,
            &job,
        )?));
    }
    for r in &pipeline.retrieve {
        let mut r = r.clone();
        if r.model.is_none() {
            r.model = r
                .method
                .input_kind()
                .and_then(|k| trained.get(k.name()).cloned());
        }
        if let Some(sql) = &r.sql {
            if sql.is_relative() {
                r.sql = Some(base.join(sql));
            }
        }
        out.push_str(&app::format_retrieve(&app::retrieve(&root, &r, &job)?));
    }
    for t in &pipeline.train_policy {
        let train_job = app::JobSettings {
            on_error: OnError::Fail,
            ..job.clone()
        };
        out.push_str(&app::format_policy(&app::train_policy(
            &root,
            t.clone(),
            &train_job,
        )?));
    }
    for e in &pipeline.eval_policy {
        out.push_str(&app::format_eval(&app::eval_policy(&root, e)?));
    }
    Ok(out)
}

/// The demo pipeline shipped in `pipelines/demo.toml`, built in so `flowret demo` runs from any
/// folder.
pub const DEMO_PIPELINE: &str = include_str!("../../pipelines/demo.toml");

/// The paper's Square Assembly composition in peg world (`pipelines/square_like.toml`), built
/// in for `flowret demo --scale full`.
pub const SQUARE_PIPELINE: &str = include_str!("../../pipelines/square_like.toml");

/// `flowret demo`: runs the demo pipeline (`pipelines/demo.toml`, or at the paper's scale
/// `pipelines/square_like.toml`, both built in) against `root`, then shows through SQL what
/// landed, by ground-truth role and task phase, prints the methods table and writes the
/// report. Resumable like every job: a second run does no work.
pub fn demo(root: &str, scale: Scale) -> Result<String, PipelineError> {
    let (file, text) = match scale {
        Scale::Small => ("pipelines/demo.toml", DEMO_PIPELINE),
        Scale::Full => ("pipelines/square_like.toml", SQUARE_PIPELINE),
    };
    let file = std::path::Path::new(file);
    let pipeline = Pipeline::parse(text, file)?;
    let mut out = run(&pipeline, file, Some(root))?;
    // One session for every query below: each would otherwise list the root and read every
    // file's footer again.
    let opened = crate::store::Root::open(root).map_err(AppError::from)?;
    let (ctx, _) = crate::sql::open_session(&opened).map_err(AppError::from)?;
    for q in [
        "SELECT dataset, \"steps/label_role\" AS role, count(DISTINCT episode_id) AS episodes, count(*) AS frames, min(episode_len) AS min_len, max(episode_len) AS max_len FROM frames GROUP BY 1, 2 ORDER BY 1, 2",
        "SELECT \"steps/label_role\" AS role, \"steps/label_phase\" AS phase, count(*) AS frames FROM frames GROUP BY 1, 2 ORDER BY 1, 2",
        "SELECT episode_id, step, state, action, image.format AS img, image.height AS h FROM frames WHERE dataset = 'peg_target' ORDER BY episode_id, step LIMIT 3",
        "SELECT f.\"steps/label_role\" AS role, f.\"steps/label_phase\" AS phase, count(*) AS flows, round(avg(fl.mean_magnitude), 3) AS mean_px, round(avg(fl.max_magnitude), 2) AS max_px FROM frames f JOIN flows fl ON f.dataset = fl.dataset AND f.episode_id = fl.episode_id AND f.step = fl.step GROUP BY 1, 2 ORDER BY 1, 2",
        "SELECT model, split, count(*) AS rows, max(step) AS last_step, round(min(mse_px2), 4) AS best_mse_px2, round(avg(CASE WHEN step >= (SELECT max(step) FROM vae_loss) - 20 THEN mse_px2 END), 4) AS final_mse_px2 FROM vae_loss GROUP BY 1, 2 ORDER BY 1, 2",
        "SELECT model, dataset, count(*) AS embeddings, min(array_length(z)) AS dim FROM embeddings GROUP BY 1, 2 ORDER BY 1, 2",
        app::DEMO_RETRIEVAL_SHARE_SQL,
    ] {
        out.push_str(&format!("\n> {q}\n"));
        let batches = crate::store::runtime()
            .block_on(crate::sql::query(&ctx, q))
            .map_err(AppError::from)?;
        out.push_str(
            &crate::sql::format(&batches, crate::sql::OutputFormat::Table)
                .map_err(AppError::from)?,
        );
    }
    out.push('\n');
    out.push_str(&app::format_status(root, &app::status(root)?));
    let results = app::policy_results(&ctx, &opened, &pipeline.eval_policy)?;
    if !results.is_empty() {
        out.push_str("\nClosed-loop success in peg world (the paper's Square Assembly table):\n");
        out.push_str(&app::format_results(&results));
    }
    let report = crate::report::write_report(&opened, &[]).map_err(AppError::from)?;
    out.push_str(&format!("\nreport: {report}\n"));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_demo_pipeline_parses() {
        let p = Pipeline::parse(DEMO_PIPELINE, Path::new("pipelines/demo.toml")).unwrap();
        assert_eq!(p.ingest.len(), 2);
        assert_eq!(p.flow.len(), 1);
        assert_eq!(p.generate[0].kind, GeneratorKind::PegWorld);
    }

    #[test]
    fn every_shipped_pipeline_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let path = e.unwrap().path();
            if path.extension().is_some_and(|x| x == "toml") {
                let p = Pipeline::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
                // A pipeline ingests, or follows one that did (demo_cuts.toml retrieves on the
                // demo's root); every one trains a policy.
                assert!(
                    (!p.ingest.is_empty() || !p.retrieve.is_empty()) && !p.train_policy.is_empty(),
                    "{}",
                    path.display()
                );
                n += 1;
            }
        }
        assert!(n >= 5, "{n} pipelines");
        let demo = Pipeline::parse(DEMO_PIPELINE, Path::new("demo.toml")).unwrap();
        assert_eq!(demo.train_policy.len(), 5);
        assert_eq!(demo.eval_policy.len(), 5);
    }

    #[test]
    fn unknown_keys_and_bad_values_name_file_line_and_what_is_allowed() {
        let err = Pipeline::parse(
            "[[ingest]]\ndataset = \"a\"\nformat = \"rlds\"\npaths = []\nflip = true\n",
            Path::new("p.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.starts_with("p.toml: ")
                && err.contains("line 5")
                && err.contains("unknown field `flip`")
                && err.contains("flip_images"),
            "{err}"
        );
        let err = Pipeline::parse(
            "[[ingest]]\ndataset = \"a\"\nformat = \"parquet\"\npaths = []\n",
            Path::new("p.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("line 3") && err.contains("rlds") && err.contains("robomimic"),
            "{err}"
        );
    }
}
