//! Retrieval: the exact distance kernel ([`kernel`]), the DataFusion functions that expose
//! it to SQL ([`udf`]): `nearest_l2`, `l2_distance` and the `knn` table function, and the
//! `kth_smallest` aggregate that finds the top-delta threshold ([`order_stat`]), and the plan
//! rule that keeps target sets from being displayed item by item ([`terse`]).

pub mod kernel;
pub mod order_stat;
pub mod terse;
pub mod udf;
pub mod vectors;
