//! Vectorised math, in one place: the planner's f32 loops ([`single`]: exp, ELU, tanh, the
//! correction's kernel sums) and the GP's f64 loops ([`double`]: exp, squared distances, kernel
//! profiles), one dispatch mechanism for both ([`multiversion!`]), and the thread-state
//! helpers their callers need around faer's products.
//!
//! Hand-written because no crate offers a branch-free exp that LLVM vectorises: libm's scalar
//! calls make an ELU over 537×256 activations cost as much as the 256×256 product before it.
//! The loops are plain Rust that LLVM turns into AVX-512 or AVX2/FMA code inside
//! `#[target_feature]` functions chosen at run time, so the binary still runs on any x86-64
//! (and on other targets through the portable path).

pub mod double;
pub mod single;

pub use single::{
    add_bias_and_sum, add_squared_deviations, bias_elu, bias_identity, bias_tanh, elu_grad, kernel_sum, layer_norm_grad, normalise_affine_tanh, tanh_grad,
    tanh_scale_and_sum_with, CentredPoints, KernelPoints, Profile,
};

/// Defines `fn name(args)` (no return value) whose body is compiled per instruction set
/// (AVX-512, AVX2+FMA, portable), one of them chosen at run time: the one dispatch mechanism
/// of every vectorised loop in the crate.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v4($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v3($($arg: $ty),*) { body($($arg),*) }
                if $crate::simd::has_avx512() {
                    // SAFETY: the CPU supports the features `v4` was compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if $crate::simd::has_avx2_fma() {
                    // SAFETY: the CPU supports the features `v3` was compiled for.
                    return unsafe { v3($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// CPU feature checks, cached.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx512f") && has_avx2_fma())
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2_fma() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

/// Clears the upper halves of the vector registers after an AVX-512 matrix product.
///
/// faer's AVX-512 kernels leave the upper state dirty; on this machine, legacy-SSE code that
/// runs next on the same thread (libm, formatting, our portable fallbacks) was measured ~50×
/// slower until `vzeroupper` ran.
#[inline(always)]
pub fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: AVX is present (implied by AVX2).
            unsafe { std::arch::x86_64::_mm256_zeroupper() };
        }
    }
}

/// Sets flush-to-zero and denormals-are-zero for the calling thread's SSE/AVX unit.
///
/// Subnormals appear in kernel values far from the data (the Python reference lost ~20% to
/// them); the planner's worker threads run with them flushed.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    {
        // MXCSR bit 15 = FTZ, bit 6 = DAZ. `_mm_setcsr` is deprecated in favour of inline asm.
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr only read and write the thread's MXCSR register.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
        }
    }
}
