//! Retrieval: the exact distance kernel ([`kernel`]) and the DataFusion functions that expose
//! it to SQL ([`udf`]): `nearest_l2`, `l2_distance` and the `knn` table function.

pub mod kernel;
pub mod udf;
pub mod vectors;
