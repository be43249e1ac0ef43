//! Runtime choice of vector width for the network's hand-written loops.
//!
//! The crate is built for the baseline x86-64 target (SSE2), so LLVM vectorises the pooling,
//! im2col and weight-gradient loops 4 lanes wide. [`fast`] runs a closure inside a function
//! compiled with AVX2 and FMA enabled when the CPU has them, so the same loops, inlined there,
//! get 8-lane code; otherwise it runs the closure as it is. The arithmetic is the same either
//! way: Rust never contracts a multiply and an add into an FMA on its own, so enabling `fma`
//! changes which instructions move data, not any result.

use std::sync::OnceLock;

/// Whether this CPU has AVX2 and FMA, checked once.
fn has_avx2() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// Runs `f`, compiled for AVX2 + FMA where the CPU supports them. `f` should be a closure that
/// calls `#[inline(always)]` loops, so that they are compiled into the feature-enabled body.
#[inline(always)]
pub(crate) fn fast<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: `with_avx2` only needs the CPU to have AVX2 and FMA, checked just above.
        return unsafe { with_avx2(f) };
    }
    f()
}

/// The feature-enabled frame that [`fast`] inlines its closure into.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_paths_give_the_same_bits() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin()).collect();
        let dot = || xs.iter().zip(&xs[1..]).map(|(a, b)| a * b).sum::<f32>();
        assert_eq!(fast(dot).to_bits(), dot().to_bits());
    }
}
