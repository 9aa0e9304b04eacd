//! TFRecord framing: the container TensorFlow's `TFRecordWriter` and TFDS write.
//!
//! Each record is `u64 length (LE) | u32 masked_crc32c(length bytes) | data | u32
//! masked_crc32c(data)` (`tensorflow/tsl/lib/io/record_writer.cc`). There is no file header,
//! footer or index, so a reader streams records back to back and must treat a damaged length
//! as the end of what it can trust: after a length CRC mismatch or a truncated record nothing
//! further in the file can be located. A data CRC mismatch, by contrast, damages one record
//! only; the reader reports it and carries on with the next.

use std::io::{self, Read, Write};

use bytes::{Bytes, BytesMut};

/// Bytes before a record's data: the length and its masked CRC.
pub const HEADER_LEN: usize = 12;
/// Bytes after a record's data: its masked CRC.
pub const FOOTER_LEN: usize = 4;
/// The constant added when masking a CRC (`tensorflow/tsl/lib/hash/crc32c.h: kMaskDelta`).
const CRC_MASK_DELTA: u32 = 0xa282_ead8;
/// The most a record's buffer is given before its bytes arrive when the stream's length is
/// unknown: a length field passes its CRC whenever the writer computed one, so without a
/// length to check it against, the buffer grows (doubling) with the data actually read, and a
/// record claiming terabytes costs what the stream holds, not what it claims.
const UNTRUSTED_FIRST_READ: usize = 1 << 20;

/// Masks a CRC-32C the way TensorFlow stores it, so CRCs of data that itself holds CRCs stay
/// well distributed.
pub fn mask_crc(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(CRC_MASK_DELTA)
}

/// The masked CRC-32C (Castagnoli) of `data`, as stored in a TFRecord header or footer.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    mask_crc(crc32c::crc32c(data))
}

/// One record read from a TFRecord stream.
#[derive(Debug, Clone)]
pub struct Record {
    /// Index of the record in its file, counting damaged records too.
    pub index: u64,
    /// Byte offset of the record's header in its file.
    pub offset: u64,
    /// The record's payload.
    pub data: Bytes,
}

/// What can go wrong while reading TFRecord framing. Every variant carries the byte offset of
/// the record it concerns.
#[derive(Debug, thiserror::Error)]
pub enum FramingError {
    /// The file ends inside a record.
    #[error(
        "truncated record at offset {offset}: needs {needed} bytes, file has {available} left"
    )]
    Truncated {
        offset: u64,
        needed: u64,
        available: u64,
    },
    /// The length header does not match its CRC: the length cannot be trusted, so the rest of
    /// the file cannot be located.
    #[error(
        "length CRC mismatch at offset {offset}: stored {stored:#010x}, computed {computed:#010x}"
    )]
    LengthCrc {
        offset: u64,
        stored: u32,
        computed: u32,
    },
    /// The record's data does not match its CRC; the next record can still be read.
    #[error("data CRC mismatch in record {index} at offset {offset}: stored {stored:#010x}, computed {computed:#010x}")]
    DataCrc {
        index: u64,
        offset: u64,
        stored: u32,
        computed: u32,
    },
    /// The underlying reader failed.
    #[error("read error at offset {offset}: {source}")]
    Io { offset: u64, source: io::Error },
}

impl FramingError {
    /// True when reading can continue with the next record after this error.
    pub fn is_recoverable(&self) -> bool {
        matches!(self, FramingError::DataCrc { .. })
    }

    /// Byte offset of the record the error concerns.
    pub fn offset(&self) -> u64 {
        match self {
            FramingError::Truncated { offset, .. }
            | FramingError::LengthCrc { offset, .. }
            | FramingError::DataCrc { offset, .. }
            | FramingError::Io { offset, .. } => *offset,
        }
    }
}

/// Streams records from a TFRecord file, checking both CRCs of every record.
///
/// Iteration ends after the last complete record, or after the first error that is not
/// [recoverable](FramingError::is_recoverable).
pub struct RecordReader<R> {
    inner: R,
    offset: u64,
    index: u64,
    /// Total stream length, when known, so an absurd length is reported as truncation before
    /// any allocation is made for it.
    total_len: Option<u64>,
    finished: bool,
    /// Read buffer reused across records: once the caller drops the previous record's data,
    /// its allocation is reclaimed instead of mapping fresh (page-faulting) memory each time.
    buf: BytesMut,
}

impl<R: Read> RecordReader<R> {
    /// Reads records from `inner`. `total_len` is the stream's length if known (a file's
    /// size); without it a corrupt length is only caught when the data runs out.
    pub fn new(inner: R, total_len: Option<u64>) -> Self {
        RecordReader {
            inner,
            offset: 0,
            index: 0,
            total_len,
            finished: false,
            buf: BytesMut::new(),
        }
    }

    /// Byte offset of the next record to be read.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    fn read_full(&mut self, buf: &mut [u8], record_offset: u64) -> Result<usize, FramingError> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.inner.read(&mut buf[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(FramingError::Io {
                        offset: record_offset,
                        source,
                    })
                }
            }
        }
        Ok(filled)
    }

    fn next_record(&mut self) -> Option<Result<Record, FramingError>> {
        let offset = self.offset;
        let mut header = [0u8; HEADER_LEN];
        let got = match self.read_full(&mut header, offset) {
            Ok(n) => n,
            Err(e) => return Some(Err(e)),
        };
        if got == 0 {
            return None;
        }
        if got < HEADER_LEN {
            return Some(Err(FramingError::Truncated {
                offset,
                needed: HEADER_LEN as u64,
                available: got as u64,
            }));
        }
        let len_bytes: [u8; 8] = header[..8].try_into().expect("8-byte slice");
        let stored = u32::from_le_bytes(header[8..12].try_into().expect("4-byte slice"));
        let computed = masked_crc32c(&len_bytes);
        if stored != computed {
            return Some(Err(FramingError::LengthCrc {
                offset,
                stored,
                computed,
            }));
        }
        let len = u64::from_le_bytes(len_bytes);
        let needed = len.saturating_add(FOOTER_LEN as u64);
        if let Some(total) = self.total_len {
            let available = total.saturating_sub(offset + HEADER_LEN as u64);
            if needed > available {
                return Some(Err(FramingError::Truncated {
                    offset,
                    needed,
                    available,
                }));
            }
        }
        let Ok(len_usize) = usize::try_from(len) else {
            return Some(Err(FramingError::Truncated {
                offset,
                needed,
                available: 0,
            }));
        };
        // Payload and footer in one read (one syscall per record on an unbuffered file) when
        // the length was checked against the stream's; else in reads that grow with the data.
        let want = len_usize.saturating_add(FOOTER_LEN);
        let mut data = std::mem::take(&mut self.buf);
        data.clear();
        data.resize(
            match self.total_len {
                Some(_) => want,
                None => want.min(UNTRUSTED_FIRST_READ),
            },
            0,
        );
        let mut filled = 0;
        loop {
            match self.read_full(&mut data[filled..], offset) {
                Ok(n) => filled += n,
                Err(e) => return Some(Err(e)),
            }
            if filled < data.len() || data.len() == want {
                break;
            }
            let grown = data.len().saturating_mul(2).min(want);
            data.resize(grown, 0);
        }
        if filled != want {
            return Some(Err(FramingError::Truncated {
                offset,
                needed,
                available: filled as u64,
            }));
        }
        let footer = data.split_off(len_usize);
        let stored = u32::from_le_bytes(footer[..].try_into().expect("4-byte footer"));
        // The footer shares the record's allocation; kept, it lets the next read reclaim the
        // whole buffer once the record's data is dropped.
        self.buf = footer;
        let index = self.index;
        self.index += 1;
        self.offset = offset + HEADER_LEN as u64 + len + FOOTER_LEN as u64;
        let computed = masked_crc32c(&data);
        if stored != computed {
            return Some(Err(FramingError::DataCrc {
                index,
                offset,
                stored,
                computed,
            }));
        }
        Some(Ok(Record {
            index,
            offset,
            data: data.freeze(),
        }))
    }
}

impl<R: Read> Iterator for RecordReader<R> {
    type Item = Result<Record, FramingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        let item = self.next_record();
        match &item {
            None => self.finished = true,
            Some(Err(e)) if !e.is_recoverable() => self.finished = true,
            _ => {}
        }
        item
    }
}

/// Writes TFRecord framing, byte for byte as TensorFlow's `TFRecordWriter` does (uncompressed).
pub struct RecordWriter<W> {
    inner: W,
    bytes_written: u64,
}

impl<W: Write> RecordWriter<W> {
    /// Frames records into `inner`.
    pub fn new(inner: W) -> Self {
        RecordWriter {
            inner,
            bytes_written: 0,
        }
    }

    /// Appends one record.
    pub fn write_record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.inner.write_all(&len)?;
        self.inner.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.inner.write_all(data)?;
        self.inner.write_all(&masked_crc32c(data).to_le_bytes())?;
        self.bytes_written += (HEADER_LEN + data.len() + FOOTER_LEN) as u64;
        Ok(())
    }

    /// Total bytes written so far, framing included.
    pub fn bytes_written(&self) -> u64 {
        self.bytes_written
    }

    /// Flushes and returns the underlying writer.
    pub fn into_inner(mut self) -> io::Result<W> {
        self.inner.flush()?;
        Ok(self.inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_published_test_vectors() {
        // Vectors from formats.md §1.1 (CRC-32C check value and TensorFlow's mask of it).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(mask_crc(0xE306_9283), 0xC78A_B0E5);
    }

    #[test]
    fn zero_length_record_is_framed_like_tensorflow() {
        let mut w = RecordWriter::new(Vec::new());
        w.write_record(b"").unwrap();
        let bytes = w.into_inner().unwrap();
        assert_eq!(
            bytes,
            [0, 0, 0, 0, 0, 0, 0, 0, 0x29, 0x03, 0x98, 0x07, 0xd8, 0xea, 0x82, 0xa2]
        );
    }

    #[test]
    fn round_trip_and_data_crc_is_recoverable() {
        let mut w = RecordWriter::new(Vec::new());
        for r in [&b"alpha"[..], b"beta", b"gamma"] {
            w.write_record(r).unwrap();
        }
        let mut bytes = w.into_inner().unwrap();
        // Flip a byte inside the second record's data.
        let second_data = HEADER_LEN + 5 + FOOTER_LEN + HEADER_LEN;
        bytes[second_data] ^= 0xff;
        let len = bytes.len() as u64;
        let items: Vec<_> = RecordReader::new(&bytes[..], Some(len)).collect();
        assert_eq!(items.len(), 3);
        assert_eq!(&items[0].as_ref().unwrap().data[..], b"alpha");
        assert!(matches!(
            items[1],
            Err(FramingError::DataCrc {
                index: 1,
                offset: 21,
                ..
            })
        ));
        let third = items[2].as_ref().unwrap();
        assert_eq!((&third.data[..], third.index), (&b"gamma"[..], 2));
    }

    #[test]
    fn truncation_and_bad_length_end_the_stream() {
        let mut w = RecordWriter::new(Vec::new());
        w.write_record(b"first").unwrap();
        w.write_record(b"second").unwrap();
        let bytes = w.into_inner().unwrap();
        let cut = &bytes[..bytes.len() - 3];
        let items: Vec<_> = RecordReader::new(cut, Some(cut.len() as u64)).collect();
        assert_eq!(items.len(), 2);
        assert!(matches!(
            items[1],
            Err(FramingError::Truncated { offset: 21, .. })
        ));
        // Same without a known length: caught when the data runs out.
        let items: Vec<_> = RecordReader::new(cut, None).collect();
        assert!(matches!(
            items[1],
            Err(FramingError::Truncated { offset: 21, .. })
        ));

        // A length of 2^40 bytes with a valid CRC over a stream of unknown length: refused as
        // truncated at what the stream holds, without a buffer of the claimed size.
        let claimed = (1u64 << 40).to_le_bytes();
        let mut huge = claimed.to_vec();
        huge.extend_from_slice(&masked_crc32c(&claimed).to_le_bytes());
        huge.extend_from_slice(&[7u8; 100]);
        let items: Vec<_> = RecordReader::new(&huge[..], None).collect();
        assert_eq!(items.len(), 1);
        assert!(matches!(
            items[0],
            Err(FramingError::Truncated {
                offset: 0,
                available: 100,
                ..
            })
        ));

        let mut bad = bytes.clone();
        bad[0] ^= 1;
        let items: Vec<_> = RecordReader::new(&bad[..], Some(bad.len() as u64)).collect();
        assert_eq!(items.len(), 1);
        assert!(matches!(
            items[0],
            Err(FramingError::LengthCrc { offset: 0, .. })
        ));
    }
}
