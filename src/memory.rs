//! How the process's allocator treats frame-sized buffers.
//!
//! Each restoration hands out new full-frame images (the restored frames and
//! masks are the caller's) and frees others. glibc returns freed chunks of a
//! few megabytes to the kernel (through `munmap`, or by trimming the heap),
//! so every pair faults the same memory back in, a page at a time, zeroed:
//! about 1 800 faults and 2.5 ms of a 40 ms restoration at 1280×720. A
//! process that restores pair after pair of one size should keep them
//! instead; its footprint is then its peak, which is bounded by the frame
//! size and the channel depths.

/// Keeps freed buffers in the process for reuse: large allocations come
/// from the heap and the heap is not trimmed. Call once, early, in a
/// process that restores frames (the daemon, `wiperd restore`, benchmarks).
/// A no-op where the C library is not glibc.
pub fn keep_freed_buffers() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // Above any frame's buffer (8192² RGB is 192 MiB; cameras are far
        // smaller), and no trimming.
        const MMAP_THRESHOLD: libc::c_int = 256 << 20;
        const TRIM_THRESHOLD: libc::c_int = libc::c_int::MAX;
        // SAFETY: mallopt only changes allocator parameters; it is called
        // before the process has threads that allocate concurrently with it
        // (and glibc serialises it against allocation anyway).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    }
}
