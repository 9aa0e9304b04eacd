//! The pipeline's stages, each a [`crate::job::Stage`] run by the job engine.

pub mod flow;
pub mod ingest;
pub mod ingest_hdf5;
