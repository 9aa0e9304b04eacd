//! The `flowret train-policy` and `policy-samples` flags: [`TrainPolicyOptions`] as the command line spells them.

use flowret::model::adam::AdamConfig;
use flowret::model::diffusion::DEFAULT_DIFFUSION_STEPS;
use flowret::model::policy::*;
use flowret::stages::train_policy::samples::Weighting;
use flowret::stages::train_policy::*;

/// The `flowret train-policy` and `policy-samples` flags: [`TrainPolicyOptions`] as the command line spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainPolicyFlags {
    /// The retrieval run whose manifest to train on (`retrievals/<run>/manifest.parquet`).
    #[arg(long)]
    manifest: String,
    /// The policy's name, its folder under `policies/` (default: the manifest's run).
    #[arg(long)]
    name: Option<String>,
    #[arg(long, default_value_t = DEFAULT_STEPS)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = DEFAULT_BATCH)]
    batch: usize,
    /// Share of each batch drawn from the target rows, the rest from the retrieved rows
    /// (1: the target alone, plain BC).
    #[arg(long, default_value_t = DEFAULT_TARGET_SHARE)]
    target_share: f64,
    /// lambda, the weight of the auxiliary flow loss (0: no flow decoder loss).
    #[arg(long, default_value_t = DEFAULT_FLOW_WEIGHT)]
    flow_weight: f64,
    /// Whether retrieved samples enter the action loss (false: flow loss only, as the paper
    /// does when the prior's viewpoints differ).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    retrieved_actions: bool,
    /// How retrieved frames are drawn: uniform, or in proportion to the manifest's `weight`
    /// (the density ratio of `retrieve --delta auto`; 1 for a hard cut).
    // Left out of the run's identity at its default.
    #[arg(long, value_parser = crate::cli::flags::choice::<Weighting>(), default_value_t = Weighting::Uniform)]
    weighting: Weighting,
    /// Feed the frames' `state` vector to the action head (off by default: pictures only).
    #[arg(long)]
    use_state: bool,
    /// Camera (default: each frames file's primary camera).
    #[arg(long)]
    camera: Option<String>,
    #[arg(long, default_value_t = DEFAULT_IMAGE_SIDE)]
    image_side: usize,
    #[arg(long, default_value_t = DEFAULT_FLOW_SIDE)]
    flow_side: usize,
    /// Actions predicted per observation.
    #[arg(long, default_value_t = DEFAULT_CHUNK)]
    chunk: usize,
    /// The visual encoder: `small` (fused CPU convolutions) or `resnet18` (GroupNorm
    /// ResNet-18 on candle's convolutions, for accelerators; it has ResNet-18's own widths).
    // Left out of the run's identity at its default, like `head`.
    #[arg(long, value_parser = crate::cli::flags::choice::<EncoderKind>(), default_value_t = EncoderKind::Small)]
    encoder: EncoderKind,
    /// Widths of the small encoder, comma-separated (one stride-2 layer each).
    #[arg(long, value_delimiter = ',', default_values_t = DEFAULT_CHANNELS.to_vec())]
    channels: Vec<usize>,
    #[arg(long, default_value_t = DEFAULT_HIDDEN)]
    hidden: usize,
    /// The action head: `mlp` regression, or `diffusion` (DDPM over the chunk, the authors').
    // Left out of the run's identity at its default, so runs from before the switch keep their
    // ids (and their trained policies).
    #[arg(long, value_parser = crate::cli::flags::choice::<HeadKind>(), default_value_t = HeadKind::Mlp)]
    head: HeadKind,
    /// Denoising steps of the diffusion head (training and sampling).
    #[arg(long, default_value_t = DEFAULT_DIFFUSION_STEPS)]
    diffusion_steps: usize,
    #[arg(long, default_value_t = AdamConfig::default().lr)]
    lr: f64,
    /// Linear warm-up steps (default: 5% of --steps).
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// Decoupled weight decay (AdamW; 0 = Adam).
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    #[arg(long, default_value_t = DEFAULT_EVERY)]
    checkpoint_every: u64,
    /// Memory for buffered samples of each stream, in MiB.
    #[arg(long, default_value_t = DEFAULT_BUFFER_MIB)]
    buffer_mib: usize,
}

impl From<TrainPolicyFlags> for TrainPolicyOptions {
    fn from(f: TrainPolicyFlags) -> Self {
        TrainPolicyOptions {
            manifest: f.manifest,
            name: f.name,
            steps: f.steps,
            seed: f.seed,
            batch: f.batch,
            target_share: f.target_share,
            flow_weight: f.flow_weight,
            retrieved_actions: f.retrieved_actions,
            weighting: f.weighting,
            use_state: f.use_state,
            camera: f.camera,
            image_side: f.image_side,
            flow_side: f.flow_side,
            chunk: f.chunk,
            encoder: f.encoder,
            channels: f.channels,
            hidden: f.hidden,
            head: f.head,
            diffusion_steps: f.diffusion_steps,
            lr: f.lr,
            warmup_steps: f.warmup_steps,
            weight_decay: f.weight_decay,
            checkpoint_every: f.checkpoint_every,
            buffer_mib: f.buffer_mib,
        }
    }
}
