//! Runtime choice of vector width for the hand-written hot loops: the rasteriser's here, and
//! the Q-network's in `kerb-agent` (which is why the crate re-exports `fast` as `simd_fast`).
//!
//! The crate is built for the baseline x86-64 target (SSE2), so LLVM vectorises those loops
//! 4 lanes wide (2 for f64). [`fast`] runs a closure inside a function compiled with AVX-512
//! (16 lanes, 32 registers) or else AVX2 and FMA (8 lanes) when the CPU has them, so the same
//! loops, inlined there, get wide code; otherwise it runs the closure as it is. The arithmetic
//! is the same either way: Rust never contracts a multiply and an add into an FMA on its own,
//! so enabling `fma` changes which instructions move data, not any result.

use std::sync::OnceLock;

/// The widest vector extension this CPU offers, checked once. `KERB_NO_AVX512` set in the
/// environment caps it at AVX2 (to measure or test that path on an AVX-512 machine).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Width {
    Avx512,
    Avx2,
    Baseline,
}

/// Whether this CPU has AVX-512F (for kernels written with its intrinsics).
pub fn has_avx512() -> bool {
    width() == Width::Avx512
}

/// Whether this CPU has AVX2 and FMA (for kernels written with their intrinsics).
pub(crate) fn has_avx2() -> bool {
    width() != Width::Baseline
}

fn width() -> Width {
    static WIDTH: OnceLock<Width> = OnceLock::new();
    *WIDTH.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
            if avx2
                && is_x86_feature_detected!("avx512f")
                && std::env::var_os("KERB_NO_AVX512").is_none()
            {
                return Width::Avx512;
            }
            if avx2 {
                return Width::Avx2;
            }
        }
        Width::Baseline
    })
}

/// Runs `f`, compiled for AVX-512 or AVX2 + FMA where the CPU supports them. `f` should be a
/// closure that calls `#[inline(always)]` loops, so that they are compiled into the
/// feature-enabled body.
#[inline(always)]
pub fn fast<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    match width() {
        // SAFETY: each function only needs the CPU features `width` found.
        Width::Avx512 => return unsafe { with_avx512(f) },
        Width::Avx2 => return unsafe { with_avx2(f) },
        Width::Baseline => {}
    }
    f()
}

/// The AVX-512 frame that [`fast`] inlines its closure into.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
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
        // SAFETY: each call only runs where `width` found its features.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            if width() != Width::Baseline {
                assert_eq!(with_avx2(dot).to_bits(), dot().to_bits());
            }
            if width() == Width::Avx512 {
                assert_eq!(with_avx512(dot).to_bits(), dot().to_bits());
            }
        }
    }
}
