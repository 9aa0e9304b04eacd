//! The Arrow schema a Parquet writer embeds in the footer (key `ARROW:schema`: a base64 IPC
//! schema message), checked before any reader decodes it.
//!
//! arrow-rs turns that message into an Arrow schema with `arrow_ipc::convert::fb_to_schema`,
//! which trusts it: a flatbuffer that passes verification can still name the union tag `NONE`,
//! leave a type's parameter table out, give a list two children or an integer 7 bits, and the
//! converter then panics (`unimplemented!`, `unwrap`, `panic!`). Every Parquet reader in
//! arrow-rs and DataFusion reaches it. [`check`] walks the message first and rejects what the
//! converter would not survive, so a hostile footer is an error naming the field, not an abort.
//! It accepts exactly the types a Parquet file can carry an Arrow hint for; a union (which
//! Parquet cannot store) is rejected too.

use arrow::ipc::{self, Field, Type};
use base64::Engine;
use parquet::file::metadata::{KeyValue, ParquetMetaData};

/// The footer key arrow-rs, Arrow C++ and pyarrow store the schema under.
pub const ARROW_SCHEMA_KEY: &str = parquet::arrow::ARROW_SCHEMA_META_KEY;

/// The IPC continuation marker some writers put before the message's length (the Arrow
/// columnar format's "encapsulated message" framing); arrow-rs's reader skips 8 bytes after it.
const CONTINUATION_MARKER: [u8; 4] = [0xff; 4];

/// Why an embedded Arrow schema cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EmbeddedSchemaError {
    #[error("{ARROW_SCHEMA_KEY} is not base64: {0}")]
    Base64(String),
    #[error("{ARROW_SCHEMA_KEY} is not an Arrow IPC message: {0}")]
    Message(String),
    #[error("{ARROW_SCHEMA_KEY} holds no schema (message header is not a Schema, or it has no field list)")]
    NoSchema,
    /// A field (dotted path from the top level, `[n]` for an unnamed child) the Arrow IPC
    /// converter cannot turn into a type.
    #[error("{ARROW_SCHEMA_KEY}: field `{field}`: {what}")]
    Field { field: String, what: String },
}

/// Checks the schema embedded in a Parquet footer, if there is one. `Ok` means arrow-rs can
/// decode it without panicking; a footer without the key is `Ok` (the Arrow schema is then
/// derived from the Parquet types alone).
pub fn check(metadata: &ParquetMetaData) -> Result<(), EmbeddedSchemaError> {
    check_key_value(metadata.file_metadata().key_value_metadata())
}

/// [`check`] on a footer's key-value list.
pub fn check_key_value(kv: Option<&Vec<KeyValue>>) -> Result<(), EmbeddedSchemaError> {
    // arrow-rs reads the last value stored under the key (it collects the list into a map).
    let Some(encoded) = kv
        .into_iter()
        .flatten()
        .filter(|e| e.key == ARROW_SCHEMA_KEY)
        .filter_map(|e| e.value.as_deref())
        .next_back()
    else {
        return Ok(());
    };
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(encoded)
        .map_err(|e| EmbeddedSchemaError::Base64(e.to_string()))?;
    let message = if bytes.len() > 8 && bytes[..4] == CONTINUATION_MARKER {
        &bytes[8..]
    } else {
        &bytes[..]
    };
    let message =
        ipc::root_as_message(message).map_err(|e| EmbeddedSchemaError::Message(e.to_string()))?;
    let schema = message
        .header_as_schema()
        .ok_or(EmbeddedSchemaError::NoSchema)?;
    let fields = schema.fields().ok_or(EmbeddedSchemaError::NoSchema)?;
    let big_endian = schema.endianness() == ipc::Endianness::Big;
    for (i, field) in fields.iter().enumerate() {
        let path = name_of(&field, "", i);
        if big_endian && field.type_type() == Type::Decimal {
            return Err(bad(&path, "a big-endian decimal"));
        }
        check_field(&field, &path)?;
    }
    Ok(())
}

fn name_of(field: &Field, parent: &str, index: usize) -> String {
    let own = match field.name() {
        Some(n) if !n.is_empty() => n.to_string(),
        _ => format!("[{index}]"),
    };
    if parent.is_empty() {
        own
    } else {
        format!("{parent}.{own}")
    }
}

fn bad(field: &str, what: impl Into<String>) -> EmbeddedSchemaError {
    EmbeddedSchemaError::Field {
        field: field.to_string(),
        what: what.into(),
    }
}

const INT_WIDTHS: [i32; 4] = [8, 16, 32, 64];
const DECIMAL_WIDTHS: [i32; 4] = [32, 64, 128, 256];

fn check_field(field: &Field, path: &str) -> Result<(), EmbeddedSchemaError> {
    if let Some(dictionary) = field.dictionary() {
        let index = dictionary
            .indexType()
            .ok_or_else(|| bad(path, "a dictionary without an index type"))?;
        if !INT_WIDTHS.contains(&index.bitWidth()) {
            return Err(bad(
                path,
                format!("a dictionary index of {} bits", index.bitWidth()),
            ));
        }
    }
    let missing = |what: &str| bad(path, format!("a {what} type without its parameters"));
    let t = field.type_type();
    match t {
        Type::Null
        | Type::Bool
        | Type::Binary
        | Type::BinaryView
        | Type::LargeBinary
        | Type::Utf8
        | Type::Utf8View
        | Type::LargeUtf8 => Ok(()),
        Type::Int => {
            let int = field.type_as_int().ok_or_else(|| missing("integer"))?;
            if INT_WIDTHS.contains(&int.bitWidth()) {
                Ok(())
            } else {
                Err(bad(path, format!("an integer of {} bits", int.bitWidth())))
            }
        }
        Type::FixedSizeBinary => {
            let fsb = field
                .type_as_fixed_size_binary()
                .ok_or_else(|| missing("fixed-size binary"))?;
            if fsb.byteWidth() < 0 {
                return Err(bad(path, format!("a binary width of {}", fsb.byteWidth())));
            }
            Ok(())
        }
        Type::FloatingPoint => {
            let float = field
                .type_as_floating_point()
                .ok_or_else(|| missing("floating-point"))?;
            match float.precision() {
                ipc::Precision::HALF | ipc::Precision::SINGLE | ipc::Precision::DOUBLE => Ok(()),
                p => Err(bad(path, format!("a float precision of {}", p.0))),
            }
        }
        Type::Date => {
            let date = field.type_as_date().ok_or_else(|| missing("date"))?;
            match date.unit() {
                ipc::DateUnit::DAY | ipc::DateUnit::MILLISECOND => Ok(()),
                u => Err(bad(path, format!("a date unit of {}", u.0))),
            }
        }
        Type::Time => {
            let time = field.type_as_time().ok_or_else(|| missing("time"))?;
            match (time.bitWidth(), time.unit()) {
                (32, ipc::TimeUnit::SECOND | ipc::TimeUnit::MILLISECOND)
                | (64, ipc::TimeUnit::MICROSECOND | ipc::TimeUnit::NANOSECOND) => Ok(()),
                (w, u) => Err(bad(path, format!("a time of {w} bits in unit {}", u.0))),
            }
        }
        Type::Timestamp => {
            let ts = field
                .type_as_timestamp()
                .ok_or_else(|| missing("timestamp"))?;
            time_unit(ts.unit(), path)
        }
        Type::Duration => {
            let d = field
                .type_as_duration()
                .ok_or_else(|| missing("duration"))?;
            time_unit(d.unit(), path)
        }
        Type::Interval => {
            let i = field
                .type_as_interval()
                .ok_or_else(|| missing("interval"))?;
            match i.unit() {
                ipc::IntervalUnit::YEAR_MONTH
                | ipc::IntervalUnit::DAY_TIME
                | ipc::IntervalUnit::MONTH_DAY_NANO => Ok(()),
                u => Err(bad(path, format!("an interval unit of {}", u.0))),
            }
        }
        Type::List | Type::LargeList | Type::ListView | Type::LargeListView => {
            children(field, path, 1)
        }
        Type::FixedSizeList => {
            let fsl = field
                .type_as_fixed_size_list()
                .ok_or_else(|| missing("fixed-size list"))?;
            if fsl.listSize() < 0 {
                return Err(bad(path, format!("a list size of {}", fsl.listSize())));
            }
            children(field, path, 1)
        }
        Type::Map => {
            field.type_as_map().ok_or_else(|| missing("map"))?;
            children(field, path, 1)
        }
        Type::RunEndEncoded => children(field, path, 2),
        Type::Struct_ => match field.children() {
            None => Ok(()),
            Some(list) => list
                .iter()
                .enumerate()
                .try_for_each(|(i, c)| check_field(&c, &name_of(&c, path, i))),
        },
        Type::Decimal => {
            let dec = field.type_as_decimal().ok_or_else(|| missing("decimal"))?;
            if u8::try_from(dec.precision()).is_err() || i8::try_from(dec.scale()).is_err() {
                return Err(bad(
                    path,
                    format!(
                        "a decimal of precision {} and scale {}",
                        dec.precision(),
                        dec.scale()
                    ),
                ));
            }
            if DECIMAL_WIDTHS.contains(&dec.bitWidth()) {
                Ok(())
            } else {
                Err(bad(path, format!("a decimal of {} bits", dec.bitWidth())))
            }
        }
        Type::Union => Err(bad(path, "a union, which Parquet cannot store")),
        t => Err(bad(
            path,
            format!("type tag {}, which is not an Arrow type", t.0),
        )),
    }
}

fn time_unit(unit: ipc::TimeUnit, path: &str) -> Result<(), EmbeddedSchemaError> {
    match unit {
        ipc::TimeUnit::SECOND
        | ipc::TimeUnit::MILLISECOND
        | ipc::TimeUnit::MICROSECOND
        | ipc::TimeUnit::NANOSECOND => Ok(()),
        u => Err(bad(path, format!("a time unit of {}", u.0))),
    }
}

/// A nested type's children: exactly `want` of them, each checked.
fn children(field: &Field, path: &str, want: usize) -> Result<(), EmbeddedSchemaError> {
    let list = field.children();
    let n = list.map_or(0, |l| l.len());
    if n != want {
        return Err(bad(
            path,
            format!("a nested type with {n} children, where it takes {want}"),
        ));
    }
    list.into_iter()
        .flatten()
        .enumerate()
        .try_for_each(|(i, c)| check_field(&c, &name_of(&c, path, i)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::datatypes::{DataType, Field as ArrowField, Schema};
    use std::sync::Arc;

    fn kv(value: String) -> Vec<KeyValue> {
        vec![KeyValue::new(ARROW_SCHEMA_KEY.to_string(), value)]
    }

    fn encoded(schema: &Schema) -> String {
        parquet::arrow::encode_arrow_schema(schema)
    }

    #[test]
    fn every_schema_flowret_writes_passes() {
        let schema = Schema::new(vec![
            ArrowField::new("episode_id", DataType::Utf8, false),
            ArrowField::new("step", DataType::Int64, false),
            ArrowField::new(
                "embedding",
                DataType::FixedSizeList(
                    Arc::new(ArrowField::new("item", DataType::Float32, true)),
                    64,
                ),
                false,
            ),
            ArrowField::new(
                "image",
                DataType::Struct(
                    vec![
                        ArrowField::new("bytes", DataType::Binary, true),
                        ArrowField::new("path", DataType::Utf8, true),
                    ]
                    .into(),
                ),
                true,
            ),
            ArrowField::new_list("tags", ArrowField::new("item", DataType::Utf8, true), true),
            ArrowField::new(
                "when",
                DataType::Timestamp(arrow::datatypes::TimeUnit::Microsecond, None),
                true,
            ),
        ]);
        assert_eq!(check_key_value(Some(&kv(encoded(&schema)))), Ok(()));
        assert_eq!(check_key_value(None), Ok(()));
    }

    #[test]
    fn a_type_tag_of_none_is_an_error_naming_the_field() {
        let schema = Schema::new(vec![ArrowField::new("flag", DataType::Boolean, false)]);
        // The field's type tag is one byte of the message: try each byte equal to Bool's tag
        // and keep the patches that turn the field's tag into NONE.
        let b64 = base64::engine::general_purpose::STANDARD;
        let bytes = b64.decode(encoded(&schema)).unwrap();
        let mut found = false;
        for at in 0..bytes.len() {
            if bytes[at] != Type::Bool.0 {
                continue;
            }
            let mut b = bytes.clone();
            b[at] = Type::NONE.0;
            let message = if b[..4] == CONTINUATION_MARKER {
                &b[8..]
            } else {
                &b[..]
            };
            let Ok(m) = ipc::root_as_message(message) else {
                continue;
            };
            let Some(f) = m.header_as_schema().and_then(|s| s.fields()) else {
                continue;
            };
            if f.get(0).type_type() != Type::NONE {
                continue;
            }
            found = true;
            let err = check_key_value(Some(&kv(b64.encode(&b)))).unwrap_err();
            assert_eq!(
                err,
                EmbeddedSchemaError::Field {
                    field: "flag".into(),
                    what: "type tag 0, which is not an Arrow type".into()
                }
            );
            assert!(
                err.to_string().contains("ARROW:schema: field `flag`"),
                "{err}"
            );
        }
        assert!(found, "the Bool tag was found in the message");
    }

    #[test]
    fn not_base64_and_not_a_message_are_errors() {
        assert!(matches!(
            check_key_value(Some(&kv("%%%".into()))),
            Err(EmbeddedSchemaError::Base64(_))
        ));
        let junk = base64::engine::general_purpose::STANDARD.encode([7u8; 3]);
        assert!(matches!(
            check_key_value(Some(&kv(junk))),
            Err(EmbeddedSchemaError::Message(_))
        ));
    }
}
