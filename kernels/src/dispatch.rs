//! The macro that turns one generic kernel body into per-ISA entry points.

/// Defines `$vis fn $name(isa: Isa, args..)` that runs `$generic::<Token>(token, args..)`
/// compiled with each ISA's target features, or `$scalar(args..)` on the scalar path.
///
/// The generic body must be `#[inline(always)]` so that it is compiled inside the
/// feature-enabled wrapper.
macro_rules! simd_dispatch {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?
        = $generic:path, scalar $scalar:path;
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::cpu::Isa, $($arg: $ty),*) $(-> $ret)? {
            match isa.kind() {
                #[cfg(target_arch = "x86_64")]
                $crate::cpu::IsaKind::Avx512 => {
                    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
                    unsafe fn imp($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: reached only through an `Isa` proving AVX-512 support.
                        $generic(unsafe { $crate::simd::avx512::Avx512::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: `isa` proves the features `imp` is compiled for.
                    unsafe { imp($($arg),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::cpu::IsaKind::Avx2 => {
                    #[target_feature(enable = "avx2,fma,f16c")]
                    unsafe fn imp($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: reached only through an `Isa` proving AVX2 support.
                        $generic(unsafe { $crate::simd::avx2::Avx2::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: `isa` proves the features `imp` is compiled for.
                    unsafe { imp($($arg),*) }
                }
                #[cfg(target_arch = "aarch64")]
                $crate::cpu::IsaKind::Neon => {
                    #[target_feature(enable = "neon")]
                    unsafe fn imp($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: reached only through an `Isa` proving NEON support.
                        $generic(unsafe { $crate::simd::neon::Neon::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: `isa` proves the features `imp` is compiled for.
                    unsafe { imp($($arg),*) }
                }
                _ => $scalar($($arg),*),
            }
        }
    };
}

pub(crate) use simd_dispatch;
