//! The SQL functions of the density-ratio cut ([`super::kernel::density`]) and of deterministic
//! sampling, registered by [`super::udf::register`] with the rest:
//!
//! - `log_kernel_density(z, set, bandwidth [, exclude])`: each row's log of the mean Gaussian
//!   kernel value `exp(-||z - y||^2 / (2 h^2))` over the vectors `y` of `set` (a list of vectors,
//!   in practice `(SELECT array_agg(z) FROM ...)`), a kernel density estimate up to its
//!   normalising constant, which cancels in the difference of two such logs at one bandwidth.
//!   `exclude` (an integer column, NULL for none) is a 0-based position in `set` left out of
//!   that row's mean: the row itself when it is a member, for a leave-one-out estimate.
//! - `scott_bandwidth(set)`: Scott's rule for a Gaussian kernel on `set`'s `n` vectors of `d`
//!   dimensions, `sigma * n^(-1/(d+4))` (Scott, *Multivariate Density Estimation*, 1992, eq.
//!   6.42), `sigma` the root of the mean per-dimension variance (one bandwidth for every
//!   dimension, so two densities of one bandwidth share their constant).
//! - `uniform_hash(a, b, ...)`: a number in `[0, 1)` that depends only on its arguments' values
//!   (their text, in order), the same on every machine and in every version: `WHERE
//!   uniform_hash(key...) < p` keeps a deterministic sample of about a share `p` of the rows.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array};
use arrow::datatypes::{DataType, Float64Type, UInt32Type};
use datafusion::common::{exec_err, plan_err, Result};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility,
};
use datafusion::prelude::SessionContext;

use super::kernel;
use super::sets::{df_err, is_vector_set_type, is_vector_type, set_argument, set_values, SetCache};
use super::vectors;

/// Registers this module's functions in `ctx`, the density sums running on `pool` (`None`:
/// the caller's rayon pool).
pub fn register(ctx: &SessionContext, pool: Option<Arc<rayon::ThreadPool>>) {
    ctx.register_udf(ScalarUDF::new_from_impl(LogKernelDensity {
        signature: Signature::variadic_any(Volatility::Immutable),
        cache: SetCache::default(),
        pool,
    }));
    ctx.register_udf(ScalarUDF::new_from_impl(ScottBandwidth {
        signature: Signature::any(1, Volatility::Immutable),
    }));
    ctx.register_udf(ScalarUDF::new_from_impl(UniformHash {
        signature: Signature::variadic_any(Volatility::Immutable),
    }));
}

/// `log_kernel_density(z, set, bandwidth [, exclude])`.
#[derive(Debug)]
struct LogKernelDensity {
    signature: Signature,
    cache: SetCache,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl PartialEq for LogKernelDensity {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}
impl Eq for LogKernelDensity {}
impl Hash for LogKernelDensity {
    fn hash<H: Hasher>(&self, state: &mut H) {
        "log_kernel_density".hash(state)
    }
}

const LOG_KERNEL_DENSITY: &str = "log_kernel_density";

impl ScalarUDFImpl for LogKernelDensity {
    fn name(&self) -> &str {
        LOG_KERNEL_DENSITY
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        let name = self.name();
        if !(3..=4).contains(&arg_types.len()) {
            return plan_err!(
                "{name}(z, set, bandwidth [, exclude]) takes 3 or 4 arguments, got {}",
                arg_types.len()
            );
        }
        if !is_vector_type(&arg_types[0]) {
            return plan_err!(
                "{name}: the first argument must be a vector column, got {}",
                arg_types[0]
            );
        }
        if !is_vector_set_type(&arg_types[1]) {
            return plan_err!(
                "{name}: the second argument must be a list of vectors such as (SELECT array_agg(z) FROM reference), got {}",
                arg_types[1]
            );
        }
        if !arg_types[2].is_numeric() {
            return plan_err!(
                "{name}: the bandwidth must be a number, got {}",
                arg_types[2]
            );
        }
        if let Some(t) = arg_types.get(3) {
            if !(t.is_integer() || *t == DataType::Null) {
                return plan_err!("{name}: exclude must be an integer position, got {t}");
            }
        }
        Ok(DataType::Float64)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let name = self.name();
        let empty = || ColumnarValue::Array(Arc::new(Float64Array::from(Vec::<f64>::new())));
        if args.number_rows == 0 {
            return Ok(empty());
        }
        let Some(set) = set_argument(name, &args.args[1])? else {
            return Ok(empty());
        };
        let set = self.cache.packed(name, &set)?;
        // A scalar subquery arrives as a constant or, once the planner has made it a join,
        // as a column repeating one value.
        let h = args.args[2].to_array(args.number_rows)?;
        let h = arrow::compute::cast(&h, &DataType::Float64).map_err(|e| df_err(name, e))?;
        let h = h.as_primitive::<Float64Type>();
        if h.null_count() > 0 {
            return exec_err!("{name}: the bandwidth is NULL");
        }
        let bandwidth = h.value(0);
        if h.values().iter().any(|&v| v != bandwidth) {
            return exec_err!("{name}: the bandwidth must be one value for every row (a literal or a scalar subquery)");
        }
        let z = args.args[0].to_array(args.number_rows)?;
        let v = vectors::vectors("z", z.as_ref()).map_err(|e| df_err(name, e))?;
        if v.rows > 0 && v.dim != set.dim() {
            return exec_err!(
                "{name}: vectors have {} elements but the set has {}",
                v.dim,
                set.dim()
            );
        }
        let exclude: Option<Vec<Option<u32>>> = match args.args.get(3) {
            None => None,
            Some(e) => {
                let e = e.to_array(args.number_rows)?;
                if *e.data_type() == DataType::Null {
                    None
                } else {
                    let e = arrow::compute::cast(&e, &DataType::UInt32)
                        .map_err(|err| df_err(name, format!("exclude: {err}")))?;
                    let e = e.as_primitive::<UInt32Type>();
                    if let Some(i) =
                        (0..e.len()).find(|&i| e.is_valid(i) && e.value(i) as usize >= set.len())
                    {
                        return exec_err!(
                            "{name}: row {i} excludes position {} of a set of {}",
                            e.value(i),
                            set.len()
                        );
                    }
                    Some(
                        (0..e.len())
                            .map(|i| e.is_valid(i).then(|| e.value(i)))
                            .collect(),
                    )
                }
            }
        };
        let out = if v.rows == 0 {
            vec![]
        } else {
            let run =
                || kernel::density::log_mean_kernel(&v.values, &set, bandwidth, exclude.as_deref());
            match &self.pool {
                Some(p) => p.install(run),
                None => run(),
            }
            .map_err(|e| df_err(name, e))?
        };
        Ok(ColumnarValue::Array(Arc::new(Float64Array::from(out))))
    }
}

/// `scott_bandwidth(set)`.
#[derive(Debug, PartialEq, Eq, Hash)]
struct ScottBandwidth {
    signature: Signature,
}

/// Scott's rule on row-major `dim`-vectors (see the module doc); `None` for fewer than two.
pub fn scott_bandwidth(values: &[f32], dim: usize) -> Option<f64> {
    let n = values.len().checked_div(dim)?;
    if n < 2 {
        return None;
    }
    let mut mean = vec![0f64; dim];
    for row in values.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += f64::from(v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut ss = 0f64;
    for row in values.chunks_exact(dim) {
        for (m, &v) in mean.iter().zip(row) {
            ss += (f64::from(v) - m).powi(2);
        }
    }
    let sigma = (ss / ((n - 1) as f64 * dim as f64)).sqrt();
    Some(sigma * (n as f64).powf(-1.0 / (dim as f64 + 4.0)))
}

impl ScalarUDFImpl for ScottBandwidth {
    fn name(&self) -> &str {
        "scott_bandwidth"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        if !is_vector_set_type(&arg_types[0]) {
            return plan_err!(
                "scott_bandwidth: the argument must be a list of vectors such as (SELECT array_agg(z) FROM target_frames), got {}",
                arg_types[0]
            );
        }
        Ok(DataType::Float64)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let name = self.name();
        let sets = args.args[0].to_array(args.number_rows)?;
        let mut out = Vec::with_capacity(sets.len());
        for i in 0..sets.len() {
            if sets.is_null(i) {
                out.push(None);
                continue;
            }
            let inner = set_values(name, &sets.slice(i, 1))?;
            let v = vectors::vectors("set", inner.as_ref()).map_err(|e| df_err(name, e))?;
            match scott_bandwidth(&v.values, v.dim) {
                Some(h) if h > 0.0 => out.push(Some(h)),
                Some(_) => {
                    return exec_err!(
                        "{name}: the {} vectors are all equal: no spread to scale a kernel by",
                        v.rows
                    )
                }
                None => return exec_err!("{name}: needs at least two vectors, got {}", v.rows),
            }
        }
        let out: ArrayRef = Arc::new(Float64Array::from(out));
        Ok(match &args.args[0] {
            ColumnarValue::Scalar(_) => {
                ColumnarValue::Scalar(datafusion::common::ScalarValue::try_from_array(&out, 0)?)
            }
            ColumnarValue::Array(_) => ColumnarValue::Array(out),
        })
    }
}

/// `uniform_hash(a, b, ...)`.
#[derive(Debug, PartialEq, Eq, Hash)]
struct UniformHash {
    signature: Signature,
}

/// FNV-1a's 64-bit offset basis and prime (Fowler, Noll and Vo; the IETF draft
/// draft-eastlake-fnv).
const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
/// Bytes that end each argument's text (and stand for a NULL), so `('ab', 'c')` and
/// `('a', 'bc')` hash apart.
const FIELD_END: u8 = 0x1f;
const NULL_MARK: u8 = 0x00;

fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(FNV_PRIME);
    }
    h
}

/// SplitMix64's finaliser (Steele, Lea and Flood, 2014): FNV's low-entropy high bits mixed
/// before they become the number's leading digits.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The hash of one row's argument texts as a number in `[0, 1)` (its top 53 bits).
pub fn uniform_hash<'a>(fields: impl IntoIterator<Item = Option<&'a str>>) -> f64 {
    let mut h = FNV_OFFSET;
    for f in fields {
        h = match f {
            Some(s) => fnv(h, s.as_bytes()),
            None => fnv(h, &[NULL_MARK]),
        };
        h = fnv(h, &[FIELD_END]);
    }
    (mix(h) >> 11) as f64 / (1u64 << 53) as f64
}

impl ScalarUDFImpl for UniformHash {
    fn name(&self) -> &str {
        "uniform_hash"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        if arg_types.is_empty() {
            return plan_err!("uniform_hash: takes at least one argument");
        }
        Ok(DataType::Float64)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let n = args.number_rows;
        let mut texts = Vec::with_capacity(args.args.len());
        for a in &args.args {
            let a = a.to_array(n)?;
            let t = arrow::compute::cast(&a, &DataType::Utf8)
                .map_err(|e| df_err(self.name(), format!("{}: {e}", a.data_type())))?;
            texts.push(t);
        }
        let cols: Vec<&arrow::array::StringArray> =
            texts.iter().map(|t| t.as_string::<i32>()).collect();
        let out: Float64Array = (0..n)
            .map(|i| uniform_hash(cols.iter().map(|c| c.is_valid(i).then(|| c.value(i)))))
            .collect::<Vec<f64>>()
            .into();
        Ok(ColumnarValue::Array(Arc::new(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_hash_is_stable_and_separates_fields() {
        // Pinned values: a change here changes every sample drawn with the function.
        let a = uniform_hash([Some("bridge"), Some("train"), Some("ep_000001"), Some("17")]);
        assert_eq!(a, 0.9535486023606636);
        assert_ne!(
            uniform_hash([Some("ab"), Some("c")]),
            uniform_hash([Some("a"), Some("bc")])
        );
        assert_ne!(
            uniform_hash([None, Some("c")]),
            uniform_hash([Some(""), Some("c")])
        );
        // About uniform: the share under 0.25 of 20,000 keys.
        let keys: Vec<String> = (0..20_000).map(|i| i.to_string()).collect();
        let under = keys
            .iter()
            .filter(|k| uniform_hash([Some("d"), Some(k.as_str())]) < 0.25)
            .count();
        assert!((4_700..5_300).contains(&under), "{under}");
    }

    #[test]
    fn scott_bandwidth_follows_the_rule() {
        // Two 1-D points at 0 and 2: variance 2 (n - 1 = 1), n^(-1/5).
        let h = scott_bandwidth(&[0.0, 2.0], 1).unwrap();
        assert!((h - 2f64.sqrt() * 2f64.powf(-0.2)).abs() < 1e-12, "{h}");
        assert_eq!(scott_bandwidth(&[1.0, 2.0], 2), None);
    }
}
