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

/// The global allocator type for a model binary.
pub use mimalloc::MiMalloc as Allocator;

/// mimalloc v3's `mi_option_purge_delay` (its `include/mimalloc.h`), which the Rust bindings do not
/// name; the test below reads the option back by name.
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never hand freed memory back to the kernel (purge delay −1).
pub fn keep_freed_pages() {
    const NEVER: c_long = -1;
    // SAFETY: setting an option is allowed at any time; mimalloc reads it when it next purges.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, NEVER) };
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
        let mut out = String::new();
        // SAFETY: `collect` matches mimalloc's output callback and `out` outlives the call.
        unsafe { mi_options_print_out(Some(collect), (&raw mut out).cast()) };
        assert!(out.contains("option 'purge_delay': -1"), "{out}");
    }
}
