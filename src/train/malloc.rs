//! glibc malloc tuned for libtorch's CPU tensors.
//!
//! libtorch allocates each CPU tensor with plain `posix_memalign` and frees it when the last
//! reference goes. A training step's activations are tens of MB each, above glibc's largest
//! mmap threshold (32 MB), so by default every one is a fresh `mmap`, returned with `munmap`
//! when freed, and the kernel zeroes every page again on the next step: a perf profile of a
//! mean-teacher step at 16 x 240x424 spent 23% of its samples in the kernel's `clear_page`
//! alone (docs/benchmarks.md). Serving large blocks from the heap and never trimming it keeps
//! freed pages mapped for the next step, as PyTorch's own CPU guidance gets from jemalloc or
//! tcmalloc, at the price of holding the peak heap until the process exits.

/// The environment variable that leaves glibc's defaults alone (`WRIZZ_MALLOC=default`), for
/// side-by-side measurements and in case the held memory matters more than the speed.
pub const ENV: &str = "WRIZZ_MALLOC";

static KEPT: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether `keep_freed_memory` took effect in this process (benchmarks report it).
pub fn is_kept() -> bool {
    KEPT.load(std::sync::atomic::Ordering::Relaxed)
}

/// Makes glibc keep freed memory for reuse (see the module comment), unless `WRIZZ_MALLOC` is
/// `default`. Returns whether it did. Call it before the first tensor is made.
pub fn keep_freed_memory() -> bool {
    if std::env::var(ENV).is_ok_and(|v| v == "default") {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters; both are documented in
        // mallopt(3): M_MMAP_MAX 0 disables mmap for large requests, M_TRIM_THRESHOLD -1
        // disables trimming.
        let kept = unsafe {
            libc::mallopt(libc::M_MMAP_MAX, 0) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, -1) == 1
        };
        KEPT.store(kept, std::sync::atomic::Ordering::Relaxed);
        kept
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Minor page faults of the whole process so far (every thread), 0 where unknown.
pub fn page_faults() -> i64 {
    minor_faults(libc::RUSAGE_SELF)
}

fn minor_faults(who: libc::c_int) -> i64 {
    // SAFETY: getrusage fills the struct it is given.
    unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        if libc::getrusage(who, &mut usage) == 0 {
            usage.ru_minflt
        } else {
            0
        }
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// Minor page faults of the calling thread so far.
    fn thread_page_faults() -> i64 {
        minor_faults(libc::RUSAGE_THREAD)
    }

    /// Set in the child process that measures (see below).
    const CHILD: &str = "WRIZZ_MALLOC_TEST_CHILD";

    #[test]
    fn a_freed_large_block_comes_back_without_fresh_pages() {
        // 40 MB: past glibc's largest mmap threshold (32 MB), so with its defaults every such
        // block is a new mapping whose 10,240 pages fault in (zeroed) again. Under 64 MB too:
        // test threads allocate from per-thread arenas, whose heaps are at most 64 MB, and
        // glibc maps a larger block even with mmap disabled (the trainer's steps run on the
        // main thread, whose heap has no such limit). An arena that other tests have filled
        // has no 40 MB left in its first heap, and glibc then maps (and unmaps) an extra heap,
        // so the measurement runs in a child process of this test alone.
        if std::env::var_os(CHILD).is_none() {
            let name = concat!(
                module_path!(),
                "::a_freed_large_block_comes_back_without_fresh_pages"
            );
            let name = name.split_once("::").map_or(name, |(_, rest)| rest);
            let out = std::process::Command::new(std::env::current_exe().unwrap())
                .args([name, "--exact", "--test-threads=1", "--nocapture"])
                .env(CHILD, "1")
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&out.stdout).to_string()
                + &String::from_utf8_lossy(&out.stderr);
            assert!(out.status.success(), "the measuring child failed:\n{text}");
            assert!(text.contains("1 passed"), "the child ran no test:\n{text}");
            return;
        }
        const BYTES: usize = 40 << 20;
        let pages = (BYTES / 4096) as i64;
        // (control, run once by hand: without this call the assert below fails.)
        assert!(keep_freed_memory(), "mallopt refused the settings");
        assert!(is_kept());
        drop(std::hint::black_box(vec![1u8; BYTES]));
        let before = thread_page_faults();
        drop(std::hint::black_box(vec![1u8; BYTES]));
        let faults = thread_page_faults() - before;
        assert!(
            faults < pages / 10,
            "{faults} page faults re-filling {pages} pages: freed memory was returned"
        );
    }
}
