//! The optical-flow estimator's flags: [`DisArgs`] as the command line spells them.

use flowret::app::DisArgs;
use flowret::flow::dis::Preset;

/// The optical-flow estimator's flags: [`DisArgs`] as the command line spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct DisFlags {
    /// Named setting the overrides below start from.
    #[arg(long, value_parser = crate::cli::flags::choice::<Preset>(), default_value_t = Preset::Default)]
    preset: Preset,
    /// Pyramid level the patch search stops at (0: full resolution).
    #[arg(long)]
    finest_level: Option<usize>,
    /// Patch side, pixels.
    #[arg(long)]
    patch: Option<usize>,
    /// Distance between patch origins, pixels.
    #[arg(long)]
    stride: Option<usize>,
    /// Gauss-Newton iterations per patch on the coarser levels.
    #[arg(long)]
    iterations: Option<usize>,
    /// Variational refinement fixed-point iterations per level (0: off).
    #[arg(long)]
    refine_iterations: Option<usize>,
    /// SOR sweeps per fixed-point iteration of the variational refinement.
    #[arg(long)]
    sor_iterations: Option<usize>,
    /// Gauss-Newton iterations per patch on the finest level searched.
    #[arg(long)]
    finest_iterations: Option<usize>,
    /// Consecutive Gauss-Newton steps whose SSD does not fall after which a patch stops (0:
    /// never; 1 is OpenCV's rule).
    #[arg(long)]
    patience: Option<usize>,
    /// Share of the first minimum's SSD a displacement found after the SSD rose must get under
    /// to replace it (1: the least SSD visited wins; 0: the first minimum always stays).
    #[arg(long)]
    escape_ratio: Option<f32>,
}

impl From<DisFlags> for DisArgs {
    fn from(f: DisFlags) -> Self {
        DisArgs {
            preset: f.preset,
            finest_level: f.finest_level,
            patch: f.patch,
            stride: f.stride,
            iterations: f.iterations,
            refine_iterations: f.refine_iterations,
            sor_iterations: f.sor_iterations,
            finest_iterations: f.finest_iterations,
            patience: f.patience,
            escape_ratio: f.escape_ratio,
        }
    }
}
