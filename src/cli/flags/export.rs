//! `flowret export`'s flags.

use std::path::PathBuf;

use clap::Args;
use flowret::export::lerobot::LeRobotOptions;
use flowret::export::Format;

/// The flags of `flowret export`.
#[derive(Debug, Clone, Args)]
pub struct ExportFlags {
    /// The retrieval run whose manifest is exported (`retrievals/<run>/manifest.parquet`).
    #[arg(long)]
    pub run: String,
    #[arg(long, value_parser = super::choice::<Format>(), default_value_t = Format::default())]
    pub format: Format,
    /// The dataset folder to create (refused if it exists; written whole or not at all).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera exported as `observation.images.<camera>` (default: the target dataset's
    /// primary camera).
    #[arg(long)]
    pub camera: Option<String>,
    /// Also export each frame's flow field as `observation.flow` (side x side x 2, pixels of
    /// the flow resolution), for flow-guided co-training.
    #[arg(long)]
    pub flow: bool,
    /// The side the stored flow field is pooled to for `--flow` (the policy's flow target).
    #[arg(long, default_value_t = 32)]
    pub flow_side: usize,
    /// Frames per second (default: the frames' control rate).
    #[arg(long)]
    pub fps: Option<u32>,
}

impl From<ExportFlags> for LeRobotOptions {
    fn from(f: ExportFlags) -> Self {
        LeRobotOptions {
            run: f.run,
            out: f.out,
            camera: f.camera,
            flow_side: f.flow.then_some(f.flow_side),
            fps: f.fps,
        }
    }
}
