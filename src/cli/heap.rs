//! The heap policy of a training process. A fine-tuning step frees and reallocates the same
//! activations, gradients and scratch buffers, gigabytes of them, every step. glibc's malloc
//! hands every block over 32 MB (its largest mmap threshold), and a large free top of the heap,
//! back to the kernel when it is freed, so the next step faults them in again, page by page,
//! each page zeroed by the kernel: measured at SD 1.5 shapes on a 256x128 canvas, 0.6 M page
//! faults (2.4 GB) a step and a third of the step's time in the kernel. A training command keeps
//! what it freed: the peak resident memory is the same (the next step needs it all again), the
//! re-faulting goes. The server and inference commands keep glibc's defaults: their memory
//! should shrink between jobs.

/// glibc's `GLIBC_TUNABLES` for the same policy in another process (a peer in a benchmark, so
/// both sides run under one allocator policy).
pub const PEER_TUNABLES: &str = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=1099511627776";

/// Keep freed memory mapped for the rest of this process: no block gets its own mapping (so
/// none is unmapped on free), and the heap's top is never trimmed.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes malloc's tuning parameters; called before the training
    // allocations, it does not touch a live block.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        // -1: never trim (mallopt(3)); the largest positive int would still trim above 2 GB.
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
    }
}

/// Give what this process freed back to the kernel now (`malloc_trim`), for a benchmark that
/// starts its peer after its own side: with [`keep_freed_memory`] the peak stays resident
/// otherwise, and both sides' peaks together can exceed the machine (SD 1.5 shapes at a
/// 1024x512 canvas: 14.8 GB kept while PyTorch's side grew, and the kernel killed gpcr).
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free heap memory to the kernel; no live block moves.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    /// Minor page faults of this thread so far (`/proc/thread-self/stat`, field 10: other
    /// tests' threads do not count).
    fn minor_faults() -> u64 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("/proc/thread-self/stat");
        // The command name (field 2) may hold spaces: count the fields after its parenthesis.
        let rest = &stat[stat.rfind(')').expect("a stat line") + 2..];
        rest.split(' ').nth(7).and_then(|f| f.parse().ok()).expect("minflt")
    }

    #[test]
    fn a_freed_large_block_is_reused_without_being_faulted_in_again() {
        super::keep_freed_memory();
        // 40 MB: over glibc's largest mmap threshold (32 MB), so by default a mapping of its
        // own, unmapped on free and faulted in again page by page when reallocated.
        let n = 40 << 20;
        drop(std::hint::black_box(vec![1u8; n]));
        let before = minor_faults();
        let again = std::hint::black_box(vec![2u8; n]);
        let faults = minor_faults() - before;
        drop(again);
        let pages = (n / 4096) as u64;
        assert!(faults < pages / 10, "{faults} page faults reallocating a freed block of {pages} pages");
    }
}
