//! Source formats: what robot datasets are stored in, read exactly as their writers wrote
//! them.

pub mod example;
pub mod hdf5;
pub mod image;
pub mod lerobot;
pub mod mapping;
pub mod rlds;
pub mod synth;
pub mod tfds;
pub mod tfrecord;
