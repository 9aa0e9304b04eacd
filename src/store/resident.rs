//! Resident memory that follows the live heap.
//!
//! glibc's malloc serves a block from its threshold up (`M_MMAP_THRESHOLD`, 128 KiB at start)
//! with a mapping of its own, and unmaps it when it is freed. But each time such a block is
//! freed it raises the threshold to that block's size (up to 32 MiB on 64-bit): from then on
//! blocks of that size come from the per-thread arenas, and a freed one stays resident, since
//! an arena only gives back memory at its top. A query whose batches of a few MiB are built on
//! one thread and dropped on another then keeps a process's resident memory near the sum of
//! every arena's high-water mark, however little it holds live. Measured on `flowret retrieve`
//! at 10^6 prior frames (`flowret bench pipeline`'s root): a heap that peaks at 44 MB (massif)
//! in 186-205 MiB resident, and 163-168 MiB with the threshold fixed; 124 MiB either way at
//! 10^5.

/// The size from which an allocation is its own mapping: glibc's initial `M_MMAP_THRESHOLD`
/// (mallopt(3)), kept fixed.
pub const MMAP_THRESHOLD_BYTES: i32 = 128 * 1024;

/// Fixes glibc's mmap threshold at [`MMAP_THRESHOLD_BYTES`] for the whole process (setting it
/// turns its dynamic raising off): a freed large buffer goes back to the system. Nothing on
/// other C libraries.
pub fn return_large_frees() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter (glibc serialises it against
    // allocations); M_MMAP_THRESHOLD takes any value up to HEAP_MAX_SIZE / 2.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES);
    }
}
