//! Peg world: a small deterministic simulator with the structure of the FlowRetrieval paper's
//! Square Assembly study (method.md), so the whole pipeline can be run and judged without
//! downloading anything.
//!
//! - [`world`]: the scene, its physics and the renderer (`reset(seed)`, `step(action)`).
//! - [`look`]: how an environment looks (table texture, clutter, light, noise, camera), and
//!   the scene families that set it.
//! - [`expert`]: a scripted, noisy demonstrator that pauses the way human demos do.
//! - [`scenario`]: the target / prior-useful / prior-adversarial composition, written as RLDS.
//! - [`libero`]: the target set again as a LIBERO-layout HDF5 file.

pub mod expert;
pub mod libero;
pub mod look;
pub mod rng;
pub mod scenario;
pub mod world;
