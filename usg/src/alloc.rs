//! The C allocator's settings for a process that trains.
//!
//! A learner's update allocates and frees the same few hundred buffers every time: the
//! activations, gradients and Adam temporaries of stacked networks, many of them 100 kB to
//! a few MB (`[6, 128, 150]` floats is 460 kB). glibc's malloc serves a request over its
//! mmap threshold (128 kB at start, raised as such blocks are freed) with a fresh `mmap`
//! and gives it back with `munmap`, and hands the top of its heap back to the system once
//! more than its trim threshold (128 kB at start) is free. Either way every update touches
//! fresh pages, and the kernel zeroes each on its first write: measured with
//! `usg bench learner`, the PDRM-MADDPG update ran at about 130 updates a second with the
//! defaults and about 180 with these settings (BENCHMARKS.md).
//!
//! The settings: blocks up to 4 MiB come from the heap, and up to 64 MiB of freed heap is
//! kept for reuse. The cost is memory held after a peak (at most those 64 MiB per malloc
//! arena); the replay pools (hundreds of MB) are single blocks over the threshold and still
//! mapped and unmapped on their own.

/// Blocks of up to this many bytes are served from the heap, not from `mmap`.
pub const MMAP_THRESHOLD: usize = 4 << 20;
/// Up to this many bytes of free memory at the top of a heap are kept, not trimmed.
pub const TRIM_THRESHOLD: usize = 64 << 20;

/// Applies [`MMAP_THRESHOLD`] and [`TRIM_THRESHOLD`] (glibc only; elsewhere nothing), and
/// says whether the allocator took both. Left alone where `GLIBC_TUNABLES` names a malloc
/// setting: the operator's choice wins.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let operator_set = std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("malloc"));
        if operator_set {
            return false;
        }
        // SAFETY: mallopt only sets allocator parameters; `main` calls this right after
        // parsing its arguments, before any thread starts. It returns 1 where it took the value.
        unsafe {
            let mmap = libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int);
            let trim = libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int);
            mmap == 1 && trim == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

#[cfg(test)]
mod tests {
    /// glibc takes both values (an mmap threshold over its maximum, 32 MiB on 64-bit
    /// systems, it would refuse).
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_takes_the_settings() {
        if std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("malloc")) {
            eprintln!("skipped: GLIBC_TUNABLES sets malloc here");
            return;
        }
        assert!(super::keep_freed_memory());
    }
}
