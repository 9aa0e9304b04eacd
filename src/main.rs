//! The `flowret` command line: parses arguments and calls [`flowret::app`].

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use cli::output::{emit, Gc, Status};
use flowret::app;
use flowret::bench::PeerScript;
use flowret::job::OnError;
use flowret::sql::OutputFormat;
use flowret::stages::ingest::SourceFormat;

#[derive(Parser)]
#[command(
    name = "flowret",
    version,
    about = "Find the robot frames that move like your demonstrations (FlowRetrieval as data infrastructure)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Ingest source files (RLDS TFRecord shards, LIBERO / robomimic HDF5, LeRobot v3.0 datasets) into frames/ and episodes/ Parquet.
    Ingest {
        /// Dataset root: a local folder or file://, s3://, gs://, az:// URL.
        #[arg(long)]
        root: String,
        /// Name of the dataset in the root (the `dataset=` partition).
        #[arg(long)]
        dataset: String,
        /// Source format.
        #[arg(long, value_parser = cli::flags::choice::<SourceFormat>())]
        format: SourceFormat,
        /// Mapping to canonical columns (droid, bridge, generic); default: from the dataset's name.
        #[arg(long)]
        mapping: Option<String>,
        /// HDF5: flip camera pictures vertically (LIBERO stores them upside down, opengl
        /// convention). Off by default: pixels are kept as stored and the convention recorded.
        #[arg(long)]
        flip_images: bool,
        #[command(flatten)]
        job: JobArgs,
        /// RLDS: TFDS version folders (dataset_info.json, features.json, shards). HDF5: files or
        /// folders of *.hdf5. LeRobot: the dataset folder (meta/, data/).
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
    /// Optical flow of every frame of one camera (t to min(t+k, T-1)) into the flows table.
    Flow {
        /// Dataset root: a local folder or file://, s3://, gs://, az:// URL.
        #[arg(long)]
        root: String,
        /// Datasets to process (`--dataset a b` or repeated; default: every dataset with frames).
        #[arg(long, num_args = 1..)]
        dataset: Vec<String>,
        /// Camera column (default: each dataset's primary camera).
        #[arg(long)]
        camera: Option<String>,
        /// Frame gap k.
        #[arg(long, default_value_t = flowret::stages::flow::DEFAULT_K)]
        k: usize,
        /// Flow resolution: N (N x N) or WxH.
        #[arg(long, default_value_t = flowret::stages::flow::DEFAULT_SIZE.to_string())]
        size: String,
        /// Block-mean factor from the estimated field to the stored one (default: down to
        /// 64 px, the motion VAE's input side; 1 stores the field whole).
        #[arg(long)]
        store_pool: Option<u32>,
        /// Number format of the stored field.
        #[arg(long, value_parser = cli::flags::choice::<flowret::stages::flow::Precision>(), default_value_t = flowret::stages::flow::Precision::F16)]
        precision: flowret::stages::flow::Precision,
        /// What of each picture the estimator sees: luma, or luma and two opponent-colour
        /// planes searched apart and fused per pixel (three searches a pair).
        #[arg(long, value_parser = cli::flags::choice::<flowret::flow::color::ColorMode>(), default_value_t = flowret::flow::color::ColorMode::Luma)]
        color: flowret::flow::color::ColorMode,
        #[command(flatten)]
        dis: cli::flags::dis::DisFlags,
        #[command(flatten)]
        job: JobArgs,
    },
    /// Train the motion VAE on the flows table, or Behavior Retrieval's image-action VAE on
    /// the frames table (checkpointed: a killed run resumes).
    TrainVae {
        /// Dataset root: a local folder or file://, s3://, gs://, az:// URL.
        #[arg(long)]
        root: String,
        #[command(flatten)]
        options: cli::flags::train_vae::TrainVaeFlags,
        /// Threads (default: every core).
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        fsync: bool,
        #[arg(long)]
        json: bool,
    },
    /// Prepare the policy samples `train-policy` with the same flags reads, and only that:
    /// sharded like ingest and flow, so a cluster prepares them as an array before one
    /// training process.
    PolicySamples {
        #[arg(long)]
        root: String,
        #[command(flatten)]
        options: cli::flags::train_policy::TrainPolicyFlags,
        #[command(flatten)]
        job: JobArgs,
    },
    /// Train a policy on a retrieval manifest (half target, half retrieved samples; action
    /// chunk + lambda x auxiliary flow loss), checkpointed: a killed run resumes.
    TrainPolicy {
        #[arg(long)]
        root: String,
        #[command(flatten)]
        options: cli::flags::train_policy::TrainPolicyFlags,
        /// Threads (default: every core).
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        fsync: bool,
        #[arg(long)]
        json: bool,
    },
    /// Roll a trained policy out in a simulator: success rate with a 95% interval, and PNG
    /// strips of a few rollouts.
    EvalPolicy {
        #[arg(long)]
        root: String,
        #[command(flatten)]
        options: cli::flags::eval_policy::EvalFlags,
        #[arg(long)]
        json: bool,
    },
    /// Write the HTML retrieval report (matches with their flow, composition per phase,
    /// distances with eta, loss curves, closed-loop results) under reports/.
    Report {
        #[arg(long)]
        root: String,
        /// Retrieval runs to report (`--run a b` or repeated; default: every run).
        #[arg(long = "run", num_args = 1..)]
        runs: Vec<String>,
    },
    /// Embed every flows row with a trained VAE (posterior mean) into the embeddings table.
    Embed {
        #[arg(long)]
        root: String,
        /// Model id (default: the latest trained of --input).
        #[arg(long)]
        model: Option<String>,
        /// Without --model: embed with the latest model of this input kind.
        #[arg(long, value_parser = cli::flags::choice::<flowret::model::vae::InputKind>())]
        input: Option<flowret::model::vae::InputKind>,
        /// Datasets to embed (`--dataset a b` or repeated; default: every dataset with flows,
        /// or frames for image-action models).
        #[arg(long, num_args = 1..)]
        dataset: Vec<String>,
        #[command(flatten)]
        job: JobArgs,
    },
    /// Retrieve prior frames that move like the target demos (a readable SQL file from
    /// pipelines/, parameters bound) into retrievals/<run>/manifest.parquet and summary.json.
    Retrieve {
        #[arg(long)]
        root: String,
        #[command(flatten)]
        options: cli::flags::retrieve::RetrieveFlags,
        /// Print the SQL as run (its parts included, its parameters bound) and exit.
        #[arg(long)]
        print_sql: bool,
        #[command(flatten)]
        job: JobArgs,
    },
    /// Write a retrieval run's manifest (its target frames and retrieved windows, with where
    /// each came from) as a dataset other trainers load: LeRobot v3.0.
    Export {
        #[arg(long)]
        root: String,
        #[command(flatten)]
        flags: cli::flags::export::ExportFlags,
        #[arg(long)]
        json: bool,
    },
    /// Remove the embeddings of models other than the kept ones (default: the latest trained).
    Gc {
        #[arg(long)]
        root: String,
        /// Model ids whose embeddings stay (`--keep-model a b` or repeated).
        #[arg(long, num_args = 1..)]
        keep_model: Vec<String>,
        /// Only list what would be removed.
        #[arg(long)]
        dry_run: bool,
        #[arg(long)]
        json: bool,
    },
    /// Run SQL over the root's tables (frames, episodes, flows, jobs, job_errors).
    Sql {
        #[arg(long)]
        root: String,
        #[arg(long, value_parser = cli::flags::choice::<OutputFormat>(), default_value_t = OutputFormat::Table)]
        format: OutputFormat,
        /// Write the result to this file (required for --format parquet).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The query; without one, an interactive prompt (statements end with `;`).
        query: Option<String>,
    },
    /// Show per stage units done / pending / failed and rows.
    Status {
        #[arg(long)]
        root: String,
        #[arg(long)]
        json: bool,
    },
    /// Write a synthetic RLDS dataset with DROID's feature spec (for trials and benchmarks).
    SynthRlds {
        /// Output folder (a TFDS version folder).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 4)]
        shards: usize,
        #[arg(long, default_value_t = 4)]
        episodes_per_shard: usize,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value = "synthetic_droid")]
        name: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write the peg-world demo data (target / useful / adversarial demos) as RLDS.
    DemoData {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_parser = cli::flags::choice::<app::Scale>(), default_value_t = app::Scale::Small)]
        scale: app::Scale,
        /// Camera size in pixels (square).
        #[arg(long, default_value_t = 128)]
        size: u32,
        /// Target demos (overrides the scale's count).
        #[arg(long)]
        target: Option<usize>,
        /// Useful prior demos (overrides the scale's count).
        #[arg(long)]
        useful: Option<usize>,
        /// Adversarial prior demos (overrides the scale's count).
        #[arg(long)]
        adversarial: Option<usize>,
        /// TFRecord shards of the prior set (overrides the scale's 4 / 8; one ingest unit
        /// each, so a large prior wants more).
        #[arg(long)]
        prior_shards: Option<usize>,
        /// How the environments look: peg (the demo's), textured, busy, lighting or camera
        /// (the same motion under other appearances).
        #[arg(long, default_value = "peg", value_parser = parse_scene)]
        scene: flowret::sim::look::Scene,
    },
    /// Optical flow of one image pair (DIS), as .flo and optionally a Middlebury-coloured PNG.
    FlowPair {
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        png: Option<PathBuf>,
        /// Resize both frames first (WxH).
        #[arg(long)]
        size: Option<String>,
        /// What of each picture the estimator sees: luma, or luma and two opponent-colour
        /// planes fused per pixel.
        #[arg(long, value_parser = cli::flags::choice::<flowret::flow::color::ColorMode>(), default_value_t = flowret::flow::color::ColorMode::Luma)]
        color: flowret::flow::color::ColorMode,
        #[command(flatten)]
        dis: cli::flags::dis::DisFlags,
    },
    /// One stored flow as a PNG: frame t, frame t+k, the flow laid over frame t, the flow alone.
    FlowVis {
        #[arg(long)]
        root: String,
        #[arg(long)]
        dataset: String,
        #[arg(long)]
        episode_id: String,
        #[arg(long)]
        step: u32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Accuracy (mean EPE) and speed on ground-truth pairs, in the peer script's JSON fields.
    FlowEval {
        #[arg(long)]
        pairs: PathBuf,
        #[arg(long)]
        size: Option<String>,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// What of each picture the estimator sees: luma, or luma and two opponent-colour
        /// planes fused per pixel.
        #[arg(long, value_parser = cli::flags::choice::<flowret::flow::color::ColorMode>(), default_value_t = flowret::flow::color::ColorMode::Luma)]
        color: flowret::flow::color::ColorMode,
        #[command(flatten)]
        dis: cli::flags::dis::DisFlags,
    },
    /// Run every stage of a pipeline file, skipping what is done.
    Run {
        /// The pipeline file (e.g. pipelines/demo.toml).
        file: PathBuf,
        /// Dataset root (default: the file's `root`).
        #[arg(long)]
        root: Option<String>,
    },
    /// Run the whole pipeline on generated peg-world data: ingest, flow, VAE, embeddings,
    /// retrievals, the five policies in closed loop; prints the methods table and writes the
    /// report.
    Demo {
        #[arg(long, default_value = "target/flowret-demo")]
        root: String,
        /// small: 10 target / 40 useful / 40 adversarial demos, minutes on 2 cores; full: the
        /// paper's 10 / 200 / 200 (pipelines/square_like.toml).
        #[arg(long, value_parser = cli::flags::choice::<app::Scale>(), default_value_t = app::Scale::Small)]
        scale: app::Scale,
    },
    /// Benchmarks, each beside a peer in the same run.
    #[command(subcommand)]
    Bench(Bench),
}

/// Options every job stage takes.
/// The random vectors `bench knn` and `bench retrieve` share: drawn by the FAISS peer
/// (`--write-parquet`) once per size and seed, then read by both sides.
#[derive(clap::Args)]
struct RandomVectorArgs {
    /// Random data: prior rows.
    #[arg(long, default_value_t = 1_000_000)]
    n: usize,
    /// Random data: target rows.
    #[arg(long, default_value_t = 2_000)]
    m: usize,
    /// Random data: dimension.
    #[arg(long, default_value_t = 64)]
    d: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where random data is written (reused across runs).
    #[arg(long, default_value = "target/bench/knn")]
    data: PathBuf,
    /// The peer script (FAISS), which also draws the random data [default: scripts/peers/faiss_knn.py, compiled in].
    #[arg(long)]
    peer: Option<PathBuf>,
    /// Python with faiss-cpu, numpy and pyarrow for the peer.
    #[arg(long, env = "FLOWRET_PYTHON", default_value = "python3")]
    python: String,
}

#[derive(clap::Args)]
struct JobArgs {
    /// This worker's share, i/n (also from JOB_COMPLETION_INDEX/COUNT or SLURM_ARRAY_TASK_ID/COUNT).
    #[arg(long)]
    shard: Option<String>,
    /// What to do with bad input (a record, a picture): quarantine it with its episode and go
    /// on, or stop.
    #[arg(long, value_parser = cli::flags::choice::<OnError>(), default_value_t = OnError::Skip)]
    on_error: OnError,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Flush each committed file to disk before it becomes visible (power-loss durability on
    /// local roots; commits are atomic against crashes without it).
    #[arg(long)]
    fsync: bool,
    /// Print the run summary as JSON.
    #[arg(long)]
    json: bool,
}

/// `--scene NAME`: one of the peg-world scene families.
fn parse_scene(name: &str) -> Result<flowret::sim::look::Scene, String> {
    flowret::sim::look::Scene::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = flowret::sim::look::Scene::ALL
            .iter()
            .map(|s| s.name())
            .collect();
        format!("unknown scene {name:?}; scenes: {}", names.join(", "))
    })
}

impl JobArgs {
    fn settings(&self) -> app::JobSettings {
        app::JobSettings {
            shard: self.shard.clone(),
            on_error: self.on_error,
            threads: self.threads,
            progress: !self.json,
            fsync: self.fsync,
        }
    }
}

#[derive(Subcommand)]
enum Bench {
    /// FlowRetrieval's useful share per task phase on peg-world scenes it was not tuned on
    /// (textured, busy, lighting, camera), beside a simple flow baseline (OpenCV DIS, PCA) on
    /// the same frames in the same run.
    Scenes {
        /// Scenes, comma-separated (peg, textured, busy, lighting, camera).
        #[arg(long, value_delimiter = ',', default_value = "peg,textured,busy,lighting,camera", value_parser = parse_scene)]
        scenes: Vec<flowret::sim::look::Scene>,
        /// Folder the scenes' roots are made under (kept).
        #[arg(long, default_value = "target/bench/scenes")]
        root: PathBuf,
        #[arg(long, default_value_t = 10)]
        target: usize,
        #[arg(long, default_value_t = 100)]
        useful: usize,
        #[arg(long, default_value_t = 100)]
        adversarial: usize,
        /// Flow frame gap, for flowret and the baseline.
        #[arg(long, default_value_t = 2)]
        k: u32,
        /// What of each picture flowret's flow stage sees (`flow --color`).
        #[arg(long, value_parser = cli::flags::choice::<flowret::flow::color::ColorMode>(), default_value_t = flowret::flow::color::ColorMode::Luma)]
        color: flowret::flow::color::ColorMode,
        #[arg(long, default_value_t = 0.35)]
        delta: f64,
        /// Further cuts retrieved on each scene, flowret's rows only: shares and automatic
        /// rules, comma-separated (`--cuts 0.05,0.2,density-ratio,holdout`).
        #[arg(long, value_delimiter = ',')]
        cuts: Vec<flowret::bench::scenes::Cut>,
        /// Motion VAE training steps (the demo's 300).
        #[arg(long, default_value_t = 300)]
        vae_steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        threads: Option<usize>,
        /// Python with numpy, pyarrow and opencv-python-headless for the baseline.
        #[arg(long, env = "FLOWRET_PYTHON", default_value = "python3")]
        python: String,
        /// The baseline's script [default: scripts/peers/flow_pca_baseline.py, compiled in].
        #[arg(long)]
        peer: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Every stage through the job engine on a generated peg-world prior of about N frames:
    /// wall and CPU time, frames/s, peak memory per stage and bytes per frame per table; with
    /// several sizes, checks the largest against the smallest.
    Pipeline {
        /// Prior sizes in frames, comma-separated (e.g. 100000,1000000).
        #[arg(long, value_delimiter = ',', default_value = "100000")]
        frames: Vec<u64>,
        /// Folder the roots are made under.
        #[arg(long, default_value = "target/bench/pipeline")]
        root: PathBuf,
        /// Keep each size's root.
        #[arg(long)]
        keep: bool,
        /// Training steps of the motion VAE (fixed whatever N).
        #[arg(long, default_value_t = 300)]
        vae_steps: u64,
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Bytes per frame of a flows table under each encoding (grid, number format, byte-split
    /// or plain), with the error each adds; the root's flows must be stored whole in f32.
    FlowStorage {
        /// Dataset root whose flows were written with `--store-pool 1 --precision f32`.
        #[arg(long)]
        root: String,
        /// Datasets to measure (`--dataset a b` or repeated; default: every dataset with flows).
        #[arg(long, num_args = 1..)]
        dataset: Vec<String>,
        /// Folder the variants are written to (emptied first, removed after).
        #[arg(long, default_value = "target/bench/flow-storage")]
        scratch: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Ingest throughput on a generated RLDS set beside `cat` of the same files.
    Ingest {
        /// Folder for the generated set (reused across runs).
        #[arg(long, default_value = "target/bench/rlds")]
        data: PathBuf,
        /// Folder for the benchmark's dataset root (emptied first).
        #[arg(long, default_value = "target/bench/root")]
        root: PathBuf,
        #[arg(long, default_value_t = 1024)]
        size_mib: u64,
        #[arg(long, default_value_t = 16)]
        shards: usize,
        #[arg(long, default_value_t = 100)]
        steps: usize,
        #[arg(long)]
        threads: Option<usize>,
    },
    /// flowret's DIS presets beside OpenCV's (the peer script) on the same resized pairs:
    /// EPE, and pairs per second on one and two threads.
    Flow {
        /// Ground-truth pairs (FlyingChairs `*-img0/*-img1/*-gt.flo` or mmflow naming).
        #[arg(long, default_value = "../shared/fixtures/flow/flyingchairs")]
        pairs: PathBuf,
        /// Sizes (WxH), comma-separated.
        #[arg(long, default_value = "128x128,256x256")]
        sizes: String,
        /// The peer script (OpenCV DIS) [default: scripts/peers/dis_flow_eval.py, compiled in].
        #[arg(long)]
        peer: Option<PathBuf>,
        /// Python with opencv-python-headless for the peer.
        #[arg(long, env = "FLOWRET_PYTHON", default_value = "python3")]
        python: String,
        /// Run flowret alone.
        #[arg(long)]
        no_peer: bool,
        /// Timed repetitions on each side (the best is kept).
        #[arg(long, default_value_t = 20)]
        repeat: usize,
        #[arg(long)]
        json: bool,
    },
    /// The retrieval kernel (each prior vector's distance to its nearest target) beside FAISS's
    /// exact search on the same Parquet files. Prints one JSON object per thread count with the
    /// peer's fields (n, m, d, seconds, pairs_per_s, gflops, checksum) and the peer's figures.
    Knn {
        /// Prior vectors (a Parquet file or folder); default: random data drawn by the peer.
        #[arg(long, requires = "target")]
        prior: Option<PathBuf>,
        /// Target vectors (a Parquet file or folder).
        #[arg(long, requires = "prior")]
        target: Option<PathBuf>,
        /// The vector column (FixedSizeList<Float32, D>).
        #[arg(long, default_value = "z")]
        column: String,
        #[command(flatten)]
        random: RandomVectorArgs,
        /// Thread counts, comma-separated.
        #[arg(long, default_value = "1", value_delimiter = ',')]
        threads: Vec<usize>,
        /// Timed runs per side (the best is kept).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Writes the distances (and nearest target index) in prior order as Parquet.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run flowret alone (needs --prior and --target).
        #[arg(long)]
        no_peer: bool,
        /// A table instead of JSON.
        #[arg(long)]
        table: bool,
    },
    /// A whole `flowret retrieve` run (SQL, kernel, ranking, join to frames, manifest) beside the
    /// bare kernel on the same vectors (the knn benchmark's random data, in a synthetic root).
    Retrieve {
        #[command(flatten)]
        random: RandomVectorArgs,
        /// Folder for the synthetic root.
        #[arg(long, default_value = "target/bench/retrieve")]
        root: PathBuf,
        #[arg(long, default_value_t = 0.35)]
        delta: f64,
        #[arg(long, default_value_t = 2)]
        repeat: usize,
        /// Also time each `retrieve --delta auto` rule beside top delta (paired runs).
        #[arg(long)]
        rules: bool,
        /// Also time `retrieve --unit subtrajectory` beside top delta (paired runs).
        #[arg(long)]
        subtrajectory: bool,
        #[arg(long)]
        json: bool,
    },
    /// The motion VAE's training samples/s and encoding frames/s on 1 and 2 threads beside the
    /// JAX/Flax peer (the same network) at each flow size.
    Vae {
        /// Flow sizes (square), comma-separated.
        #[arg(long, default_value = "64,128", value_delimiter = ',')]
        sizes: Vec<usize>,
        #[arg(long, default_value_t = 64)]
        latent: usize,
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Timed steps per measurement.
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Thread counts, comma-separated.
        #[arg(long, default_value = "1,2", value_delimiter = ',')]
        threads: Vec<usize>,
        /// The peer script (JAX/Flax) [default: scripts/peers/flax_vae.py, compiled in].
        #[arg(long)]
        peer: Option<PathBuf>,
        /// Python with jax, flax and optax for the peer.
        #[arg(long, env = "FLOWRET_PYTHON", default_value = "python3")]
        python: String,
        /// Run flowret alone.
        #[arg(long)]
        no_peer: bool,
        #[arg(long)]
        json: bool,
    },
}

/// The peer script to run: the user's `--peer`, else flowret's compiled-in copy.
fn peer_script(given: Option<PathBuf>, shipped: PeerScript) -> anyhow::Result<PathBuf> {
    match given {
        Some(path) => Ok(path),
        None => Ok(shipped.path()?),
    }
}

/// `(python, script)` of a bench's peer, `None` with `--no-peer`.
fn peer_pair(
    no_peer: bool,
    python: String,
    given: Option<PathBuf>,
    shipped: PeerScript,
) -> anyhow::Result<Option<(String, PathBuf)>> {
    if no_peer {
        return Ok(None);
    }
    Ok(Some((python, peer_script(given, shipped)?)))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Ingest {
            root,
            dataset,
            format,
            mapping,
            flip_images,
            job,
            paths,
        } => {
            let json = job.json;
            let args = app::IngestArgs {
                fsync: job.fsync,
                flip_images,
                root,
                dataset,
                format,
                paths,
                mapping,
                shard: job.shard,
                on_error: job.on_error,
                threads: job.threads,
                progress: !json,
            };
            let report = app::ingest(&args)?;
            for m in &report.missing_shards {
                eprintln!("warning: listed in dataset_info.json but not present: {m}");
            }
            emit(&report, json)?;
            units_failed(&report.run)?;
        }
        Command::Flow {
            root,
            dataset,
            camera,
            k,
            size,
            store_pool,
            precision,
            color,
            dis,
            job,
        } => {
            let json = job.json;
            let size = app::parse_flow_size(&size)?;
            let args = app::FlowArgs {
                root,
                options: flowret::stages::flow::FlowOptions {
                    datasets: dataset,
                    camera,
                    k,
                    size,
                    store_pool: store_pool
                        .unwrap_or_else(|| flowret::stages::flow::default_store_pool(size)),
                    precision,
                    color,
                },
                dis: dis.into(),
                shard: job.shard,
                on_error: job.on_error,
                threads: job.threads,
                progress: !json,
                fsync: job.fsync,
            };
            let run = app::flow(&args)?;
            emit(&run, json)?;
            units_failed(&run)?;
        }
        Command::TrainVae {
            root,
            options,
            threads,
            fsync,
            json,
        } => {
            // One unit: a failed training is the command's failure.
            let settings = app::JobSettings {
                threads,
                progress: !json,
                fsync,
                on_error: flowret::job::OnError::Fail,
                ..Default::default()
            };
            let report = app::train_vae(&root, options.into(), &settings)?;
            emit(&report, json)?;
        }
        Command::PolicySamples { root, options, job } => {
            let json = job.json;
            let run = app::policy_samples(&root, &options.into(), &job.settings())?;
            emit(&run, json)?;
            units_failed(&run)?;
        }
        Command::TrainPolicy {
            root,
            options,
            threads,
            fsync,
            json,
        } => {
            let settings = app::JobSettings {
                threads,
                progress: !json,
                fsync,
                on_error: flowret::job::OnError::Fail,
                ..Default::default()
            };
            let report = app::train_policy(&root, options.into(), &settings)?;
            emit(&report, json)?;
        }
        Command::EvalPolicy {
            root,
            options,
            json,
        } => {
            let report = app::eval_policy(&root, &options.into())?;
            emit(&report, json)?;
        }
        Command::Report { root, runs } => {
            println!("{}", app::report(&root, &runs)?);
        }
        Command::Embed {
            root,
            model,
            input,
            dataset,
            job,
        } => {
            let json = job.json;
            let run = app::embed(&root, model.as_deref(), input, &dataset, &job.settings())?;
            emit(&run, json)?;
            units_failed(&run)?;
        }
        Command::Retrieve {
            root,
            options,
            print_sql,
            job,
        } => {
            if print_sql {
                print!("{}", app::retrieve_sql(&root, &options.clone().into())?);
                return Ok(());
            }
            let json = job.json;
            let report = app::retrieve(&root, &options.into(), &job.settings())?;
            emit(&report, json)?;
            units_failed(&report.run)?;
        }
        Command::Export { root, flags, json } => {
            let report = match flags.format {
                flowret::export::Format::Lerobot => app::export_lerobot(&root, &flags.into())?,
            };
            emit(&report, json)?;
        }
        Command::Gc {
            root,
            keep_model,
            dry_run,
            json,
        } => {
            let summary = app::gc(&root, &keep_model, dry_run)?;
            emit(
                &Gc {
                    summary: &summary,
                    dry_run,
                },
                json,
            )?;
        }
        Command::Sql {
            root,
            format,
            out,
            query,
        } => match (query, out) {
            (None, Some(_)) => anyhow::bail!("--out needs a query"),
            (None, None) => cli::prompt::sql_prompt(&root, format)?,
            (Some(query), Some(out)) => {
                let (rows, warnings) = app::sql_to_file(&root, &query, format, &out)?;
                for w in warnings {
                    eprintln!("warning: {w}");
                }
                eprintln!("wrote {rows} rows to {}", out.display());
            }
            (Some(query), None) => {
                let (out, warnings) = app::sql(&root, &query, format)?;
                for w in warnings {
                    eprintln!("warning: {w}");
                }
                print!("{out}");
            }
        },
        Command::Status { root, json } => {
            let stages = app::status(&root)?;
            emit(
                &Status {
                    root: &root,
                    stages: &stages,
                },
                json,
            )?;
        }
        Command::SynthRlds {
            out,
            shards,
            episodes_per_shard,
            steps,
            name,
            seed,
        } => {
            let o = flowret::sources::synth::SynthOptions {
                name,
                shards,
                episodes_per_shard,
                steps_per_episode: steps,
                seed,
                ..Default::default()
            };
            let files =
                flowret::sources::synth::write_rlds(&out, &o).map_err(app::AppError::from)?;
            println!("wrote {} shards to {}", files.len(), out.display());
        }
        Command::DemoData {
            out,
            seed,
            scale,
            size,
            target,
            useful,
            adversarial,
            prior_shards,
            scene,
        } => {
            let r = app::demo_data_counts(
                &out,
                seed,
                scale,
                size,
                [target, useful, adversarial],
                prior_shards,
                scene,
            )?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::FlowPair {
            a,
            b,
            out,
            png,
            size,
            color,
            dis,
        } => {
            let size = size.as_deref().map(app::parse_size).transpose()?;
            let dis = app::DisArgs::from(dis).build()?;
            let f = flowret::flow::eval::flow_pair(&dis, &a, &b, &out, png.as_deref(), size, color)
                .map_err(app::AppError::from)?;
            println!("wrote {} ({}x{})", out.display(), f.width, f.height);
        }
        Command::FlowVis {
            root,
            dataset,
            episode_id,
            step,
            out,
        } => {
            let (w, h) = app::flow_vis(&root, &dataset, &episode_id, step, &out)?;
            println!("wrote {} ({w}x{h})", out.display());
        }
        Command::FlowEval {
            pairs,
            size,
            threads,
            repeat,
            color,
            dis,
        } => {
            let size = size.as_deref().map(app::parse_size).transpose()?;
            let dis = app::DisArgs::from(dis).build()?;
            let r = flowret::flow::eval::evaluate(&dis, &pairs, size, color, threads, repeat)
                .map_err(app::AppError::from)?;
            println!("{}", serde_json::to_string(&r)?);
        }
        Command::Run { file, root } => {
            let p = flowret::pipeline::Pipeline::from_file(&file)?;
            print!("{}", flowret::pipeline::run(&p, &file, root.as_deref())?);
        }
        Command::Demo { root, scale } => print!("{}", flowret::pipeline::demo(&root, scale)?),
        Command::Bench(Bench::Ingest {
            data,
            root,
            size_mib,
            shards,
            steps,
            threads,
        }) => {
            let exe = std::env::current_exe().context("locating the flowret binary")?;
            let o = flowret::bench::ingest::IngestBenchOptions {
                data_dir: data,
                root_dir: root,
                size_mib,
                shards,
                steps_per_episode: steps,
                threads,
            };
            let report = flowret::bench::ingest::run(&exe, &o)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        Command::Bench(Bench::Scenes {
            scenes,
            root,
            target,
            useful,
            adversarial,
            k,
            color,
            delta,
            cuts,
            vae_steps,
            seed,
            threads,
            python,
            peer,
            json,
        }) => {
            let exe = std::env::current_exe().context("locating the flowret binary")?;
            let o = flowret::bench::scenes::ScenesBenchOptions {
                scenes,
                root,
                target,
                useful,
                adversarial,
                k,
                color,
                delta,
                cuts,
                vae_steps,
                seed,
                threads,
                python,
                peer: peer_script(peer, PeerScript::FlowPcaBaseline)?,
            };
            let report = flowret::bench::scenes::run(&exe, &o)?;
            emit(&report, json)?;
        }
        Command::Bench(Bench::Pipeline {
            frames,
            root,
            keep,
            vae_steps,
            threads,
            json,
        }) => {
            let exe = std::env::current_exe().context("locating the flowret binary")?;
            let o = flowret::bench::pipeline::PipelineBenchOptions {
                frames,
                root,
                keep,
                vae_steps,
                threads,
            };
            let report = flowret::bench::pipeline::run(&exe, &o)?;
            emit(&report, json)?;
        }
        Command::Bench(Bench::FlowStorage {
            root,
            dataset,
            scratch,
            json,
        }) => {
            let o = flowret::bench::flow_storage::FlowStorageOptions {
                root,
                datasets: dataset,
                scratch,
            };
            let report = flowret::bench::flow_storage::run(&o)?;
            emit(&report, json)?;
        }
        Command::Bench(Bench::Flow {
            pairs,
            sizes,
            peer,
            python,
            no_peer,
            repeat,
            json,
        }) => {
            let o = flowret::bench::flow::FlowBenchOptions {
                pairs,
                sizes: sizes
                    .split(',')
                    .map(app::parse_size)
                    .collect::<Result<_, _>>()?,
                peer: peer_pair(no_peer, python, peer, PeerScript::DisFlowEval)?,
                repeat,
            };
            let report = flowret::bench::flow::run(&o)?;
            emit(&report, json)?;
        }
        Command::Bench(Bench::Knn {
            prior,
            target,
            column,
            random: r,
            threads,
            repeat,
            out,
            no_peer,
            table,
        }) => {
            let o = flowret::bench::knn::KnnBenchOptions {
                files: prior.zip(target),
                random: (r.n, r.m, r.d, r.seed),
                data_dir: r.data,
                column,
                threads,
                repeat,
                out,
                peer: peer_pair(no_peer, r.python, r.peer, PeerScript::FaissKnn)?,
            };
            let rows = flowret::bench::knn::run(&o)?;
            if table {
                print!("{}", flowret::bench::knn::format(&rows));
            } else {
                for r in &rows {
                    println!("{}", serde_json::to_string(r)?);
                }
            }
        }
        Command::Bench(Bench::Retrieve {
            random: r,
            root,
            delta,
            repeat,
            rules,
            subtrajectory,
            json,
        }) => {
            let o = flowret::bench::retrieve::RetrieveBenchOptions {
                data: flowret::bench::knn::KnnBenchOptions {
                    files: None,
                    random: (r.n, r.m, r.d, r.seed),
                    data_dir: r.data,
                    column: "z".into(),
                    threads: vec![],
                    repeat,
                    out: None,
                    peer: peer_pair(false, r.python, r.peer, PeerScript::FaissKnn)?,
                },
                root_dir: root,
                delta,
                repeat,
                rules,
                subtrajectory,
            };
            let r = flowret::bench::retrieve::run(&o)?;
            emit(&r, json)?;
        }
        Command::Bench(Bench::Vae {
            sizes,
            latent,
            batch,
            steps,
            threads,
            peer,
            python,
            no_peer,
            json,
        }) => {
            let o = flowret::bench::vae::VaeBenchOptions {
                sizes,
                latent,
                batch,
                steps,
                threads,
                peer: peer_pair(no_peer, python, peer, PeerScript::FlaxVae)?,
            };
            let report = flowret::bench::vae::run(&o)?;
            emit(&report, json)?;
        }
    }
    Ok(())
}

/// The error and its causes on one line, each cause once: the library's errors already name
/// their source in their own message (`path: cannot read: <io error>`), so a cause whose text
/// the line holds is not repeated.
fn error_line(e: &anyhow::Error) -> String {
    let mut line = e.to_string();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
    }
    line
}

/// A stage run whose units failed is the command's failure, after its summary is printed: a
/// script or a scheduler's `afterok` must not take a stage with missing outputs for a finished
/// one. (Bad records quarantined under `--on-error skip` are not failed units.)
fn units_failed(run: &flowret::job::RunSummary) -> anyhow::Result<()> {
    if run.units_failed == 0 {
        return Ok(());
    }
    anyhow::bail!(
        "{}: {} of {} units failed and committed nothing (the first: {}); all their errors are in \
         _jobs/{}/errors.jsonl (`flowret sql \"SELECT * FROM job_errors\"`); run the same command \
         again to retry them",
        run.stage,
        run.units_failed,
        run.units_owned,
        run.first_failure.as_deref().unwrap_or("not recorded"),
        run.stage
    )
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_line(&e));
            ExitCode::FAILURE
        }
    }
}
