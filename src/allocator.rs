//! The allocator of ccl's programs: mimalloc, told to keep the memory it frees.
//!
//! A training step frees and reallocates activation buffers of tens of megabytes every batch.
//! Handed back to the kernel, every batch's first touch of them would fault and be zeroed
//! again; kept, they cost the process its peak footprint, which a training process reaches
//! every batch anyway.

pub use mimalloc::MiMalloc;

/// mimalloc's `purge_delay` option: its index in `mi_option_t` of mimalloc 3, the version
/// libmimalloc-sys 0.1.49 builds (the crate names no constant for it).
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Tells mimalloc never to hand freed pages back to the kernel. Call it first thing in `main`
/// of a program whose global allocator is [`MiMalloc`]; elsewhere it does nothing.
pub fn keep_freed_memory() {
    // SAFETY: sets one of mimalloc's process-wide options, which it reads atomically.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) };
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_purge_delay_is_turned_off() {
        super::keep_freed_memory();
        // SAFETY: reads one of mimalloc's options.
        assert_eq!(
            unsafe { libmimalloc_sys::mi_option_get(super::PURGE_DELAY) },
            -1
        );
    }
}
