//! The `flowret train-vae` flags: [`TrainVaeOptions`] as the command line spells them.

use flowret::model::adam::AdamConfig;
use flowret::model::vae::{Arch, InputKind, DEFAULT_BETA};
use flowret::stages::train_vae::*;

/// The `flowret train-vae` flags: [`TrainVaeOptions`] as the command line spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainVaeFlags {
    /// Datasets to train on (`--dataset a b` or repeated; default: every dataset with flows,
    /// or with frames for image-action models).
    #[arg(long = "dataset", num_args = 1..)]
    datasets: Vec<String>,
    /// What the model reads: flow (FlowRetrieval's motion VAE) or image-action (Behavior
    /// Retrieval's VAE over a camera's pictures and the actions).
    #[arg(long, value_parser = crate::cli::flags::choice::<InputKind>(), default_value_t = InputKind::Flow)]
    input: InputKind,
    /// Camera of image-action models (default: each frames file's primary camera).
    #[arg(long)]
    camera: Option<String>,
    /// Side image-action pictures are resized to (the model input is side x side).
    #[arg(long, default_value_t = CPU_INPUT_SIDE)]
    image_side: usize,
    #[arg(long, default_value_t = DEFAULT_STEPS)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = DEFAULT_BATCH)]
    batch: usize,
    #[arg(long, value_parser = crate::cli::flags::choice::<Arch>(), default_value_t = Arch::Small)]
    arch: Arch,
    /// Latent dimension D of the embedding.
    #[arg(long, default_value_t = DEFAULT_LATENT)]
    latent: usize,
    /// Encoder widths, comma-separated (default: small 32,64,128,256; resnet18's stage widths
    /// 64,128,256,512; the decoder mirrors them).
    #[arg(long, value_delimiter = ',')]
    channels: Option<Vec<usize>>,
    /// Average-pooling factor from stored flows to the model input (default: down to
    /// [`CPU_INPUT_SIDE`] px).
    #[arg(long)]
    pool: Option<usize>,
    /// Multiplier of flow values before the encoder (default: 1 / RMS of the first chunk's
    /// training flows).
    #[arg(long)]
    input_scale: Option<f32>,
    #[arg(long, default_value_t = AdamConfig::default().lr)]
    lr: f64,
    /// Linear warm-up steps (default: 5% of --steps, at most the authors' 2,000).
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// Decoupled weight decay (AdamW; 0 = Adam).
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// KL weight.
    #[arg(long, default_value_t = DEFAULT_BETA)]
    beta: f64,
    #[arg(long, default_value_t = DEFAULT_EVERY)]
    checkpoint_every: u64,
    #[arg(long, default_value_t = DEFAULT_EVERY)]
    eval_every: u64,
    /// Share of episodes held out for validation.
    #[arg(long, default_value_t = DEFAULT_VAL_FRACTION)]
    val_fraction: f64,
    /// Most validation rows evaluated.
    #[arg(long, default_value_t = DEFAULT_VAL_ROWS)]
    val_rows: usize,
    /// Memory for buffered training rows, in MiB.
    #[arg(long, default_value_t = DEFAULT_BUFFER_MIB)]
    buffer_mib: usize,
}

impl From<TrainVaeFlags> for TrainVaeOptions {
    fn from(f: TrainVaeFlags) -> Self {
        TrainVaeOptions {
            datasets: f.datasets,
            input: f.input,
            camera: f.camera,
            image_side: f.image_side,
            steps: f.steps,
            seed: f.seed,
            batch: f.batch,
            arch: f.arch,
            latent: f.latent,
            channels: f.channels,
            pool: f.pool,
            input_scale: f.input_scale,
            lr: f.lr,
            warmup_steps: f.warmup_steps,
            weight_decay: f.weight_decay,
            beta: f.beta,
            checkpoint_every: f.checkpoint_every,
            eval_every: f.eval_every,
            val_fraction: f.val_fraction,
            val_rows: f.val_rows,
            buffer_mib: f.buffer_mib,
        }
    }
}
