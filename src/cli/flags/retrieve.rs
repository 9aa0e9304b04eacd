//! The `flowret retrieve` flags: [`RetrieveOptions`] as the command line spells them.

use flowret::stages::retrieve::*;
use std::path::PathBuf;

/// The `flowret retrieve` flags: [`RetrieveOptions`] as the command line spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct RetrieveFlags {
    /// The target dataset (the few demos of the new task).
    #[arg(long)]
    target: String,
    /// Prior datasets to retrieve from (`--prior a b` or repeated).
    #[arg(long = "prior", required = true, num_args = 1..)]
    priors: Vec<String>,
    /// Share of the prior kept by top-delta: the ceil(delta * N) nearest frames, or `auto`
    /// (the cut chosen by --auto-rule; flow top-delta only).
    #[arg(long, default_value = "0.35")]
    delta: Delta,
    /// The rule `--delta auto` cuts by: density-ratio (keep frames where the target's kernel
    /// density exceeds the prior's) or holdout (as near as 90% of the target's own frames are
    /// to its other demos).
    #[arg(long, value_parser = crate::cli::flags::choice::<AutoRule>(), default_value_t = AutoRule::DensityRatio)]
    auto_rule: AutoRule,
    #[arg(long, value_parser = crate::cli::flags::choice::<Method>(), default_value_t = Method::Flow)]
    method: Method,
    #[arg(long, value_parser = crate::cli::flags::choice::<Strategy>(), default_value_t = Strategy::TopDelta)]
    strategy: Strategy,
    /// What is matched: single frames, or the target demos' segments inside prior episodes by
    /// subsequence DTW (flow top-delta with a share).
    #[arg(long, value_parser = crate::cli::flags::choice::<Unit>(), default_value_t = Unit::Frame)]
    unit: Unit,
    /// Neighbours per target frame (knn).
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Behavior Retrieval's cut: prior frames whose min-max normalised score is at least this
    /// are kept (br only; top-delta is not used).
    #[arg(long, default_value_t = DEFAULT_BR_THRESHOLD)]
    threshold: f64,
    /// Small-motion filter in px of largest flow (default 1 for flow, 0 = off for proprio
    /// and br).
    #[arg(long)]
    min_flow: Option<f32>,
    /// The VAE whose embeddings are compared (default: the latest trained of the method's
    /// kind: flow for flow, image-action for br).
    #[arg(long)]
    model: Option<String>,
    /// Run name, the folder under retrievals/ (default: <method>-<strategy>-<target>;
    /// br-<target> for br).
    #[arg(long)]
    run: Option<String>,
    /// Run this SQL file instead of the built-in one (copy pipelines/retrieve_*.sql to start).
    #[arg(long)]
    sql: Option<PathBuf>,
}

impl From<RetrieveFlags> for RetrieveOptions {
    fn from(f: RetrieveFlags) -> Self {
        RetrieveOptions {
            target: f.target,
            priors: f.priors,
            delta: f.delta,
            auto_rule: f.auto_rule,
            method: f.method,
            strategy: f.strategy,
            unit: f.unit,
            k: f.k,
            threshold: f.threshold,
            min_flow: f.min_flow,
            model: f.model,
            run: f.run,
            sql: f.sql,
        }
    }
}
