//! A fast path for reading `FixedSizeList<Float32, D>` columns (the embeddings' `z`) from
//! Parquet.
//!
//! arrow-rs reads such a column through its generic list machinery: it decodes the repetition
//! and definition level of every one of the `D` values of every row, builds a validity bitmap
//! from them and checks each list's length level by level. On 64-wide vectors that costs
//! 0.52 s per 10^6 rows on one core, against 0.04 s for the same bytes as a flat column
//! (measured, README "Retrieval kernel and query"). When a column chunk holds no nulls, its
//! levels say nothing a fixed width does not: every definition level is the maximum and the
//! repetition levels repeat `0, r, r, ..., r`. This module checks that on the encoded runs
//! themselves (a run at a time, not a level at a time) and gathers the PLAIN-encoded values
//! into one buffer: in place, in the fetched chunk's own memory, when the caller hands over the
//! only reference to it (the values move down over the page headers and levels), so a scan
//! neither allocates nor faults in a second buffer per chunk; into a new one otherwise.
//!
//! Anything else (a dictionary, another value encoding, a null anywhere, a list of the wrong
//! length) returns `Ok(None)`: the caller reads that chunk with arrow-rs, which handles every
//! case. A fast path that declines is never an error.

use std::sync::Arc;

use arrow::buffer::{Buffer, ScalarBuffer};
use arrow::datatypes::{DataType, Field};
use bytes::Bytes;
use parquet::basic::{Encoding, Type as PhysicalType};
use parquet::column::page::{Page, PageReader};
use parquet::errors::ParquetError;
use parquet::file::metadata::ColumnChunkMetaData;
use parquet::file::reader::{ChunkReader, Length};
use parquet::file::serialized_reader::SerializedPageReader;
use parquet::schema::types::{ColumnDescriptor, SchemaDescriptor};

use super::chunk_pool::ChunkPool;

/// Bytes of one PLAIN-encoded f32.
const F32_BYTES: usize = 4;
/// Bytes of the length prefix before each level section of a v1 data page (the Parquet
/// format's RLE encoding of levels).
const V1_LEVELS_PREFIX: usize = 4;

/// Some byte ranges of a Parquet file, fetched on their own (column chunks, rather than the
/// whole file) and addressed by their offsets in the file, which is how Parquet readers ask
/// for them. A read outside every range is an error naming the offset.
#[derive(Debug, Clone, Default)]
pub struct FetchedRanges {
    /// `(offset, bytes)`, sorted by offset, not overlapping.
    ranges: Vec<(u64, Bytes)>,
    /// The file's length.
    file_len: u64,
}

impl FetchedRanges {
    /// The ranges `ranges` (`(offset, bytes)`) of a file of `file_len` bytes.
    pub fn new(mut ranges: Vec<(u64, Bytes)>, file_len: u64) -> Self {
        ranges.sort_by_key(|r| r.0);
        FetchedRanges { ranges, file_len }
    }

    fn slice(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        let i = self.ranges.partition_point(|r| r.0 <= start);
        if let Some((offset, bytes)) = i.checked_sub(1).and_then(|i| self.ranges.get(i)) {
            let from = (start - offset) as usize;
            if from + length <= bytes.len() {
                return Ok(bytes.slice(from..from + length));
            }
        }
        Err(ParquetError::EOF(format!(
            "{length} bytes at offset {start} were not fetched"
        )))
    }

    /// Bytes from `start` to the end of the range holding it.
    fn rest(&self, start: u64) -> parquet::errors::Result<Bytes> {
        let i = self.ranges.partition_point(|r| r.0 <= start);
        match i.checked_sub(1).and_then(|i| self.ranges.get(i)) {
            Some((offset, bytes)) if start - offset <= bytes.len() as u64 => {
                Ok(bytes.slice((start - offset) as usize..))
            }
            _ => Err(ParquetError::EOF(format!("offset {start} was not fetched"))),
        }
    }
}

impl Length for FetchedRanges {
    fn len(&self) -> u64 {
        self.file_len
    }
}

impl ChunkReader for FetchedRanges {
    type T = super::parquet::EndIsError<bytes::buf::Reader<Bytes>>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        use bytes::Buf;
        Ok(super::parquet::EndIsError(self.rest(start)?.reader()))
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        self.slice(start, length)
    }
}

/// The one Parquet leaf of column `field` (the `index`-th of the file's Arrow schema, whose
/// Parquet schema is `descr`) and its width, when the column is a `FixedSizeList<Float32, W>`
/// with `W > 0`: the shape this module decodes. `None` for any other column.
pub fn vector_leaf(
    field: &Field,
    descr: &SchemaDescriptor,
    index: usize,
) -> Option<(usize, usize)> {
    let DataType::FixedSizeList(item, width) = field.data_type() else {
        return None;
    };
    let width = usize::try_from(*width).ok().filter(|&w| w > 0)?;
    if item.data_type() != &DataType::Float32 {
        return None;
    }
    let mut leaves = (0..descr.num_columns()).filter(|&l| descr.get_column_root_idx(l) == index);
    match (leaves.next(), leaves.next()) {
        (Some(leaf), None) => Some((leaf, width)),
        _ => None,
    }
}

/// The byte range of a column chunk when it ends within a file of `file_len` bytes; `None`
/// when the footer claims more. Checked before any buffer is sized by the footer's claim.
pub fn chunk_range(meta: &ColumnChunkMetaData, file_len: u64) -> Option<std::ops::Range<u64>> {
    let (start, len) = super::parquet::byte_range(meta)?;
    let end = start.checked_add(len).filter(|&end| end <= file_len)?;
    Some(start..end)
}

/// Whether a column chunk can take the fast path at all, from its metadata alone: f32 leaves
/// of a list nested once, and no dictionary.
pub fn may_decode(descr: &ColumnDescriptor, meta: &ColumnChunkMetaData) -> bool {
    descr.physical_type() == PhysicalType::FLOAT
        && descr.max_rep_level() == 1
        && meta.dictionary_page_offset().is_none()
}

/// The values of a column chunk of `rows` lists of exactly `width` non-null f32 each, or
/// `None` when the chunk is anything else. `chunk` holds the bytes of
/// `meta.byte_range()`, fetched by the caller; when it is the only reference to them (and
/// the pages are uncompressed), the values are returned in its memory, which goes back to
/// `pool` (when given) once the last array over them is dropped, for the next chunk read.
pub fn decode(
    descr: &ColumnDescriptor,
    meta: &ColumnChunkMetaData,
    chunk: Bytes,
    rows: usize,
    width: usize,
    pool: Option<&Arc<ChunkPool>>,
) -> Result<Option<ScalarBuffer<f32>>, ParquetError> {
    if !may_decode(descr, meta) || width == 0 {
        return Ok(None);
    }
    let (max_def, max_rep) = (descr.max_def_level(), descr.max_rep_level());
    let Some((offset, len)) = super::parquet::byte_range(meta) else {
        return Ok(None);
    };
    let whole = chunk.clone();
    let reader = Arc::new(FetchedRanges::new(vec![(offset, chunk)], offset + len));
    let mut pages = SerializedPageReader::new(reader, meta, rows, None)?;
    // `rows` comes from the file's metadata: a product that overflows is no chunk to decode.
    let Some(total) = rows.checked_mul(width) else {
        return Ok(None);
    };
    let mut values = Gathered::InChunk(Vec::new());
    // Levels seen so far in the chunk: a page may start anywhere in a list.
    let mut position = 0usize;
    while let Some(page) = pages.get_next_page()? {
        let (buf, num_values, encoding, levels) = match page {
            Page::DictionaryPage { .. } => return Ok(None),
            Page::DataPage {
                buf,
                num_values,
                encoding,
                def_level_encoding,
                rep_level_encoding,
                ..
            } => {
                if def_level_encoding != Encoding::RLE || rep_level_encoding != Encoding::RLE {
                    return Ok(None);
                }
                (buf, num_values as usize, encoding, None)
            }
            Page::DataPageV2 {
                buf,
                num_values,
                encoding,
                num_nulls,
                def_levels_byte_len,
                rep_levels_byte_len,
                ..
            } => {
                if num_nulls != 0 {
                    return Ok(None);
                }
                (
                    buf,
                    num_values as usize,
                    encoding,
                    Some((rep_levels_byte_len as usize, def_levels_byte_len as usize)),
                )
            }
        };
        if encoding != Encoding::PLAIN || position + num_values > total {
            return Ok(None);
        }
        // Repetition levels, then definition levels.
        let mut at = 0usize;
        let Some(rep) = level_section(&buf, &mut at, levels.map(|l| l.0)) else {
            return Ok(None);
        };
        let mut shape = ListShape::new(position, width, max_rep);
        let rep_ok = check_repetition(rep, bit_width(max_rep), num_values, &mut shape);
        let Some(def) = level_section(&buf, &mut at, levels.map(|l| l.1)) else {
            return Ok(None);
        };
        let def_ok = max_def == 0
            || check_levels(def, bit_width(max_def), num_values, |run| {
                run.value == max_def
            });
        if !rep_ok || !def_ok {
            return Ok(None);
        }
        let Some(plain) = buf.get(at..at + num_values * F32_BYTES) else {
            return Ok(None);
        };
        values.push(&whole, plain, total);
        position += num_values;
    }
    if position != total {
        return Ok(None);
    }
    drop(pages);
    Ok(Some(values.finish(whole, total, pool)))
}

/// The most values reserved on the strength of a chunk's metadata alone (64 MiB of f32): a
/// row group's `num_rows` is whatever the writer, or a corrupt file, says, and a buffer sized
/// by it before any page has been read would let a few bytes of footer claim any memory.
/// Real chunks (65,536 rows of 64 floats: 4 Mi values) stay under it and reserve once.
const UNCHECKED_RESERVE: usize = 1 << 24;

/// A chunk's values as its pages are read: where they lie in the chunk (uncompressed pages
/// are slices of it), or, once a page lies elsewhere (decompressed), copied out.
enum Gathered {
    /// `(offset in the chunk, bytes)` of each page's values, in order.
    InChunk(Vec<(usize, usize)>),
    Copied(Vec<f32>),
}

/// Appends little-endian f32s to `out`.
fn extend_f32(out: &mut Vec<f32>, plain: &[u8]) {
    out.extend(
        plain
            .chunks_exact(F32_BYTES)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
    );
}

impl Gathered {
    /// Records a page's values `plain`, found in `chunk` or not.
    fn push(&mut self, chunk: &Bytes, plain: &[u8], total: usize) {
        let at = (plain.as_ptr() as usize)
            .checked_sub(chunk.as_ptr() as usize)
            .filter(|&at| at + plain.len() <= chunk.len());
        match (&mut *self, at) {
            (Gathered::InChunk(pages), Some(at)) => pages.push((at, plain.len())),
            (Gathered::InChunk(pages), None) => {
                // `total` is the metadata's claim, not yet backed by pages: reserve at most
                // UNCHECKED_RESERVE values for it, and let the pages' data grow the rest.
                let mut out = Vec::with_capacity(total.min(UNCHECKED_RESERVE));
                for &(at, len) in pages.iter() {
                    extend_f32(&mut out, &chunk[at..at + len]);
                }
                extend_f32(&mut out, plain);
                *self = Gathered::Copied(out);
            }
            (Gathered::Copied(out), _) => extend_f32(out, plain),
        }
    }

    /// The `total` values as one buffer: the pages' values moved down to the start of
    /// `chunk`'s own memory when nothing else holds it (each page's values start after its
    /// header and levels, so a move never overwrites values not yet moved), else a copy.
    fn finish(
        self,
        chunk: Bytes,
        total: usize,
        pool: Option<&Arc<ChunkPool>>,
    ) -> ScalarBuffer<f32> {
        let pages = match self {
            Gathered::Copied(out) => return ScalarBuffer::from(out),
            Gathered::InChunk(pages) => pages,
        };
        let copy = |chunk: &[u8]| {
            let mut out = Vec::with_capacity(total);
            for &(at, len) in &pages {
                extend_f32(&mut out, &chunk[at..at + len]);
            }
            ScalarBuffer::from(out)
        };
        if cfg!(target_endian = "big") {
            return copy(&chunk);
        }
        let mut bytes = match chunk.try_into_mut() {
            Ok(bytes) => bytes,
            Err(shared) => return copy(&shared),
        };
        let mut to = 0;
        for &(at, len) in &pages {
            bytes.copy_within(at..at + len, to);
            to += len;
        }
        bytes.truncate(to);
        let buffer = match pool {
            Some(pool) => pool.lend(bytes),
            None => Buffer::from(bytes.freeze()),
        };
        if buffer.as_ptr().align_offset(std::mem::align_of::<f32>()) != 0 {
            let mut out = Vec::with_capacity(total);
            extend_f32(&mut out, buffer.as_slice());
            return ScalarBuffer::from(out);
        }
        ScalarBuffer::new(buffer, 0, total)
    }
}

/// The level section of a data page at `*at`, `len` bytes (v2 pages give it in their header)
/// or, on v1 pages (`len` is `None`), as long as its 4-byte little-endian prefix says;
/// advances `*at` past it. `None` when the page is too short.
fn level_section<'a>(buf: &'a [u8], at: &mut usize, len: Option<usize>) -> Option<&'a [u8]> {
    let len = match len {
        Some(len) => len,
        None => {
            let prefix = buf.get(*at..*at + V1_LEVELS_PREFIX)?;
            *at += V1_LEVELS_PREFIX;
            u32::from_le_bytes(prefix.try_into().ok()?) as usize
        }
    };
    let section = buf.get(*at..*at + len)?;
    *at += len;
    Some(section)
}

/// Bits per level for levels up to `max` (the format's bit width: that of `max`).
fn bit_width(max: i16) -> u8 {
    (16 - (max as u16).leading_zeros()) as u8
}

/// A run of equal levels: `len` of them, in the order they come.
#[derive(Debug, Clone, Copy)]
struct Run {
    len: usize,
    value: i16,
}

/// Repetition levels checked against lists of `width` values, run after run in page order: a
/// list starts (level 0) exactly every `width` levels, every other level continues one
/// (`max_rep`). It tracks where in its list the next level falls rather than dividing each
/// run's position by `width`: a list of 64 floats is written as eight bit-packed levels and a
/// run, so the check sees nine runs a row (perf: the level check fell from 15% of a scan's
/// samples to 10% without the divisions).
struct ListShape {
    width: usize,
    max_rep: i16,
    /// Index within its list of the next level.
    phase: usize,
}

impl ListShape {
    /// The shape for a page whose first level is level `page_start` of the chunk.
    fn new(page_start: usize, width: usize, max_rep: i16) -> Self {
        ListShape {
            width,
            max_rep,
            phase: page_start % width,
        }
    }

    /// Whether the next run fits the shape (and moves past it).
    fn accept(&mut self, run: Run) -> bool {
        if run.value == 0 {
            // Every level of the run starts a list: possible only for one level, or width 1.
            if self.phase != 0 || (run.len != 1 && self.width != 1) {
                return false;
            }
            self.phase = 1 % self.width;
        } else if run.value == self.max_rep {
            // Continues the current list, and stays inside it.
            if self.phase == 0 || self.phase + run.len > self.width {
                return false;
            }
            self.phase = (self.phase + run.len) % self.width;
        } else {
            return false;
        }
        true
    }
}

/// Checks the first `count` levels of an RLE / bit-packed hybrid section, run by run in order:
/// `ok` sees each RLE run whole, and each bit-packed value as a run of one.
fn check_levels(data: &[u8], bits: u8, count: usize, mut ok: impl FnMut(Run) -> bool) -> bool {
    let mut levels = LevelCursor::new(data, bits, count);
    while levels.seen < count {
        if !levels.step(&mut ok) {
            return false;
        }
    }
    true
}

/// Checks the first `count` repetition levels of a page against `shape`, as [`check_levels`]
/// does, but once one list's levels have been checked from a run boundary to a run boundary,
/// every later list whose encoded bytes are the same is taken whole: the hybrid encoding reads
/// the same bytes as the same levels wherever they lie, and a list starting where the
/// remembered one started (at a list's first level) ends the same way. Writers encode each
/// 64-wide list alike (a bit-packed group and a run), so a page's check becomes a comparison
/// of a few bytes per row instead of nine runs.
fn check_repetition(data: &[u8], bits: u8, count: usize, shape: &mut ListShape) -> bool {
    let mut levels = LevelCursor::new(data, bits, count);
    // The bytes of one list checked whole, and where the current list began (when it began
    // on a run boundary).
    let mut remembered: Option<std::ops::Range<usize>> = None;
    let mut list_start = (shape.phase == 0).then_some((0usize, 0usize));
    while levels.seen < count {
        if let (0, Some(list)) = (shape.phase, &remembered) {
            let len = list.len();
            if levels.seen + shape.width <= count
                && data.get(levels.at..levels.at + len) == data.get(list.clone())
            {
                levels.at += len;
                levels.seen += shape.width;
                continue;
            }
        }
        if !levels.step(&mut |run| shape.accept(run)) {
            return false;
        }
        if shape.phase == 0 {
            if let Some((at, seen)) = list_start {
                if remembered.is_none() && levels.seen - seen == shape.width {
                    remembered = Some(at..levels.at);
                }
            }
            list_start = Some((levels.at, levels.seen));
        }
    }
    true
}

/// A position in an RLE / bit-packed hybrid section: `at` bytes read, `seen` levels of the
/// `count` wanted.
struct LevelCursor<'a> {
    data: &'a [u8],
    bits: u8,
    count: usize,
    at: usize,
    seen: usize,
}

impl<'a> LevelCursor<'a> {
    fn new(data: &'a [u8], bits: u8, count: usize) -> Self {
        LevelCursor {
            data,
            bits,
            count,
            at: 0,
            seen: 0,
        }
    }

    /// Reads one RLE run or one bit-packed section and checks its levels with `ok`; `false`
    /// when the section is malformed or `ok` refuses a run.
    fn step(&mut self, ok: &mut impl FnMut(Run) -> bool) -> bool {
        let (data, bits, left) = (self.data, self.bits, self.count - self.seen);
        let Some((header, used)) = uleb128(&data[self.at.min(data.len())..]) else {
            return false;
        };
        self.at += used;
        if header & 1 == 0 {
            // RLE: (header >> 1) copies of one value.
            let len = usize::try_from(header >> 1).map_or(left, |n| n.min(left));
            let value_bytes = (bits as usize).div_ceil(8);
            let Some(bytes) = data.get(self.at..self.at + value_bytes) else {
                return false;
            };
            self.at += value_bytes;
            let value = bytes.iter().rev().fold(0i64, |v, &b| (v << 8) | b as i64);
            if len == 0 || value > i16::MAX as i64 {
                return false;
            }
            if !ok(Run {
                len,
                value: value as i16,
            }) {
                return false;
            }
            self.seen += len;
        } else {
            // Bit-packed: (header >> 1) groups of 8 values, `bits` bits each, LSB first.
            let Some(values) = usize::try_from(header >> 1)
                .ok()
                .and_then(|groups| groups.checked_mul(8))
            else {
                return false;
            };
            let Some(packed) = values
                .checked_mul(bits as usize)
                .and_then(|b| data.get(self.at..self.at.checked_add(b / 8)?))
            else {
                return false;
            };
            self.at += packed.len();
            let mask = (1u32 << bits) - 1;
            for i in 0..values.min(left) {
                let bit = i * bits as usize;
                let word = packed[bit / 8] as u32
                    | packed.get(bit / 8 + 1).map_or(0, |&b| (b as u32) << 8);
                let value = ((word >> (bit % 8)) & mask) as i16;
                if !ok(Run { len: 1, value }) {
                    return false;
                }
            }
            self.seen += values.min(left);
        }
        true
    }
}

/// An unsigned LEB128 varint and the bytes it took, or `None` if it is cut short or too long.
fn uleb128(data: &[u8]) -> Option<(u64, usize)> {
    let mut v = 0u64;
    for (i, &b) in data.iter().enumerate().take(10) {
        v |= ((b & 0x7f) as u64) << (7 * i);
        if b & 0x80 == 0 {
            return Some((v, i + 1));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{AsArray, FixedSizeListArray, Float32Array, RecordBatch};
    use arrow::datatypes::{DataType, Field, Float32Type, Schema};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;
    use parquet::basic::Compression;
    use parquet::file::properties::{WriterProperties, WriterVersion};

    /// Writes `rows` vectors of `width` with `props`; returns the file and the values.
    fn write(
        rows: usize,
        width: usize,
        nullable: bool,
        null_row: Option<usize>,
        props: WriterProperties,
    ) -> (Bytes, Vec<f32>) {
        let values: Vec<f32> = (0..rows * width).map(|i| (i as f32 * 0.37).sin()).collect();
        let item = Arc::new(Field::new_list_field(DataType::Float32, nullable));
        let nulls = null_row.map(|r| (0..rows).map(|i| i != r).collect());
        let z = FixedSizeListArray::try_new(
            item.clone(),
            width as i32,
            Arc::new(Float32Array::from(values.clone())),
            nulls,
        )
        .unwrap();
        let schema = Arc::new(Schema::new(vec![Field::new(
            "z",
            DataType::FixedSizeList(item, width as i32),
            nullable || null_row.is_some(),
        )]));
        let batch = RecordBatch::try_new(schema.clone(), vec![Arc::new(z)]).unwrap();
        let mut out = Vec::new();
        let mut w = ArrowWriter::try_new(&mut out, schema, Some(props)).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        (Bytes::from(out), values)
    }

    /// The fast path's values for every row group of `file`'s first column, concatenated, or
    /// `None` if any row group declined.
    fn fast(file: &Bytes, width: usize) -> Option<Vec<f32>> {
        fast_chunks(file, width, false, None).map(|(values, _)| values)
    }

    /// [`fast`], each chunk handed over as a slice of `file` or (`own`) as a buffer of its own,
    /// as a fetch from the store returns it; also whether each chunk's values came back in the
    /// chunk's own memory (handed to `pool` when given).
    fn fast_chunks(
        file: &Bytes,
        width: usize,
        own: bool,
        pool: Option<&Arc<ChunkPool>>,
    ) -> Option<(Vec<f32>, Vec<bool>)> {
        let builder = ParquetRecordBatchReaderBuilder::try_new(file.clone()).unwrap();
        let meta = builder.metadata().clone();
        let descr = meta.file_metadata().schema_descr().column(0);
        let (mut all, mut in_place) = (Vec::new(), Vec::new());
        for rg in meta.row_groups() {
            let col = rg.column(0);
            let (start, len) = col.byte_range();
            let range = start as usize..(start + len) as usize;
            let chunk = if own {
                Bytes::from(file[range].to_vec())
            } else {
                file.slice(range)
            };
            let at = chunk.as_ptr();
            let v = decode(&descr, col, chunk, rg.num_rows() as usize, width, pool).unwrap()?;
            in_place.push(std::ptr::eq(v.as_ptr().cast::<u8>(), at));
            all.extend_from_slice(&v);
        }
        Some((all, in_place))
    }

    #[test]
    fn a_vector_column_s_leaf_is_found_and_its_chunk_checked_against_the_file() {
        let (file, _) = write(10, 3, false, None, WriterProperties::default());
        let meta = ParquetRecordBatchReaderBuilder::try_new(file.clone())
            .unwrap()
            .metadata()
            .clone();
        let descr = meta.file_metadata().schema_descr();
        // As the vector scan reads it: with the Arrow schema the writer embedded.
        let kv = meta.file_metadata().key_value_metadata();
        let schema = parquet::arrow::parquet_to_arrow_schema(descr, kv).unwrap();
        assert_eq!(vector_leaf(schema.field(0), descr, 0), Some((0, 3)));
        let ints = Field::new("n", DataType::Int64, false);
        assert_eq!(vector_leaf(&ints, descr, 0), None);
        let f64s = Field::new(
            "z",
            DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float64, false)), 3),
            false,
        );
        assert_eq!(vector_leaf(&f64s, descr, 0), None);
        let chunk = meta.row_group(0).column(0);
        let (start, len) = chunk.byte_range();
        assert_eq!(
            chunk_range(chunk, file.len() as u64),
            Some(start..start + len)
        );
        assert_eq!(chunk_range(chunk, start + len - 1), None);
    }

    /// arrow-rs's own reading of the column, flattened.
    fn reference(file: &Bytes) -> Vec<f32> {
        let reader = ParquetRecordBatchReaderBuilder::try_new(file.clone())
            .unwrap()
            .build()
            .unwrap();
        let mut all = Vec::new();
        for b in reader {
            let b = b.unwrap();
            let z = b.column(0).as_fixed_size_list();
            all.extend(z.values().as_primitive::<Float32Type>().values().iter());
        }
        all
    }

    fn props(
        version: WriterVersion,
        compression: Compression,
        page_rows: usize,
    ) -> WriterProperties {
        WriterProperties::builder()
            .set_writer_version(version)
            .set_compression(compression)
            .set_dictionary_enabled(false)
            .set_data_page_row_count_limit(page_rows)
            .set_write_batch_size(page_rows.min(1024))
            .set_max_row_group_row_count(Some(3_000))
            .build()
    }

    #[test]
    fn a_row_count_the_pages_do_not_hold_is_declined_without_reserving_for_it() {
        let (file, _) = write(
            500,
            8,
            false,
            None,
            props(WriterVersion::PARQUET_2_0, Compression::SNAPPY, 100),
        );
        let builder = ParquetRecordBatchReaderBuilder::try_new(file.clone()).unwrap();
        let meta = builder.metadata().clone();
        let descr = meta.file_metadata().schema_descr().column(0);
        let col = meta.row_groups()[0].column(0);
        let (start, len) = col.byte_range();
        let chunk = file.slice(start as usize..(start + len) as usize);
        // Rows claimed far beyond the chunk (a corrupt footer): no panic, no overflow, no
        // buffer of the claimed size (2^58 x 8 floats would abort the process).
        for rows in [1usize << 40, 1 << 58, usize::MAX / 2] {
            let got = decode(&descr, col, chunk.clone(), rows, 8, None);
            assert!(matches!(got, Ok(None) | Err(_)), "{rows}");
        }
    }

    #[test]
    fn gathers_the_values_in_the_chunks_own_memory_when_it_owns_it() {
        for version in [WriterVersion::PARQUET_1_0, WriterVersion::PARQUET_2_0] {
            for compression in [Compression::UNCOMPRESSED, Compression::SNAPPY] {
                let (file, _) = write(7_001, 64, false, None, props(version, compression, 333));
                let pool = ChunkPool::new();
                let (values, in_place) = fast_chunks(&file, 64, true, Some(&pool)).unwrap();
                assert_eq!(values, reference(&file), "{version:?} {compression:?}");
                // Uncompressed pages are slices of the chunk, so their values move within it
                // and the chunk goes to the pool once they are dropped (here, at once: the
                // helper copies them out); decompressed ones are copied out.
                let want = compression == Compression::UNCOMPRESSED;
                assert!(
                    in_place.iter().all(|&p| p == want),
                    "{version:?} {compression:?}: {in_place:?}"
                );
                let lent = if want { in_place.len() } else { 0 };
                assert_eq!(pool.kept(), lent, "{version:?} {compression:?}");
                // A chunk the caller still shares is never written to.
                let (_, in_place) = fast_chunks(&file, 64, false, None).unwrap();
                assert!(in_place.iter().all(|&p| !p));
            }
        }
    }

    #[test]
    fn reads_what_arrow_rs_reads_for_every_page_layout() {
        for version in [WriterVersion::PARQUET_1_0, WriterVersion::PARQUET_2_0] {
            for compression in [Compression::UNCOMPRESSED, Compression::SNAPPY] {
                for (width, nullable, page_rows) in [
                    (64, true, 500),
                    (64, false, 333),
                    (3, true, 7),
                    (1, true, 100),
                ] {
                    let (file, values) = write(
                        7_001,
                        width,
                        nullable,
                        None,
                        props(version, compression, page_rows),
                    );
                    let got = fast(&file, width).unwrap_or_else(|| {
                        panic!("declined {version:?} {compression:?} width {width}")
                    });
                    assert_eq!(got, reference(&file));
                    assert_eq!(got, values);
                }
            }
        }
    }

    #[test]
    fn declines_nulls_dictionaries_and_the_wrong_width() {
        let p = || props(WriterVersion::PARQUET_2_0, Compression::UNCOMPRESSED, 500);
        let (with_null, _) = write(2_000, 8, true, Some(1_234), p());
        assert!(fast(&with_null, 8).is_none(), "a null list");
        let (plain, _) = write(2_000, 8, true, None, p());
        assert!(fast(&plain, 4).is_none(), "lists of 8 read as 4");
        assert!(fast(&plain, 16).is_none(), "lists of 8 read as 16");
        let dict = WriterProperties::builder()
            .set_dictionary_enabled(true)
            .build();
        let (dictionary, _) = write(2_000, 8, true, None, dict);
        assert!(fast(&dictionary, 8).is_none(), "a dictionary-encoded chunk");
    }

    #[test]
    fn remembered_lists_accept_and_refuse_what_the_run_by_run_check_does() {
        // Width 16, one bit per level: each list is a bit-packed group (0 then seven 1s) and a
        // run of eight 1s, as arrow-rs writes them.
        let list = [0x03u8, 0xFE, 0x10, 0x01];
        let lists: Vec<u8> = list.iter().copied().cycle().take(4 * 6).collect();
        let by_runs = |data: &[u8], count: usize, start: usize| {
            let mut shape = ListShape::new(start, 16, 1);
            check_levels(data, 1, count, |run| shape.accept(run))
        };
        let remembered = |data: &[u8], count: usize, start: usize| {
            check_repetition(data, 1, count, &mut ListShape::new(start, 16, 1))
        };
        assert!(remembered(&lists, 96, 0));
        assert!(remembered(&lists, 90, 0), "a page ending mid-list");
        assert!(
            !remembered(&lists, 96, 3),
            "a page that does not start a list"
        );
        let mut bad = lists.clone();
        bad[4 * 4 + 1] = 0xFC; // the fifth list starts two lists
        assert!(!remembered(&bad, 96, 0));
        let mut long = lists.clone();
        long[4 * 2 + 2] = 0x12; // the third list's run runs into the fourth's start
        assert!(!remembered(&long, 96, 0));
        // Width 1: a run of zeros is sixteen lists, never one to remember.
        let runs = [0x20u8, 0x00, 0x20, 0x00];
        assert!(check_repetition(&runs, 1, 32, &mut ListShape::new(0, 1, 1)));
        // Every one-byte change anywhere: the same verdict as the run-by-run check.
        let mut x = 12345u32;
        for _ in 0..2000 {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            let mut data = lists.clone();
            let at = (x >> 8) as usize % data.len();
            data[at] = (x >> 20) as u8;
            let count = 80 + (x as usize % 17);
            assert_eq!(
                remembered(&data, count, 0),
                by_runs(&data, count, 0),
                "byte {at} = {:#x}, {count} levels",
                data[at]
            );
        }
    }

    #[test]
    fn repetition_runs_are_checked_against_list_starts() {
        let run = |len, value| Run { len, value };
        let accepts = |page_start, runs: &[Run]| {
            let mut shape = ListShape::new(page_start, 4, 1);
            runs.iter().all(|&r| shape.accept(r))
        };
        // Width 4 from level 0: 0 1 1 1 | 0 1 1 1, as runs and as single levels.
        assert!(accepts(0, &[run(1, 0), run(3, 1), run(1, 0), run(3, 1)]));
        assert!(accepts(0, &[run(1, 0), run(1, 1), run(2, 1), run(1, 0)]));
        assert!(
            !accepts(0, &[run(1, 0), run(4, 1)]),
            "runs into the next list's start"
        );
        assert!(
            !accepts(0, &[run(1, 0), run(1, 1), run(1, 0)]),
            "a list start mid-list"
        );
        assert!(!accepts(0, &[run(2, 0)]), "two list starts in a run");
        assert!(!accepts(0, &[run(1, 1)]), "no list start at level 0");
        assert!(!accepts(0, &[run(1, 0), run(1, 2)]), "a level over max_rep");
        // A page starting mid-list, at level 6 of the chunk.
        assert!(accepts(6, &[run(2, 1), run(1, 0), run(3, 1)]));
        assert!(!accepts(6, &[run(1, 0)]));
        // Width 1: every level starts a list.
        let mut single = ListShape::new(5, 1, 1);
        assert!(single.accept(run(7, 0)) && !single.accept(run(1, 1)));
        assert_eq!(bit_width(1), 1);
        assert_eq!(bit_width(2), 2);
        assert_eq!(bit_width(3), 2);
    }
}
