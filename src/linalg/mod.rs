//! The LAPACK and BLAS routines that Clarabel's semidefinite cone calls, provided in Rust.
//!
//! Why: Clarabel's `sdp` feature (the PSD cone of the robust beam step, `solver::robust::sdr`
//! through `solver::conic`) calls LAPACK and BLAS through the `lapack`/`blas` crates, which only
//! *declare* the Fortran symbols (`dsyevr_`, `dpotrf_`, …). Linking the system libraries made the
//! README's first command fail on a machine with only the Rust toolchain (`-llapack` not found,
//! after minutes of compiling), and no crate provides these symbols in pure Rust. So this module
//! defines exactly the routines Clarabel 0.11 calls, under their Fortran names, on nalgebra's
//! decompositions (eigen, SVD) and plain loops (BLAS, Cholesky, LU). The `system-lapack` feature
//! compiles this module out and links the system libraries instead (build.rs).
//!
//! | family | routines (`d` f64, `s` f32) | file |
//! | --- | --- | --- |
//! | BLAS | `gemm`, `gemv`, `symv`, `syrk`, `syr2k` | [`blas`] |
//! | Cholesky | `potrf`, `potrs` | [`cholesky`] |
//! | LU | `gesv` | [`lu`] |
//! | symmetric eigen | `syevr` | [`eigen`] |
//! | SVD | `gesdd`, `gesvd` | [`svd`] |
//!
//! Nothing calls these from Rust: rustc's link step references every `#[no_mangle]` symbol of the
//! crates it links (its generated `symbols.o`), so they are in the binary whatever the linker and
//! the archive order. The `s` routines exist because Clarabel implements its BLAS traits for `f32`
//! non-generically: its object code references `ssyevr_` etc. whether or not anything uses `f32`.
//!
//! ABI (as `lapack-sys` 0.14 and `blas-sys` 0.7 declare it): every argument by pointer, `i32`
//! integers, a `char` argument as a pointer to one byte (case-insensitive, as Fortran's `LSAME`),
//! no hidden string-length arguments, column-major matrices with leading dimensions.
//!
//! Errors never unwind across the boundary: an illegal argument gives LAPACK's `info = -i` (where
//! the reference library would print and stop in `XERBLA`), a BLAS routine with an illegal argument
//! returns without touching its output, and a failed or panicking decomposition reports
//! `info > 0`. Workspace queries (`lwork = -1`) return the sizes these implementations need,
//! which are smaller than LAPACK's: the decompositions allocate their own nalgebra matrices.

use std::ffi::c_char;

use nalgebra::RealField;

pub mod blas;
pub mod cholesky;
pub mod eigen;
pub mod lu;
pub mod svd;

#[cfg(test)]
mod tests;

/// The two precisions the routines are generic over.
pub trait Real: RealField + Copy {
    /// Machine epsilon.
    const EPS: Self;
    fn of_usize(n: usize) -> Self;
    /// IEEE total order (`f64::total_cmp`), for sorting without a NaN panic.
    fn total(&self, other: &Self) -> std::cmp::Ordering;
}

impl Real for f64 {
    const EPS: Self = f64::EPSILON;
    fn of_usize(n: usize) -> Self {
        n as f64
    }
    fn total(&self, other: &Self) -> std::cmp::Ordering {
        self.total_cmp(other)
    }
}

impl Real for f32 {
    const EPS: Self = f32::EPSILON;
    fn of_usize(n: usize) -> Self {
        n as f32
    }
    fn total(&self, other: &Self) -> std::cmp::Ordering {
        self.total_cmp(other)
    }
}

/// Defines the `d` (f64) and `s` (f32) Fortran symbols of one routine, each forwarding to the
/// generic implementation `$imp::<T>`. Each symbol gets its own module, in which `T` names its
/// precision, so the argument list is written once.
macro_rules! export {
    ($(#[$doc:meta])* $imp:ident => $d:ident, $s:ident ($($arg:ident: $ty:ty),* $(,)?)) => {
        export!(@one $(#[$doc])* $imp => $d, f64 ($($arg: $ty),*));
        export!(@one $(#[$doc])* $imp => $s, f32 ($($arg: $ty),*));
    };
    (@one $(#[$doc:meta])* $imp:ident => $name:ident, $t:ident ($($arg:ident: $ty:ty),*)) => {
        pub mod $name {
            #[allow(unused_imports)]
            use std::ffi::c_char;
            #[allow(dead_code)]
            type T = $t;
            $(#[$doc])*
            ///
            /// # Safety
            ///
            /// The caller keeps LAPACK's contract: every pointer is valid for the extent its
            /// dimensions and leading dimensions give, and outputs do not alias inputs.
            #[no_mangle]
            pub unsafe extern "C" fn $name($($arg: $ty),*) {
                unsafe { super::$imp::<$t>($($arg),*) }
            }
        }
    };
}
pub(crate) use export;

/// Number of elements a column-major `rows × cols` matrix with leading dimension `ld` spans.
fn extent(rows: usize, cols: usize, ld: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (cols - 1) * ld + rows
    }
}

/// The `rows × cols` column-major matrix at `p` as a slice (element `(i, j)` at `i + j·ld`).
///
/// # Safety
///
/// `p` is valid for reads of `extent(rows, cols, ld)` elements (it may dangle when that is 0).
unsafe fn mat<'a, T>(p: *const T, rows: usize, cols: usize, ld: usize) -> &'a [T] {
    let len = extent(rows, cols, ld);
    if len == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(p, len) }
    }
}

/// Mutable counterpart of [`mat`].
///
/// # Safety
///
/// As [`mat`], for writes, and nothing else refers to those elements meanwhile.
unsafe fn mat_mut<'a, T>(p: *mut T, rows: usize, cols: usize, ld: usize) -> &'a mut [T] {
    let len = extent(rows, cols, ld);
    if len == 0 {
        &mut []
    } else {
        unsafe { std::slice::from_raw_parts_mut(p, len) }
    }
}

/// A BLAS vector of `n` elements with stride `inc` (≠ 0): element `i` is at `i·inc` for
/// `inc > 0` and at `(n−1−i)·|inc|` for `inc < 0`, as the reference BLAS indexes it.
struct Strided {
    n: usize,
    inc: isize,
}

impl Strided {
    fn len(&self) -> usize {
        if self.n == 0 {
            0
        } else {
            1 + (self.n - 1) * self.inc.unsigned_abs()
        }
    }

    fn at(&self, i: usize) -> usize {
        if self.inc > 0 {
            i * self.inc as usize
        } else {
            (self.n - 1 - i) * self.inc.unsigned_abs()
        }
    }
}

/// A Fortran `CHARACTER*1` argument, upper-cased (Fortran's `LSAME` ignores case).
///
/// # Safety
///
/// `p` points to one readable byte.
unsafe fn ch(p: *const c_char) -> u8 {
    (unsafe { *p } as u8).to_ascii_uppercase()
}

/// `uplo`: `Some(true)` for `'U'`, `Some(false)` for `'L'`.
fn upper(c: u8) -> Option<bool> {
    match c {
        b'U' => Some(true),
        b'L' => Some(false),
        _ => None,
    }
}

/// `trans`: `Some(false)` for `'N'`, `Some(true)` for `'T'` or `'C'` (the same for real data).
fn transposed(c: u8) -> Option<bool> {
    match c {
        b'N' => Some(false),
        b'T' | b'C' => Some(true),
        _ => None,
    }
}

/// Runs a decomposition, turning a panic inside it (nalgebra asserts) into `None`, so that
/// nothing unwinds into the Fortran-ABI caller.
fn guarded<R>(f: impl FnOnce() -> Option<R>) -> Option<R> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).ok().flatten()
}
