//! flowret: motion-based retrieval of robot-learning data (FlowRetrieval, CoRL 2024) as staged,
//! resumable batch jobs over Parquet, queried with DataFusion SQL.
//!
//! Modules, one concern each:
//! - [`sources`]: readers (and writers) of the formats robot datasets ship in: TFRecord
//!   framing, `tf.train.Example`, TFDS metadata, RLDS episodes, per-dataset mappings.
//! - [`schema`]: the canonical table schemas and their versioning.
//! - [`store`]: the dataset root (local or object store), layout and atomic Parquet writes.
//! - [`export`]: a retrieval run in the formats other trainers read (LeRobot v3.0).
//! - [`flow`]: dense optical flow (DIS), `.flo` files, the Middlebury colour coding.
//! - [`job`]: the resumable, shardable job engine and its ledger.
//! - [`model`]: the motion VAE on candle, with its fused CPU convolution and optimiser.
//! - [`input`]: training inputs (flows, pictures and actions, policy samples) as model rows,
//!   the train/validation split and the seeded, bounded training stream.
//! - [`stages`]: the pipeline stages (`ingest`, ...), each a [`job::Stage`].
//! - [`sql`]: DataFusion over the root's tables.
//! - [`records`]: the JSON records beside the tables (retrieval summaries), one type and reader
//!   each.
//! - [`retrieval`]: the nearest-neighbour kernel and its SQL functions.
//! - [`sim`]: peg world, the simulator behind the embedded demo data.
//! - [`pipeline`]: pipeline files (`pipelines/*.toml`) run by `flowret run`.
//! - [`bench`]: benchmarks run beside a peer in the same run.
//! - [`choice`]: closed sets of named values (a flag's or a pipeline file's choices).
//! - [`chart`]: PNG charts and panel grids (a leaf: stages and the report draw with it).
//! - [`report`]: the HTML retrieval report.
//! - [`fuzz`]: every parser of outside bytes as one function of arbitrary bytes, the targets
//!   of `fuzz/` and of the corpus test.
//! - [`app`]: one function per CLI command, called by `main`.

pub mod app;
pub mod bench;
pub mod chart;
pub mod choice;
pub mod export;
pub mod flow;
pub mod fuzz;
pub mod input;
pub mod job;
pub mod model;
pub mod pipeline;
pub mod records;
pub mod report;
pub mod retrieval;
pub mod schema;
pub mod sim;
pub mod sources;
pub mod sql;
pub mod stages;
pub mod store;
