//! Which code the kernels run: the AVX-512 builds where the CPU has AVX-512F (the layer tails'
//! intrinsics also need AVX512-BF16), else the portable loops. `FOWM_KERNELS=portable` in the
//! environment (read once, at the first kernel) forces the portable loops on any CPU, so that one
//! machine can test both paths against each other and against libtorch.

use std::sync::OnceLock;

/// The environment variable that forces a path: `portable`, or `auto` (the default).
pub const PATH_ENV: &str = "FOWM_KERNELS";

/// The code a kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// Loops compiled for AVX-512F (and the tails' AVX512-BF16 intrinsics where the CPU has them).
    Avx512,
    /// Loops compiled for the baseline target.
    Portable,
}

/// The path this process runs: [`PATH_ENV`]'s choice, else the best the CPU has.
///
/// # Panics
///
/// If [`PATH_ENV`] holds anything but `portable`, `auto` or nothing (a typo would silently test
/// the wrong path); binaries call [`chosen_path`] first to report that as an error.
pub fn path() -> Path {
    static PATH: OnceLock<Path> = OnceLock::new();
    *PATH.get_or_init(|| chosen_path().unwrap_or_else(|e| panic!("{e}")))
}

/// The path [`PATH_ENV`] asks for (the best the CPU has without it), or the error naming a value
/// it does not know.
pub fn chosen_path() -> Result<Path, String> {
    match std::env::var(PATH_ENV).as_deref() {
        Ok("portable") => Ok(Path::Portable),
        Ok("auto") | Ok("") | Err(std::env::VarError::NotPresent) => Ok(best()),
        Ok(other) => Err(format!("{PATH_ENV}={other:?}: expected \"portable\" or \"auto\"")),
        Err(std::env::VarError::NotUnicode(_)) => Err(format!("{PATH_ENV} is not UTF-8")),
    }
}

/// The best path of this CPU.
fn best() -> Path {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        return Path::Avx512;
    }
    Path::Portable
}

/// Whether the layer tails' AVX-512 intrinsics run (the AVX-512 path on a CPU with AVX512-BF16).
#[cfg(target_arch = "x86_64")]
pub(crate) fn tail_intrinsics() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    path() == Path::Avx512
        && *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx512bf16"))
}

/// Defines `fn NAME(ARGS)` running the loop BODY on [`path()`]'s build: compiled for AVX-512F
/// (chosen at run time) or for the baseline target. The loops are written so that they vectorise.
/// `NAME::portable` is the baseline build, for tests that compare the two.
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident$(<$g:ident: $bound:path>)?($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub(crate) fn $name$(<$g: $bound>)?($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            if $crate::path::path() == $crate::path::Path::Avx512 {
                // SAFETY: the AVX-512 path is chosen only on a CPU with AVX-512F.
                return unsafe { $name::avx512($($arg),*) };
            }
            $name::portable($($arg),*)
        }

        #[allow(dead_code)]
        pub(crate) mod $name {
            #[allow(unused_imports)]
            use super::*;

            /// The baseline build of the loop.
            #[inline(always)]
            pub(crate) fn portable$(<$g: $bound>)?($($arg: $ty),*) $(-> $ret)? $body

            /// The AVX-512F build of the loop.
            ///
            /// # Safety
            /// The CPU has AVX-512F.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            pub(crate) unsafe fn avx512$(<$g: $bound>)?($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }
        }
    };
}
pub(crate) use kernel;
