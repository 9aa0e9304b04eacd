//! Column-chunk buffers that are used again: a scan reads each vector column chunk of a local
//! file into a buffer from its pool, the values are gathered in that buffer
//! ([`crate::store::fixed_list`]), and the Arrow array over them hands the buffer back to the
//! pool when its last reference is dropped, so the next chunk is read into memory the process
//! already holds.
//!
//! Why: a retrieval's scan reads every embedding once (10^6 vectors of 64 floats are 256 MB)
//! and each array is dropped as soon as the kernel has scored it. A fresh buffer per chunk
//! costs a page fault, a zeroed page and a memory-cgroup charge per 4 KiB of it, and on a
//! virtual machine whose host reclaims freed guest memory, far more; with the pool only the
//! first few chunks of a scan take fresh memory.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::ptr::NonNull;
use std::sync::{Arc, Mutex};

use arrow::buffer::Buffer;
use bytes::{Bytes, BytesMut};

/// Buffers a pool keeps for reuse; one handed back beyond these is freed. A scan holds about
/// one chunk per partition in flight plus the one being read, so four cover two partitions.
pub const KEPT_BUFFERS: usize = 4;

/// A pool of chunk buffers, shared by the partitions of one scan.
#[derive(Debug, Default)]
pub struct ChunkPool {
    free: Mutex<Vec<Vec<u8>>>,
}

/// The memory under an Arrow buffer that [`ChunkPool::lend`] made: handed back on drop.
struct Lent {
    bytes: BytesMut,
    pool: Arc<ChunkPool>,
}

impl Drop for Lent {
    fn drop(&mut self) {
        let mut bytes = std::mem::take(&mut self.bytes);
        // Emptied first, so turning it back into a `Vec` moves no bytes.
        bytes.clear();
        self.pool.give(Vec::from(bytes));
    }
}

impl ChunkPool {
    /// An empty pool.
    pub fn new() -> Arc<ChunkPool> {
        Arc::new(ChunkPool::default())
    }

    /// An empty buffer with room for `len` bytes: a kept one when one is large enough.
    fn take(&self, len: usize) -> Vec<u8> {
        let kept = self.free.lock().ok().and_then(|mut free| {
            let i = free.iter().position(|b| b.capacity() >= len)?;
            Some(free.swap_remove(i))
        });
        match kept {
            Some(mut b) => {
                b.clear();
                b
            }
            None => Vec::with_capacity(len),
        }
    }

    /// Keeps `buffer` for a later read, unless the pool is full.
    fn give(&self, buffer: Vec<u8>) {
        if let Ok(mut free) = self.free.lock() {
            if free.len() < KEPT_BUFFERS {
                free.push(buffer);
            }
        }
    }

    /// How many buffers the pool keeps now.
    pub fn kept(&self) -> usize {
        self.free.lock().map(|f| f.len()).unwrap_or(0)
    }

    /// `len` bytes of the local file `path` from `offset`, read into a pool buffer (an error
    /// when the file ends first).
    pub fn read(&self, path: &Path, offset: u64, len: usize) -> std::io::Result<Bytes> {
        let mut buffer = self.take(len);
        let mut file = File::open(path)?;
        file.seek(SeekFrom::Start(offset))?;
        // `read_to_end` reads into the spare capacity as it is, without zeroing it first.
        file.take(len as u64).read_to_end(&mut buffer)?;
        if buffer.len() != len {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!(
                    "{len} bytes at offset {offset} were asked for, the file ends after {}",
                    buffer.len()
                ),
            ));
        }
        Ok(Bytes::from(buffer))
    }

    /// An Arrow buffer over `bytes` (moved in; nothing else may hold its memory), whose memory
    /// comes back to this pool when the buffer and every slice of it are dropped.
    pub fn lend(self: &Arc<Self>, bytes: BytesMut) -> Buffer {
        let len = bytes.len();
        let ptr = NonNull::new(bytes.as_ptr() as *mut u8).unwrap_or(NonNull::dangling());
        let owner = Arc::new(Lent {
            bytes,
            pool: Arc::clone(self),
        });
        // SAFETY: `ptr` points at `len` initialised bytes owned by `owner.bytes`, which the
        // buffer keeps alive; moving a `BytesMut` does not move its memory, and nothing
        // writes to it until `Lent::drop`, when no buffer over it is left.
        unsafe { Buffer::from_custom_allocation(ptr, len, owner) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_go_back_into_the_memory_of_dropped_buffers() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.bin");
        let data: Vec<u8> = (0..100_000u32).map(|i| (i % 251) as u8).collect();
        std::fs::write(&path, &data).unwrap();
        let pool = ChunkPool::new();
        let first = pool.read(&path, 1000, 50_000).unwrap();
        assert_eq!(&first[..], &data[1000..51_000]);
        let at = first.as_ptr();
        let buffer = pool.lend(first.try_into_mut().unwrap());
        assert_eq!(buffer.as_slice(), &data[1000..51_000]);
        let slice = buffer.slice(10);
        drop(buffer);
        assert_eq!(pool.kept(), 0, "a slice still holds the memory");
        assert_eq!(slice.as_slice(), &data[1010..51_000]);
        drop(slice);
        assert_eq!(pool.kept(), 1);
        // A read that fits takes the kept memory; one that does not gets its own.
        let second = pool.read(&path, 7, 40_000).unwrap();
        assert_eq!(&second[..], &data[7..40_007]);
        assert!(std::ptr::eq(second.as_ptr(), at));
        assert_eq!(pool.kept(), 0);
        let big = pool.read(&path, 0, 100_000).unwrap();
        assert_eq!(&big[..], &data[..]);
        // Past the end of the file is an error, naming what was asked for.
        let err = pool.read(&path, 99_000, 5_000).unwrap_err().to_string();
        assert!(err.contains("5000 bytes at offset 99000"), "{err}");
    }

    #[test]
    fn a_full_pool_frees_what_comes_back() {
        let pool = ChunkPool::new();
        for _ in 0..KEPT_BUFFERS + 2 {
            pool.give(Vec::with_capacity(16));
        }
        assert_eq!(pool.kept(), KEPT_BUFFERS);
    }
}
