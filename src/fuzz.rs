//! Every parser of bytes from outside, as one function of arbitrary bytes: the fuzz targets.
//!
//! The cargo-fuzz targets under `fuzz/` (nightly, libFuzzer) call these on generated inputs,
//! and `tests/fuzz_corpus.rs` runs every saved input of `fuzz/corpus/` through them under
//! stable `cargo test`. Each returns for any input: bad input is an error the parser returns
//! (and these functions drop); a panic, an abort, a hang, or an allocation out of proportion to
//! the input's own size is the bug a fuzz run looks for. Where a parser promises more than not
//! failing (a quoted SQL literal stays one literal), the target asserts it.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, OnceLock};

use bytes::Bytes;

use crate::sources::example::decode_example;
use crate::sources::hdf5::{self, Hdf5Layout, Hdf5Mapping, Hdf5Source};
use crate::sources::rlds::{BatchBuilder, EpisodeOrigin, FrameLayout, RldsDataset};
use crate::sources::tfds::{DatasetInfo, FeaturesSpec};
use crate::sources::tfrecord::RecordReader;

/// A fuzz target: its name (the folder of its corpus under `fuzz/corpus/`) and its function.
pub struct Target {
    /// The target's name, as `cargo fuzz run NAME` takes it.
    pub name: &'static str,
    /// The parser it drives, on one input.
    pub run: fn(&[u8]),
}

/// Every target, in the order `scripts/fuzz.sh` runs them.
pub const TARGETS: &[Target] = &[
    Target {
        name: "tfrecord",
        run: tfrecord,
    },
    Target {
        name: "rlds_example",
        run: rlds_example,
    },
    Target {
        name: "tfds_metadata",
        run: tfds_metadata,
    },
    Target {
        name: "hdf5",
        run: hdf5,
    },
    Target {
        name: "parquet_vectors",
        run: parquet_vectors,
    },
    Target {
        name: "pipeline",
        run: pipeline,
    },
    Target {
        name: "sql_binding",
        run: sql_binding,
    },
];

/// The target named `name`.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

/// A TFRecord shard: every record's framing and both CRCs, to the end or the first error the
/// reader cannot read past.
pub fn tfrecord(data: &[u8]) {
    let reader = RecordReader::new(std::io::Cursor::new(data), Some(data.len() as u64));
    for record in reader {
        let _ = record;
    }
}

/// The folder the fuzzed metadata and episodes are said to come from, in their errors.
const FUZZ_DIR: &str = "fuzz-input";

/// peg world's `dataset_info.json`, as `flowret demo-data` writes it (one train shard).
const PEG_WORLD_INFO: &str = r#"{"name": "peg_world", "fileFormat": "tfrecord", "splits": [{"name": "train", "shardLengths": ["1"]}]}"#;
/// Picture size of the peg world layout the episodes are decoded against.
const PEG_WORLD_SIZE: u32 = 32;

/// peg world's frame layout: what a fuzzed episode is decoded against.
fn peg_world_layout() -> &'static Arc<FrameLayout> {
    static LAYOUT: OnceLock<Arc<FrameLayout>> = OnceLock::new();
    LAYOUT.get_or_init(|| {
        let dir = Path::new(FUZZ_DIR);
        let info = DatasetInfo::from_json(PEG_WORLD_INFO.as_bytes(), dir)
            .expect("peg world's dataset_info.json parses");
        let features = crate::sim::scenario::features_json(PEG_WORLD_SIZE).to_string();
        RldsDataset::from_metadata(dir, info, features.as_bytes(), None)
            .expect("peg world's features.json fits its mapping")
            .layout
    })
}

/// One serialized `tf.train.Example` (an RLDS episode): decoded, checked against peg world's
/// `features.json` and, when sound, built into frames and episodes rows.
pub fn rlds_example(data: &[u8]) {
    let Ok(example) = decode_example(Bytes::copy_from_slice(data)) else {
        return;
    };
    let mut builder = BatchBuilder::new(Arc::clone(peg_world_layout()));
    let origin = EpisodeOrigin {
        split: "train",
        source_file: "fuzz.tfrecord",
        record: 0,
        offset: 0,
    };
    if builder.push_episode(&example, &origin, data.len()).is_ok() {
        let _ = builder.take();
    }
}

/// A `features.json` and a `dataset_info.json` (the input's halves, split at its first NUL
/// byte; the whole input is both when it has none): each parsed, and the dataset's layout
/// fitted to them as `flowret ingest` fits it.
pub fn tfds_metadata(data: &[u8]) {
    let (features, info) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, data),
    };
    let dir = Path::new(FUZZ_DIR);
    let _ = FeaturesSpec::from_json(features, &dir.join("features.json"));
    if let Ok(info) = DatasetInfo::from_json(info, &dir.join("dataset_info.json")) {
        let _ = info.shard_files();
        let _ = RldsDataset::from_metadata(dir, info, features, None);
    }
}

/// An HDF5 file (LIBERO or robomimic): opened, and every demo read and built into rows under
/// both layouts.
pub fn hdf5(data: &[u8]) {
    let Ok(src) = Hdf5Source::from_bytes(data, Path::new("fuzz.hdf5")) else {
        return;
    };
    for layout in [Hdf5Layout::Libero, Hdf5Layout::Robomimic] {
        let mapping = Hdf5Mapping {
            layout,
            flip_images: layout == Hdf5Layout::Libero,
        };
        let language = hdf5::language_of(&src, layout);
        for (index, name) in &src.demos {
            if let Ok(demo) = src.read_demo(*index, name) {
                let _ = hdf5::demo_batches(&src, &demo, &mapping, language.as_deref());
            }
        }
    }
}

/// A Parquet file: its footer parsed, and every column chunk of `f32` lists of a fixed width
/// (the vectors of `embeddings` and `flows`) decoded by flowret's own page decoder
/// ([`crate::store::fixed_list`]), each chunk's range checked against the file first as the
/// vector scan checks it.
pub fn parquet_vectors(data: &[u8]) {
    use crate::store::fixed_list;
    let bytes = Bytes::copy_from_slice(data);
    let Ok(footer) = parquet::file::metadata::ParquetMetaDataReader::new().parse_and_finish(&bytes)
    else {
        return;
    };
    let Ok(schema) = crate::store::parquet::arrow_schema(&footer) else {
        return;
    };
    let descr = footer.file_metadata().schema_descr();
    for (fi, field) in schema.fields().iter().enumerate() {
        let Some((leaf, width)) = fixed_list::vector_leaf(field, descr, fi) else {
            continue;
        };
        let column = descr.column(leaf);
        for rg in footer.row_groups() {
            let chunk = rg.column(leaf);
            if !fixed_list::may_decode(&column, chunk) {
                continue;
            }
            let Some(range) = fixed_list::chunk_range(chunk, bytes.len() as u64) else {
                continue;
            };
            let Ok(rows) = usize::try_from(rg.num_rows()) else {
                continue;
            };
            let _ = fixed_list::decode(
                &column,
                chunk,
                bytes.slice(range.start as usize..range.end as usize),
                rows,
                width,
                None,
            );
        }
    }
}

/// A pipeline file (`flowret run FILE`), as UTF-8 text.
pub fn pipeline(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = crate::pipeline::Pipeline::parse(text, Path::new("fuzz.toml"));
    }
}

/// A value bound into the retrieval SQL as `flowret retrieve` binds its names (a quoted
/// literal): the bound text must parse, with the same statements, and the value must come back
/// as one string literal equal to it. A value that could end its literal, start a statement or
/// comment out the rest fails here.
pub fn sql_binding(data: &[u8]) {
    use datafusion::sql::parser::{DFParser, Statement};
    use datafusion::sql::sqlparser::ast::{self, Expr, SelectItem, SetExpr, Value};
    let Ok(value) = std::str::from_utf8(data) else {
        return;
    };
    let params = BTreeMap::from([("v", crate::sql::literal(value))]);
    let bound = crate::stages::retrieve::bind(
        "SELECT {{v}} AS v FROM t WHERE x = {{v}}; SELECT 1",
        "fuzz.sql",
        &params,
    )
    .expect("the template names only v");
    let statements = DFParser::parse_sql(&bound)
        .unwrap_or_else(|e| panic!("{value:?} bound as a literal breaks the SQL: {e}"));
    assert_eq!(statements.len(), 2, "{value:?} changed the statements");
    let Some(Statement::Statement(first)) = statements.front() else {
        panic!("{value:?}: the first statement is not a query");
    };
    let ast::Statement::Query(query) = first.as_ref() else {
        panic!("{value:?}: the first statement is not a query");
    };
    let SetExpr::Select(select) = query.body.as_ref() else {
        panic!("{value:?}: the first statement is not a SELECT");
    };
    let literal = match select.projection.as_slice() {
        [SelectItem::ExprWithAlias {
            expr: Expr::Value(v),
            ..
        }] => &v.value,
        other => panic!("{value:?}: the projection became {other:?}"),
    };
    assert_eq!(
        literal,
        &Value::SingleQuotedString(value.to_string()),
        "{value:?} did not come back as itself"
    );
}
