//! The allocator of the model binaries (`navheads`, `navheads-bench`): mimalloc, told to keep the
//! pages it frees.
//!
//! A step allocates the same large buffers every time (hidden states, products, the KV cache). glibc
//! returns each buffer above its mmap threshold to the kernel when it is freed, and mimalloc by
//! default decommits freed memory after a short delay (its `purge_delay`); either way the next step
//! faults every page back in and the kernel zeroes it. Keeping the pages costs nothing a server
//! does not already hold at its peak and took the `small` step from about 1,380 to 1,215 ms
//! (`model/README.md`). Each binary declares `#[global_allocator] static A: Allocator = Allocator;`
//! and calls [`keep_freed_pages`] first thing in `main`.

use std::ffi::c_long;
use std::sync::Mutex;

/// The global allocator type for a model binary.
pub use mimalloc::MiMalloc as Allocator;

/// mimalloc v3's `mi_option_purge_delay` (its `include/mimalloc.h`), which the Rust bindings do not
/// name; the test below reads the option back by name.
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never hand freed memory back to the kernel (purge delay −1). During a load
/// ([`PurgeWhileLoading`]) the setting takes effect when the load ends.
pub fn keep_freed_pages() {
    const NEVER: c_long = -1;
    let mut loading = LOADING.lock().unwrap_or_else(|e| e.into_inner());
    if loading.0 > 0 {
        loading.1 = NEVER;
    } else {
        // SAFETY: setting an option is allowed at any time; mimalloc reads it when it next purges.
        unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, NEVER) };
    }
}

/// While it lives, freed memory goes back to the kernel at once (purge delay 0); dropped, the
/// delay it found is restored. Loading wraps itself in one: with `--dtype q8_0` each decoder block's
/// weights are widened to f32 before they are quantised (up to 470 MB a layer at NaVILA-8B's
/// shapes), and kept rather than purged those buffers added up to 18 GB before the 8B's 10 GB of
/// weights were loaded. Steps, which reuse the same buffers, keep their pages as before.
///
/// Loads in several threads at once nest: the first to start saves the delay, the last to end
/// restores it.
pub struct PurgeWhileLoading(());

static LOADING: Mutex<(usize, c_long)> = Mutex::new((0, 0));

impl PurgeWhileLoading {
    pub fn start() -> Self {
        let mut loading = LOADING.lock().unwrap_or_else(|e| e.into_inner());
        if loading.0 == 0 {
            // SAFETY: reading and setting an option is allowed at any time.
            loading.1 = unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY) };
            unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, 0) };
        }
        loading.0 += 1;
        Self(())
    }
}

impl Drop for PurgeWhileLoading {
    fn drop(&mut self) {
        let mut loading = LOADING.lock().unwrap_or_else(|e| e.into_inner());
        loading.0 -= 1;
        if loading.0 == 0 {
            // SAFETY: as above; collecting only frees what is already free.
            unsafe {
                libmimalloc_sys::mi_collect(true);
                libmimalloc_sys::mi_option_set(PURGE_DELAY, loading.1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::{CStr, c_char, c_void};

    unsafe extern "C" {
        /// Part of mimalloc's API (`mi_options_print_out`), not of the Rust bindings.
        fn mi_options_print_out(out: libmimalloc_sys::mi_output_fun, arg: *mut c_void);
    }

    unsafe extern "C" fn collect(msg: *const c_char, arg: *mut c_void) {
        // SAFETY: `arg` is the `String` passed below and `msg` a C string mimalloc owns.
        let (out, msg) = unsafe { (&mut *arg.cast::<String>(), CStr::from_ptr(msg)) };
        out.push_str(&msg.to_string_lossy());
    }

    #[test]
    fn the_option_set_is_the_purge_delay() {
        keep_freed_pages();
        // Loads in other tests change the option; holding the lock keeps them out meanwhile.
        let loading = LOADING.lock().unwrap();
        if loading.0 > 0 {
            assert_eq!(loading.1, -1, "kept for when the loads end");
            return;
        }
        let mut out = String::new();
        // SAFETY: `collect` matches mimalloc's output callback and `out` outlives the call.
        unsafe { mi_options_print_out(Some(collect), (&raw mut out).cast()) };
        assert!(out.contains("option 'purge_delay': -1"), "{out}");
    }

    #[test]
    fn loading_purges_and_then_keeps_pages_again() {
        keep_freed_pages();
        let delay = || unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY) };
        {
            let _loading = PurgeWhileLoading::start();
            assert_eq!(delay(), 0);
            {
                let _nested = PurgeWhileLoading::start();
            }
            keep_freed_pages();
            assert_eq!(
                delay(),
                0,
                "a nested load ending, or keeping pages asked for, leaves the load purging"
            );
        }
        // Other tests load models in parallel: once none is loading, the pages are kept.
        let loading = LOADING.lock().unwrap();
        if loading.0 == 0 {
            assert_eq!(delay(), -1);
        } else {
            assert_eq!(loading.1, -1);
        }
    }
}
