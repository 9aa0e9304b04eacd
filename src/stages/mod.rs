//! The pipeline's stages, each a [`crate::job::Stage`] run by the job engine.

pub mod embed;
pub mod flow;
pub mod ingest;
pub mod ingest_hdf5;
pub mod retrieve;
pub mod train_vae;
pub mod vae_data;
