//! `manifest_order_key(role_order, distance, frame_ordinal)`: the manifest's ranking order
//! (role, then distance, then the frame's key) packed into one unsigned 64-bit integer whose
//! numeric order is that order.
//!
//! A sort on three key strings and two numbers holds each row's keys in DataFusion's row
//! format (tens of bytes a row) and merges its sorted runs through it; a sort on one integer
//! column compares the column itself, 8 bytes a row. The built-in manifests number their rows
//! by this key (`pipelines/parts/manifest_ranked.sql`).
//!
//! The bits, most significant first:
//! - 1 bit: `role_order`, 0 (target rows) or 1 (retrieved rows);
//! - 32 bits: `distance` (`REAL`) mapped to an unsigned integer of the same order as
//!   [`f32::total_cmp`], which is the order Arrow sorts floats in (`-NaN < -inf < ... < -0 <
//!   +0 < ... < inf < NaN`); a NULL distance takes the largest value, after every distance
//!   (ascending `ORDER BY` puts NULLs last);
//! - 31 bits: `frame_ordinal`, the frame's place among all frames in key order
//!   (`dataset, split, episode_id, step`): the frames of the episodes before it plus its step.
//!
//! A NULL `role_order` or `frame_ordinal` gives a NULL key (sorted after every key); an
//! ordinal outside `0..2^31` or a role other than 0 or 1 is an error naming the row.

use std::sync::Arc;

use arrow::array::{Array, AsArray, UInt64Array};
use arrow::datatypes::{DataType, Float32Type, Int64Type};
use datafusion::common::{exec_err, plan_err, Result};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility,
};
use datafusion::prelude::SessionContext;

use super::sets::df_err;

/// The function's SQL name.
pub const NAME: &str = "manifest_order_key";

/// Bits of the key that hold the frame's ordinal (the rest: one for the role, 32 for the
/// distance).
pub const ORDINAL_BITS: u32 = 31;

/// Registers `manifest_order_key` in `ctx`.
pub fn register(ctx: &SessionContext) {
    ctx.register_udf(ScalarUDF::new_from_impl(ManifestOrderKey {
        signature: Signature::any(3, Volatility::Immutable),
    }));
}

/// `distance` as an unsigned integer of the same order as [`f32::total_cmp`]: a non-negative
/// float's bits with the sign bit set, a negative one's bits inverted.
pub fn distance_order(distance: f32) -> u32 {
    const SIGN: u32 = 1 << 31;
    let bits = distance.to_bits();
    if bits & SIGN == 0 {
        bits | SIGN
    } else {
        !bits
    }
}

/// One row's key, or why it has none: `role` must be 0 or 1 and `ordinal` in `0..2^31`.
pub fn order_key(role: i64, distance: Option<f32>, ordinal: i64) -> Result<u64, String> {
    if !(0..=1).contains(&role) {
        return Err(format!("role_order is {role}; it must be 0 or 1"));
    }
    if !(0..1i64 << ORDINAL_BITS).contains(&ordinal) {
        return Err(format!(
            "frame_ordinal is {ordinal}, outside 0..2^{ORDINAL_BITS} (the key's ordinal bits)"
        ));
    }
    let distance = distance.map_or(u32::MAX, distance_order);
    Ok((role as u64) << 63 | u64::from(distance) << ORDINAL_BITS | ordinal as u64)
}

/// `manifest_order_key(role_order, distance, frame_ordinal)` (see the module docs).
#[derive(Debug, PartialEq, Eq, Hash)]
struct ManifestOrderKey {
    signature: Signature,
}

impl ScalarUDFImpl for ManifestOrderKey {
    fn name(&self) -> &str {
        NAME
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        let integer = |t: &DataType| t.is_integer() || *t == DataType::Null;
        if !integer(&arg_types[0]) {
            return plan_err!(
                "{NAME}: role_order must be an integer, got {}",
                arg_types[0]
            );
        }
        // A wider float would be rounded to 32 bits, and distinct distances could then tie.
        if !matches!(arg_types[1], DataType::Float32 | DataType::Null) {
            return plan_err!(
                "{NAME}: distance must be REAL (Float32), got {}: CAST(distance AS REAL)",
                arg_types[1]
            );
        }
        if !integer(&arg_types[2]) {
            return plan_err!(
                "{NAME}: frame_ordinal must be an integer, got {}",
                arg_types[2]
            );
        }
        Ok(DataType::UInt64)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let n = args.number_rows;
        let as_type = |i: usize, t: &DataType| -> Result<Arc<dyn Array>> {
            let a = args.args[i].to_array(n)?;
            arrow::compute::cast(&a, t).map_err(|e| df_err(NAME, e))
        };
        let role = as_type(0, &DataType::Int64)?;
        let distance = as_type(1, &DataType::Float32)?;
        let ordinal = as_type(2, &DataType::Int64)?;
        let (role, distance, ordinal) = (
            role.as_primitive::<Int64Type>(),
            distance.as_primitive::<Float32Type>(),
            ordinal.as_primitive::<Int64Type>(),
        );
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            if role.is_null(i) || ordinal.is_null(i) {
                out.push(None);
                continue;
            }
            let d = distance.is_valid(i).then(|| distance.value(i));
            match order_key(role.value(i), d, ordinal.value(i)) {
                Ok(k) => out.push(Some(k)),
                Err(e) => return exec_err!("{NAME}: row {i} of its batch: {e}"),
            }
        }
        Ok(ColumnarValue::Array(Arc::new(UInt64Array::from(out))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The order the key stands for: role, distance by `total_cmp` with NULL last, ordinal.
    fn reference(a: &(i64, Option<f32>, i64), b: &(i64, Option<f32>, i64)) -> std::cmp::Ordering {
        let distance = |x: &Option<f32>, y: &Option<f32>| match (x, y) {
            (Some(x), Some(y)) => x.total_cmp(y),
            (None, None) => std::cmp::Ordering::Equal,
            (None, Some(_)) => std::cmp::Ordering::Greater,
            (Some(_), None) => std::cmp::Ordering::Less,
        };
        a.0.cmp(&b.0).then(distance(&a.1, &b.1)).then(a.2.cmp(&b.2))
    }

    #[test]
    fn keys_sort_as_role_then_distance_then_ordinal() {
        let specials = [
            f32::NEG_INFINITY,
            -f32::NAN,
            f32::NAN,
            f32::INFINITY,
            -0.0,
            0.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            f32::MAX,
            f32::MIN,
            1.0,
            1.0 + f32::EPSILON,
        ];
        let mut rows = Vec::new();
        for k in 0..4000u64 {
            let u = crate::model::rng::uniform(7, 0, k);
            let distance = match k % 5 {
                0 => None,
                1 => Some(specials[(k as usize / 5) % specials.len()]),
                _ => Some((u * 8.0 - 1.0) as f32),
            };
            let role = (k % 2) as i64;
            let ordinal = (crate::model::rng::uniform(7, 1, k) * ((1u64 << 31) - 1) as f64) as i64;
            rows.push((role, distance, ordinal));
        }
        rows.push((1, Some(0.5), 0));
        rows.push((1, Some(0.5), (1 << 31) - 1));
        let mut by_key = rows.clone();
        by_key.sort_by_key(|r| order_key(r.0, r.1, r.2).unwrap());
        let mut by_reference = rows;
        by_reference.sort_by(reference);
        let same = by_key
            .iter()
            .zip(&by_reference)
            .all(|(a, b)| reference(a, b).is_eq());
        assert!(same, "the key's order differs from the reference order");
    }

    #[test]
    fn out_of_range_roles_and_ordinals_are_refused() {
        assert!(order_key(2, Some(0.0), 0)
            .unwrap_err()
            .contains("role_order is 2"));
        assert!(order_key(-1, None, 0).is_err());
        assert!(order_key(0, None, -1)
            .unwrap_err()
            .contains("frame_ordinal is -1"));
        assert!(order_key(0, None, 1 << 31).is_err());
        assert!(order_key(1, None, (1 << 31) - 1).is_ok());
    }

    #[tokio::test]
    async fn the_sql_function_orders_like_the_columns_it_packs() {
        let ctx = SessionContext::new();
        register(&ctx);
        let sql = "SELECT r, d, o FROM (VALUES \
                   (1, CAST(0.5 AS REAL), 3), (0, CAST(NULL AS REAL), 9), (1, CAST(0.25 AS REAL), 7), \
                   (1, CAST(0.5 AS REAL), 2), (0, CAST(NULL AS REAL), 1), (1, CAST(NULL AS REAL), 0)) v(r, d, o) \
                   ORDER BY manifest_order_key(r, d, o)";
        let batches = ctx.sql(sql).await.unwrap().collect().await.unwrap();
        let mut got = Vec::new();
        for b in &batches {
            let o = arrow::compute::cast(b.column(2), &DataType::Int64).unwrap();
            got.extend(o.as_primitive::<Int64Type>().values().iter().copied());
        }
        assert_eq!(got, vec![1, 9, 7, 2, 3, 0]);
        let err = ctx
            .sql("SELECT manifest_order_key(0, CAST(1.0 AS DOUBLE), 0)")
            .await
            .unwrap_err()
            .to_string();
        assert!(err.contains("CAST(distance AS REAL)"), "{err}");
    }
}
