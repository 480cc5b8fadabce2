//! How the process's allocator treats frame-sized buffers.
//!
//! A restoration into a kept [`crate::pipeline::Restoration`]
//! (`Pipeline::restore_into`) reuses its frames and masks, but frame-sized
//! buffers still come and go around it: every captured frame is a new
//! image, the daemon copies the restored frames it hands to the writer, and
//! encoding a PNG or JPEG fills a new buffer. glibc returns freed chunks of
//! a few megabytes to the kernel (through `munmap`, or by trimming the
//! heap), so each of these would fault its memory back in, a page at a
//! time, zeroed. A process that handles frame after frame of one size
//! should keep them instead; its footprint is then its peak, which is
//! bounded by the frame size and the channel depths.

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
