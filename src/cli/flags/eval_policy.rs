//! The `flowret eval-policy` flags: [`EvalOptions`] as the command line spells them.

use flowret::sim::world::MAX_STEPS;
use flowret::stages::eval_policy::*;

/// The `flowret eval-policy` flags: [`EvalOptions`] as the command line spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalFlags {
    /// The policy's name (its folder under `policies/`).
    #[arg(long)]
    policy: String,
    #[arg(long, value_parser = crate::cli::flags::choice::<Env>(), default_value_t = Env::PegWorld)]
    env: Env,
    #[arg(long, default_value_t = DEFAULT_EPISODES)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Actions of each predicted chunk executed before observing again (at most the chunk).
    #[arg(long, default_value_t = DEFAULT_EXECUTE)]
    execute: usize,
    /// Steps after which an episode counts as failed.
    #[arg(long, default_value_t = MAX_STEPS)]
    max_steps: usize,
    /// Rollouts saved as PNG strips.
    #[arg(long, default_value_t = DEFAULT_STRIPS)]
    strips: usize,
}

impl From<EvalFlags> for EvalOptions {
    fn from(f: EvalFlags) -> Self {
        EvalOptions {
            policy: f.policy,
            env: f.env,
            episodes: f.episodes,
            seed: f.seed,
            execute: f.execute,
            max_steps: f.max_steps,
            strips: f.strips,
        }
    }
}
