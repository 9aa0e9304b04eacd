//! Retrieval: the exact distance kernel ([`kernel`], with its Gaussian density sums), the
//! DataFusion functions that expose it to SQL ([`udf`]): `nearest_l2`, `l2_distance` and the
//! `knn` table function; the density-ratio cut's `log_kernel_density`, `scott_bandwidth` and
//! `uniform_hash` ([`density_udf`]); sub-trajectory matching by subsequence DTW ([`dtw`]) and
//! its `best_dtw_window` ([`dtw_udf`]); the vector-set arguments they share ([`sets`]); the
//! `kth_smallest` aggregate that finds the top-delta threshold ([`order_stat`]), the
//! manifest's one-integer ranking key `manifest_order_key` ([`order_key`]), and the plan rule
//! that keeps target sets from being displayed item by item ([`terse`]).

pub mod density_udf;
pub mod dtw;
pub mod dtw_udf;
pub mod kernel;
pub mod order_key;
pub mod order_stat;
pub mod sets;
pub mod terse;
pub mod udf;
pub mod vectors;
