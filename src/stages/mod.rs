//! The pipeline's stages, each a [`crate::job::Stage`] run by the job engine.

pub mod embed;
pub mod eval_policy;
pub mod flow;
pub mod ingest;
pub mod retrieve;
pub mod train_policy;
pub mod train_vae;
