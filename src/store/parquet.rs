//! How flowret writes Parquet: zstd on numeric and string columns, encoded image bytes stored
//! as they are (JPEG and PNG do not compress further, and dictionary pages or min/max
//! statistics over picture bytes only cost time and space), row groups closed at episode
//! boundaries once they reach [`ROW_GROUP_TARGET_BYTES`]. A row group's columns are encoded in
//! parallel on the rayon pool (the bytes are those of arrow-rs's sequential `ArrowWriter`:
//! each column chunk is encoded alone and the chunks are appended in schema order).

use std::fs::File;
use std::sync::Arc;

use arrow::datatypes::{DataType, Schema};
use arrow::record_batch::RecordBatch;
use bytes::Bytes;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::arrow_writer::{
    compute_leaves, ArrowColumnChunk, ArrowColumnWriter, ArrowRowGroupWriterFactory,
};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::errors::ParquetError;
use parquet::file::metadata::{ParquetMetaData, ParquetMetaDataReader};
use parquet::file::properties::{EnabledStatistics, WriterProperties, WriterPropertiesBuilder};
use parquet::file::reader::ChunkReader;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;

use super::{embedded_schema, Root, StagedFile, StoreError};

/// Target size of a row group: "tens of MB" so scans parallelise per row group while each
/// stays large enough for sequential reads (Parquet's own guidance is 64 MiB to 1 GiB for HDFS
/// blocks; we take the low end because robot frames are wide and workers hold one in memory).
pub const ROW_GROUP_TARGET_BYTES: usize = 64 << 20;

/// Fixed-size lists at least this wide are written without dictionary or statistics.
pub const WIDE_LIST: usize = 256;
/// Float vectors at least this wide but narrower than [`WIDE_LIST`] (embeddings) are also
/// written uncompressed: zstd saves 9% on VAE-style floats but decoding it was a third of a
/// retrieval's scan (measured on `flowret bench retrieve`: the scan's CPU time fell from
/// 1.03 s to 0.68 s for 10^6 vectors of 64, the whole run from 3.2 s to 2.9 s).
pub const VECTOR_LIST: usize = 16;

/// Rows per piece when a row group is written from several batches
/// ([`TableWriter::row_group`]): a multiple of arrow-rs's default mini-batch
/// (`write_batch_size`, 1024 rows) and the size of a retrieval query's batches, so a query's
/// output is cut where it already is.
pub const ROW_GROUP_PIECE_ROWS: usize = 32 * 1024;

/// zstd level for numeric and string columns: level 3 is zstd's own default, the usual
/// speed/ratio balance.
pub const ZSTD_LEVEL: i32 = 3;

/// A Parquet reader over `input`: the footer read, then its embedded Arrow schema checked
/// ([`embedded_schema::check`]) before arrow-rs decodes it, so a hostile footer is an error
/// and not a panic. Every Parquet file flowret reads is opened through here or through
/// [`reader_metadata`].
pub fn reader_builder<T: ChunkReader + 'static>(
    input: T,
) -> Result<ParquetRecordBatchReaderBuilder<T>, ParquetError> {
    let footer = ParquetMetaDataReader::new().parse_and_finish(&input)?;
    let metadata = reader_metadata(Arc::new(footer))?;
    Ok(ParquetRecordBatchReaderBuilder::new_with_metadata(
        input, metadata,
    ))
}

/// A column chunk's first byte and length as its footer states them, `None` when either is
/// negative: parquet-rs's own `ColumnChunkMetaData::byte_range` asserts instead (a panic on
/// a hostile footer, found by fuzzing).
pub fn byte_range(meta: &parquet::file::metadata::ColumnChunkMetaData) -> Option<(u64, u64)> {
    let start = meta
        .dictionary_page_offset()
        .unwrap_or_else(|| meta.data_page_offset());
    Some((
        u64::try_from(start).ok()?,
        u64::try_from(meta.compressed_size()).ok()?,
    ))
}

/// Checks a parsed footer before anything reads by it: the embedded Arrow schema
/// ([`embedded_schema::check`]), and every column chunk's offsets and size not negative
/// (parquet-rs asserts that in `ColumnChunkMetaData::byte_range`, which its page reader calls
/// for each chunk it opens: a panic on a hostile footer, found by fuzzing).
pub fn check_footer(footer: &ParquetMetaData) -> Result<(), ParquetError> {
    embedded_schema::check(footer).map_err(|e| ParquetError::General(e.to_string()))?;
    for (g, group) in footer.row_groups().iter().enumerate() {
        for (c, chunk) in group.columns().iter().enumerate() {
            if byte_range(chunk).is_none() {
                return Err(ParquetError::General(format!(
                    "row group {g}, column {c}: the footer gives a negative offset or size \
                     (data page at {}, dictionary page at {:?}, {} bytes)",
                    chunk.data_page_offset(),
                    chunk.dictionary_page_offset(),
                    chunk.compressed_size()
                )));
            }
        }
    }
    Ok(())
}

/// The Arrow reading metadata of an already parsed footer (default options), after the
/// check of [`reader_builder`].
pub fn reader_metadata(footer: Arc<ParquetMetaData>) -> Result<ArrowReaderMetadata, ParquetError> {
    check_footer(&footer)?;
    ArrowReaderMetadata::try_new(footer, ArrowReaderOptions::new())
}

/// The Arrow schema of a parsed footer, after the check of [`reader_builder`].
pub fn arrow_schema(footer: &ParquetMetaData) -> Result<Schema, ParquetError> {
    check_footer(footer)?;
    let file = footer.file_metadata();
    parquet::arrow::parquet_to_arrow_schema(file.schema_descr(), file.key_value_metadata())
}

/// A reader of Parquet bytes whose end is an error, not the end of a stream: what every
/// [`ChunkReader::get_read`] of flowret's hands out. parquet-rs reads page headers from it and
/// skips a header's unknown Thrift fields by copying their declared length into a sink; a copy
/// that meets the end of the input just stops, so a header declaring a list of 2^31 doubles
/// cost 2^31 empty reads (found by fuzzing `parquet_vectors`: a 45 KB file, 3 s of CPU, over
/// 20 s under AddressSanitizer). Ended, the first such read fails the header instead. Every
/// read parquet-rs makes through `get_read` wants bytes that are there (a footer's last 8, a
/// page header, a page of a stated size), so no valid file meets the error.
pub struct EndIsError<R>(pub R);

impl<R: std::io::Read> std::io::Read for EndIsError<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.0.read(buf)?;
        if n == 0 && !buf.is_empty() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "the Parquet bytes end inside a page header or page",
            ));
        }
        Ok(n)
    }
}

/// A Parquet file to read: a local file, or an object's bytes fetched whole from an object
/// store root.
pub enum ParquetInput {
    File(File),
    Bytes(Bytes),
}

impl parquet::file::reader::Length for ParquetInput {
    fn len(&self) -> u64 {
        match self {
            ParquetInput::File(f) => f.len(),
            ParquetInput::Bytes(b) => b.len() as u64,
        }
    }
}

impl parquet::file::reader::ChunkReader for ParquetInput {
    type T = EndIsError<Box<dyn std::io::Read + Send>>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        Ok(EndIsError(match self {
            ParquetInput::File(f) => Box::new(f.get_read(start)?),
            ParquetInput::Bytes(b) => Box::new(b.get_read(start)?),
        }))
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        match self {
            ParquetInput::File(f) => f.get_bytes(start, length),
            ParquetInput::Bytes(b) => b.get_bytes(start, length),
        }
    }
}

impl ParquetInput {
    /// A Parquet reader over `rel` under `root` (footer read); errors name `display`.
    pub fn reader(
        root: &Root,
        rel: &str,
        display: &str,
    ) -> Result<ParquetRecordBatchReaderBuilder<Self>, String> {
        reader_builder(Self::open(root, rel, display)?)
            .map_err(|e| format!("{display}: not a readable Parquet file: {e}"))
    }

    /// Opens `rel` under `root`; errors name `display` (the path as the user sees it).
    pub fn open(root: &Root, rel: &str, display: &str) -> Result<Self, String> {
        Ok(match root.local_path() {
            Some(dir) => ParquetInput::File(
                File::open(dir.join(rel)).map_err(|e| format!("{display}: {e}"))?,
            ),
            None => ParquetInput::Bytes(
                root.read(rel)
                    .map_err(|e| e.to_string())?
                    .ok_or_else(|| format!("{display}: disappeared while the job ran"))?,
            ),
        })
    }
}

/// Errors writing a Parquet output. Each names the output path.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("{path}: {source}")]
    Parquet { path: String, source: ParquetError },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Writer properties for a schema: binary columns (image bytes) and embedding-width float
/// vectors uncompressed, without dictionary or statistics; everything else zstd.
pub fn writer_properties(schema: &Schema) -> WriterProperties {
    properties_builder(schema).build()
}

/// [`writer_properties`], with no dictionary for the top-level `columns`: for columns whose
/// values are all or nearly all distinct (a rank, a distance), where a dictionary only grows
/// until arrow-rs gives it up for plain encoding. Measured on the retrieval bench's 352,000-row
/// manifest: `distance` took 38.5 ms and 1.46 MB with the dictionary, 16.7 ms and 0.82 MB
/// without; `rank` 29.9 ms and 651 KB, 21.6 ms and 370 KB.
pub fn writer_properties_without_dictionary(schema: &Schema, columns: &[&str]) -> WriterProperties {
    columns
        .iter()
        .fold(properties_builder(schema), |b, c| {
            b.set_column_dictionary_enabled(ColumnPath::new(vec![c.to_string()]), false)
        })
        .build()
}

/// [`writer_properties`], with the values of the top-level list `columns` written in
/// Parquet's BYTE_STREAM_SPLIT encoding: the k-th bytes of all values are stored together, so
/// the sign and exponent bytes of a smooth float field, nearly constant, compress to little,
/// where zstd over whole floats finds few repeats. arrow-rs and pyarrow read it for every
/// type; DuckDB (2.0) only for 4- and 8-byte values (f32, f64, i32, i64), not for f16's
/// 2-byte fixed-length byte arrays.
pub fn writer_properties_byte_stream_split(schema: &Schema, columns: &[&str]) -> WriterProperties {
    let mut b = properties_builder(schema);
    for name in columns {
        let Ok(field) = schema.field_with_name(name) else {
            continue;
        };
        let path = match field.data_type() {
            DataType::FixedSizeList(item, _) | DataType::List(item) => {
                vec![field.name().clone(), "list".into(), item.name().clone()]
            }
            _ => vec![field.name().clone()],
        };
        b = b
            .set_column_dictionary_enabled(ColumnPath::new(path.clone()), false)
            .set_column_encoding(ColumnPath::new(path), Encoding::BYTE_STREAM_SPLIT);
    }
    b.build()
}

/// zstd at `level`, one of flowret's constant levels ([`ZSTD_LEVEL`] and the like), which
/// zstd accepts (1 - 22).
pub fn zstd(level: i32) -> Compression {
    Compression::ZSTD(ZstdLevel::try_new(level).expect("flowret's zstd levels are valid"))
}

fn properties_builder(schema: &Schema) -> WriterPropertiesBuilder {
    let mut b = WriterProperties::builder()
        .set_compression(zstd(ZSTD_LEVEL))
        // Row groups are closed by the writer's caller at episode boundaries.
        .set_max_row_group_row_count(None);
    for f in schema.fields() {
        let mut binary_paths = Vec::new();
        match f.data_type() {
            DataType::Binary | DataType::LargeBinary => binary_paths.push(vec![f.name().clone()]),
            DataType::Struct(children) => {
                for c in children {
                    if matches!(c.data_type(), DataType::Binary | DataType::LargeBinary) {
                        binary_paths.push(vec![f.name().clone(), c.name().clone()]);
                    }
                }
            }
            // Wide numeric lists (flow fields, embeddings): per-value dictionaries and min/max
            // statistics over thousands of values a row cost the writer most of its time
            // (measured: half the flow stage on f16 fields) and help no reader.
            DataType::FixedSizeList(item, n) if *n as usize >= WIDE_LIST => {
                let col =
                    ColumnPath::new(vec![f.name().clone(), "list".into(), item.name().clone()]);
                b = b
                    .set_column_dictionary_enabled(col.clone(), false)
                    .set_column_statistics_enabled(col, EnabledStatistics::None);
            }
            DataType::FixedSizeList(item, n)
                if *n as usize >= VECTOR_LIST
                    && matches!(item.data_type(), DataType::Float32 | DataType::Float16) =>
            {
                let col =
                    ColumnPath::new(vec![f.name().clone(), "list".into(), item.name().clone()]);
                b = b
                    .set_column_dictionary_enabled(col.clone(), false)
                    .set_column_compression(col.clone(), Compression::UNCOMPRESSED)
                    .set_column_statistics_enabled(col, EnabledStatistics::None);
            }
            _ => {}
        }
        for p in binary_paths {
            let col = ColumnPath::new(p);
            b = b
                .set_column_compression(col.clone(), Compression::UNCOMPRESSED)
                .set_column_dictionary_enabled(col.clone(), false)
                .set_column_statistics_enabled(col, EnabledStatistics::None);
        }
    }
    b
}

/// Writes `batches` as one Parquet file (one row group) at a local `path`, through a staged
/// file like every table file, so a failed write leaves nothing at `path`. The folder must
/// exist. Returns rows and bytes written.
pub fn write_local_file(
    path: &std::path::Path,
    schema: &std::sync::Arc<Schema>,
    batches: &[RecordBatch],
) -> Result<(u64, u64), WriteError> {
    let display = path.display().to_string();
    let folder = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    // Root::open would create a missing folder; an output path names an existing one.
    std::fs::metadata(folder).map_err(|source| StoreError::Io {
        path: folder.display().to_string(),
        source,
    })?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| StoreError::Io {
            path: display.clone(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"),
        })?;
    let batch =
        arrow::compute::concat_batches(schema, batches).map_err(|e| WriteError::Parquet {
            path: display.clone(),
            source: ParquetError::ArrowError(e.to_string()),
        })?;
    let root = Root::open(&folder.display().to_string())?;
    write_batch(&root, name, &batch)
}

/// `batch` with the validity bitmap of every column that has no NULLs dropped. A slice keeps
/// its batch's bitmap where a copy has none, and arrow-rs encodes a column with a bitmap in
/// smaller steps than one without, so without this the bytes would depend on which pieces
/// were copied.
fn without_empty_validity(batch: RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
    if batch
        .columns()
        .iter()
        .all(|c| c.nulls().is_none() || c.null_count() > 0)
    {
        return Ok(batch);
    }
    let columns = batch
        .columns()
        .iter()
        .map(|c| {
            if c.nulls().is_some() && c.null_count() == 0 {
                Ok(arrow::array::make_array(
                    c.to_data().into_builder().nulls(None).build()?,
                ))
            } else {
                Ok(c.clone())
            }
        })
        .collect::<Result<Vec<_>, arrow::error::ArrowError>>()?;
    RecordBatch::try_new(batch.schema(), columns)
}

/// Writes `batch` as a whole file of one row group at `rel` under `root`, visible only once
/// complete. Returns rows and bytes written.
pub fn write_batch(root: &Root, rel: &str, batch: &RecordBatch) -> Result<(u64, u64), WriteError> {
    write_batch_with(root, rel, batch, writer_properties(&batch.schema()))
}

/// [`write_batch`] with the writer properties `props`.
pub fn write_batch_with(
    root: &Root,
    rel: &str,
    batch: &RecordBatch,
    props: WriterProperties,
) -> Result<(u64, u64), WriteError> {
    let mut w = TableWriter::create_with(root, rel, &batch.schema(), props)?;
    w.write_row_group(batch)?;
    w.commit()
}

/// [`write_batch`] of `columns` under `schema`; a column that does not fit the schema is an
/// error naming `rel`.
pub fn write_columns(
    root: &Root,
    rel: &str,
    schema: &std::sync::Arc<Schema>,
    columns: Vec<arrow::array::ArrayRef>,
) -> Result<(u64, u64), WriteError> {
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| WriteError::Parquet {
        path: rel.to_string(),
        source: e.into(),
    })?;
    write_batch(root, rel, &batch)
}

/// A Parquet file being written to a staged file; visible only after [`TableWriter::commit`].
pub struct TableWriter {
    rel: String,
    staged: StagedFile,
    writer: SerializedFileWriter<File>,
    /// Column writers for each row group, configured as `ArrowWriter` configures its own.
    columns: ArrowRowGroupWriterFactory,
    schema: std::sync::Arc<Schema>,
    rows: u64,
}

impl TableWriter {
    /// Starts `rel` under `root` with `schema` (its metadata becomes the file's key-value
    /// metadata).
    pub fn create(
        root: &Root,
        rel: &str,
        schema: &std::sync::Arc<Schema>,
    ) -> Result<Self, WriteError> {
        Self::create_with(root, rel, schema, writer_properties(schema))
    }

    /// [`TableWriter::create`] with the writer properties `props`.
    pub fn create_with(
        root: &Root,
        rel: &str,
        schema: &std::sync::Arc<Schema>,
        props: WriterProperties,
    ) -> Result<Self, WriteError> {
        let staged = root.stage(rel)?;
        let file = File::create(staged.path()).map_err(|source| StoreError::Io {
            path: staged.path().display().to_string(),
            source,
        })?;
        // Through `ArrowWriter`, so the file carries the same properties and embedded Arrow
        // schema as one it wrote; its lower-level writer then takes the column chunks.
        let (writer, columns) = ArrowWriter::try_new(file, schema.clone(), Some(props))
            .and_then(|w| w.into_serialized_writer())
            .map_err(|source| WriteError::Parquet {
                path: rel.to_string(),
                source,
            })?;
        Ok(TableWriter {
            rel: rel.to_string(),
            staged,
            writer,
            columns,
            schema: schema.clone(),
            rows: 0,
        })
    }

    /// The output's path relative to the root.
    pub fn rel(&self) -> &str {
        &self.rel
    }

    /// The schema the file is written with.
    pub fn schema(&self) -> arrow::datatypes::SchemaRef {
        self.schema.clone()
    }

    /// Writes `batch` as one row group and closes it (an empty batch writes nothing).
    pub fn write_row_group(&mut self, batch: &RecordBatch) -> Result<(), WriteError> {
        if batch.num_rows() == 0 {
            // As `ArrowWriter`: an empty batch adds no row group.
            return Ok(());
        }
        let mut writers = self.column_writers()?;
        write_piece(&self.schema, &mut writers, batch).map_err(|e| self.error(e))?;
        self.close_row_group(writers, batch.num_rows())
    }

    /// Starts a row group that takes its rows batch by batch as they come (from a query's
    /// stream, say) and is closed by [`RowGroupWriter::finish`]. Each column writer takes the
    /// rows in pieces cut on a fixed grid of [`ROW_GROUP_PIECE_ROWS`] rows of the row group,
    /// so the file's bytes depend on the rows alone, not on how the caller's batches split them
    /// (a query's batches do not split the same way on every thread count). A piece is encoded
    /// as soon as its rows are in, so the encoding overlaps whatever produces the next batch.
    pub fn row_group(&mut self) -> RowGroupWriter<'_> {
        RowGroupWriter {
            table: self,
            writers: None,
            open: Vec::new(),
            open_rows: 0,
            rows: 0,
            max_rows: None,
        }
    }

    /// As [`TableWriter::row_group`], but a row group is closed, and the next one begun, each
    /// time it holds `pieces` pieces of [`ROW_GROUP_PIECE_ROWS`] rows: a stream of any length
    /// is written with a row group's encoded columns, not the whole file's, in memory. The
    /// cuts fall on the same grid, so the bytes still depend on the rows alone.
    pub fn row_groups_of(&mut self, pieces: usize) -> RowGroupWriter<'_> {
        let mut group = self.row_group();
        group.max_rows = Some(pieces.max(1) * ROW_GROUP_PIECE_ROWS);
        group
    }

    fn error(&self, source: ParquetError) -> WriteError {
        write_error(&self.rel)(source)
    }

    /// Column writers for the next row group (the index is how many the file writer has
    /// closed).
    fn column_writers(&mut self) -> Result<Vec<ArrowColumnWriter>, WriteError> {
        let index = self.writer.flushed_row_groups().len();
        self.columns
            .create_column_writers(index)
            .map_err(|e| self.error(e))
    }

    /// Closes `writers`' column chunks (encoded in parallel) as one row group of `rows` rows.
    fn close_row_group(
        &mut self,
        writers: Vec<ArrowColumnWriter>,
        rows: usize,
    ) -> Result<(), WriteError> {
        // A closure over the path alone: the file writer is borrowed mutably beside it.
        let error = write_error(&self.rel);
        let chunks: Vec<ArrowColumnChunk> = writers
            .into_par_iter()
            .map(ArrowColumnWriter::close)
            .collect::<Result<_, ParquetError>>()
            .map_err(&error)?;
        let mut row_group = self.writer.next_row_group().map_err(&error)?;
        for chunk in chunks {
            chunk.append_to_row_group(&mut row_group).map_err(&error)?;
        }
        row_group.close().map_err(&error)?;
        self.rows += rows as u64;
        Ok(())
    }

    /// Finishes the file and makes it visible; returns rows and bytes written.
    pub fn commit(self) -> Result<(u64, u64), WriteError> {
        let TableWriter {
            rel,
            staged,
            writer,
            columns: _,
            schema: _,
            rows,
        } = self;
        writer.close().map_err(|source| WriteError::Parquet {
            path: rel.clone(),
            source,
        })?;
        let bytes = std::fs::metadata(staged.path())
            .map(|m| m.len())
            .unwrap_or(0);
        staged.commit()?;
        Ok((rows, bytes))
    }
}

/// One row group of a [`TableWriter`], written batch by batch ([`TableWriter::row_group`]).
/// Dropped without [`RowGroupWriter::finish`], it adds nothing to the file.
pub struct RowGroupWriter<'a> {
    table: &'a mut TableWriter,
    /// Created with the first rows, so a row group that gets none leaves no trace.
    writers: Option<Vec<ArrowColumnWriter>>,
    /// Slices of the piece being gathered across the caller's batch boundaries, and their rows.
    open: Vec<RecordBatch>,
    open_rows: usize,
    /// Rows written to the open row group.
    rows: usize,
    /// Rows after which the open row group is closed ([`TableWriter::row_groups_of`]).
    max_rows: Option<usize>,
}

impl RowGroupWriter<'_> {
    /// Takes `batch`'s rows (all of the table's schema) after those already taken, encoding
    /// each piece of the grid they complete: a piece that lies inside `batch` is a slice of
    /// it (no copy); only a piece across batches' boundaries is copied.
    pub fn push(&mut self, batch: &RecordBatch) -> Result<(), WriteError> {
        let grid = ROW_GROUP_PIECE_ROWS;
        let mut at = 0;
        while at < batch.num_rows() {
            let take = (grid - self.open_rows).min(batch.num_rows() - at);
            let slice = batch.slice(at, take);
            at += take;
            if self.open_rows == 0 && take == grid {
                self.write(slice)?;
                continue;
            }
            self.open.push(slice);
            self.open_rows += take;
            if self.open_rows == grid {
                let piece = self.take_open()?;
                self.write(piece)?;
            }
        }
        Ok(())
    }

    /// Encodes the last, partial piece and closes the row group (no rows: writes nothing).
    pub fn finish(mut self) -> Result<(), WriteError> {
        if self.open_rows > 0 {
            let piece = self.take_open()?;
            self.write(piece)?;
        }
        match self.writers.take() {
            Some(writers) => self.table.close_row_group(writers, self.rows),
            None => Ok(()),
        }
    }

    /// The gathered slices as one piece.
    fn take_open(&mut self) -> Result<RecordBatch, WriteError> {
        let piece = match self.open.len() {
            1 => self.open.pop().expect("one slice"),
            _ => arrow::compute::concat_batches(&self.table.schema, &self.open)
                .map_err(|e| self.table.error(e.into()))?,
        };
        self.open.clear();
        self.open_rows = 0;
        Ok(piece)
    }

    fn write(&mut self, piece: RecordBatch) -> Result<(), WriteError> {
        let piece = without_empty_validity(piece).map_err(|e| self.table.error(e.into()))?;
        let mut writers = match self.writers.take() {
            Some(w) => w,
            None => self.table.column_writers()?,
        };
        let written = write_piece(&self.table.schema, &mut writers, &piece);
        self.writers = Some(writers);
        written.map_err(|e| self.table.error(e))?;
        self.rows += piece.num_rows();
        if self.max_rows.is_some_and(|max| self.rows >= max) {
            if let Some(writers) = self.writers.take() {
                self.table.close_row_group(writers, self.rows)?;
            }
            self.rows = 0;
        }
        Ok(())
    }
}

/// A Parquet error as a write error naming `rel`.
fn write_error(rel: &str) -> impl Fn(ParquetError) -> WriteError + '_ {
    move |source| WriteError::Parquet {
        path: rel.to_string(),
        source,
    }
}

/// Hands `piece` to every column writer, the columns in parallel (a struct field has several
/// leaves, hence several writers).
fn write_piece(
    schema: &Schema,
    writers: &mut [ArrowColumnWriter],
    piece: &RecordBatch,
) -> Result<(), ParquetError> {
    let mut leaves = Vec::with_capacity(writers.len());
    for (field, column) in schema.fields().iter().zip(piece.columns()) {
        leaves.extend(compute_leaves(field, column)?);
    }
    if leaves.len() != writers.len() {
        return Err(ParquetError::General(format!(
            "{} leaf columns for {} column writers",
            leaves.len(),
            writers.len()
        )));
    }
    writers
        .par_iter_mut()
        .zip(leaves)
        .try_for_each(|(w, leaf)| w.write(&leaf))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, StringArray, UInt32Array};
    use arrow::datatypes::Field;
    use std::sync::Arc;

    /// A batch with the column kinds flowret writes: strings (with NULLs), integers, a narrow
    /// and a wide float vector.
    fn batch(rows: usize, seed: u32) -> RecordBatch {
        let item = Arc::new(Field::new_list_field(DataType::Float32, true));
        let vector = |width: usize| -> ArrayRef {
            let values: Vec<f32> = (0..rows * width)
                .map(|i| {
                    ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 7.0
                })
                .collect();
            Arc::new(
                FixedSizeListArray::try_new(
                    item.clone(),
                    width as i32,
                    Arc::new(Float32Array::from(values)),
                    None,
                )
                .unwrap(),
            )
        };
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode_id", DataType::Utf8, true),
            Field::new("step", DataType::UInt32, false),
            Field::new("z", vector(64).data_type().clone(), false),
            Field::new("image", vector(WIDE_LIST).data_type().clone(), false),
        ]));
        RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from_iter((0..rows).map(|i| {
                    (i % 11 != 3).then(|| format!("ep-{}", (i as u32 + seed) / 17))
                }))),
                Arc::new(UInt32Array::from_iter_values(
                    (0..rows as u32).map(|i| i % 100),
                )),
                vector(64),
                vector(WIDE_LIST),
            ],
        )
        .unwrap()
    }

    #[test]
    fn parallel_columns_write_the_bytes_arrow_writer_writes() {
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        let groups = [batch(5000, 1), batch(0, 2), batch(1234, 3)];
        let schema = groups[0].schema();
        let mut w = TableWriter::create(&root, "t/part-0.parquet", &schema).unwrap();
        for b in &groups {
            w.write_row_group(b).unwrap();
        }
        assert_eq!(w.commit().unwrap().0, 6234);
        let ours = root.read("t/part-0.parquet").unwrap().unwrap();
        let mut reference = Vec::new();
        let mut aw = ArrowWriter::try_new(
            &mut reference,
            schema.clone(),
            Some(writer_properties(&schema)),
        )
        .unwrap();
        for b in &groups {
            aw.write(b).unwrap();
            aw.flush().unwrap();
        }
        aw.close().unwrap();
        assert_eq!(ours.len(), reference.len());
        assert!(ours[..] == reference[..], "the files differ");
    }

    /// `batches` as one row group, pushed one by one.
    fn write_batches(w: &mut TableWriter, batches: &[RecordBatch]) {
        let mut group = w.row_group();
        for b in batches {
            group.push(b).unwrap();
        }
        group.finish().unwrap();
    }

    #[test]
    fn a_row_group_from_batches_has_the_same_bytes_however_its_rows_are_batched() {
        use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
        let rows = 2 * ROW_GROUP_PIECE_ROWS + 1234;
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode_id", DataType::Utf8, true),
            Field::new("step", DataType::UInt32, true),
        ]));
        let all = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from_iter(
                    (0..rows).map(|i| (i % 13 != 5).then(|| format!("ep-{}", i / 97))),
                )),
                // NULLs only in the last piece: the levels of the others are uniform.
                Arc::new(UInt32Array::from_iter(
                    (0..rows as u32).map(|i| (i < rows as u32 - 7).then_some(i % 100)),
                )),
            ],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        let write = |name: &str, cuts: &[usize]| {
            let mut batches = Vec::new();
            let mut at = 0;
            for &end in cuts.iter().chain([rows].iter()) {
                batches.push(all.slice(at, end - at));
                at = end;
            }
            let mut w = TableWriter::create(&root, name, &schema).unwrap();
            write_batches(&mut w, &batches);
            assert_eq!(w.commit().unwrap().0, rows as u64);
            root.read(name).unwrap().unwrap()
        };
        let whole = write("whole.parquet", &[]);
        for (i, cuts) in [
            vec![ROW_GROUP_PIECE_ROWS, 2 * ROW_GROUP_PIECE_ROWS],
            vec![1, 2, 40_000],
            vec![ROW_GROUP_PIECE_ROWS - 1, ROW_GROUP_PIECE_ROWS, rows - 1],
            vec![10, 10, 10, 50_000],
        ]
        .iter()
        .enumerate()
        {
            let cut = write(&format!("cut-{i}.parquet"), cuts);
            assert!(cut[..] == whole[..], "cuts {cuts:?} change the bytes");
        }
        let read: Vec<RecordBatch> = ParquetRecordBatchReaderBuilder::try_new(whole)
            .unwrap()
            .build()
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let read = arrow::compute::concat_batches(&read[0].schema(), &read).unwrap();
        assert_eq!(read.columns(), all.columns());
        // A single batch of at most one piece is what `write_row_group` writes.
        let small = all.slice(0, 5000);
        let mut w = TableWriter::create(&root, "one.parquet", &schema).unwrap();
        w.write_row_group(&small).unwrap();
        w.commit().unwrap();
        let mut w = TableWriter::create(&root, "pieces.parquet", &schema).unwrap();
        write_batches(&mut w, &[small.slice(0, 10), small.slice(10, 4990)]);
        w.commit().unwrap();
        assert!(root.read("one.parquet").unwrap() == root.read("pieces.parquet").unwrap());
    }

    #[test]
    fn row_groups_of_closes_a_group_every_n_pieces_and_keeps_the_bytes_of_the_rows_alone() {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        let rows = 5 * ROW_GROUP_PIECE_ROWS + 321;
        let schema = Arc::new(Schema::new(vec![Field::new(
            "step",
            DataType::UInt32,
            false,
        )]));
        let all = RecordBatch::try_new(
            schema.clone(),
            vec![Arc::new(UInt32Array::from_iter_values(0..rows as u32))],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        let write = |name: &str, cuts: &[usize]| {
            let mut w = TableWriter::create(&root, name, &schema).unwrap();
            let mut group = w.row_groups_of(2);
            let mut at = 0;
            for &end in cuts.iter().chain([rows].iter()) {
                group.push(&all.slice(at, end - at)).unwrap();
                at = end;
            }
            group.finish().unwrap();
            assert_eq!(w.commit().unwrap().0, rows as u64);
            root.read(name).unwrap().unwrap()
        };
        let whole = write("whole.parquet", &[]);
        let cut = write("cut.parquet", &[7, 2 * ROW_GROUP_PIECE_ROWS + 1, rows - 3]);
        assert!(cut[..] == whole[..], "the batches' cuts change the bytes");
        let reader = SerializedFileReader::new(whole).unwrap();
        let groups: Vec<i64> = (0..reader.num_row_groups())
            .map(|i| reader.metadata().row_group(i).num_rows())
            .collect();
        let two = 2 * ROW_GROUP_PIECE_ROWS as i64;
        assert_eq!(groups, vec![two, two, ROW_GROUP_PIECE_ROWS as i64 + 321]);
    }

    #[test]
    fn a_row_group_left_unfinished_or_given_no_rows_adds_nothing_to_the_file() {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        let rows = batch(3000, 7);
        let schema = rows.schema();
        let mut w = TableWriter::create(&root, "t.parquet", &schema).unwrap();
        // Rows taken, then dropped unfinished (a query that failed half way).
        let mut group = w.row_group();
        group.push(&rows.slice(0, 2000)).unwrap();
        drop(group);
        // Only empty batches: no row group at all.
        let mut group = w.row_group();
        group.push(&rows.slice(0, 0)).unwrap();
        group.finish().unwrap();
        w.write_row_group(&rows.slice(2000, 1000)).unwrap();
        assert_eq!(w.commit().unwrap().0, 1000);
        let file = root.read("t.parquet").unwrap().unwrap();
        let reader = SerializedFileReader::new(file).unwrap();
        assert_eq!(reader.metadata().num_row_groups(), 1);
        assert_eq!(reader.metadata().file_metadata().num_rows(), 1000);
    }

    #[test]
    fn columns_named_distinct_are_written_without_a_dictionary_and_read_back_the_same() {
        use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
        use parquet::basic::Encoding;
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        let b = batch(3000, 4);
        let props = writer_properties_without_dictionary(&b.schema(), &["step"]);
        write_batch_with(&root, "t.parquet", &b, props).unwrap();
        let bytes = root.read("t.parquet").unwrap().unwrap();
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes).unwrap();
        let dictionary = |leaf: usize| {
            reader
                .metadata()
                .row_group(0)
                .column(leaf)
                .encodings()
                .any(|e| matches!(e, Encoding::RLE_DICTIONARY | Encoding::PLAIN_DICTIONARY))
        };
        assert!(dictionary(0), "episode_id keeps its dictionary");
        assert!(!dictionary(1), "step is written plain");
        let back: Vec<RecordBatch> = reader.build().unwrap().map(|b| b.unwrap()).collect();
        assert_eq!(
            arrow::compute::concat_batches(&b.schema(), &back).unwrap(),
            b
        );
    }
}
