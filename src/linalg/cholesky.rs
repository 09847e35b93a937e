//! Cholesky factorization and solve: `?potrf`, `?potrs`.
//!
//! Unblocked, in the order of LAPACK's `?potf2` (a dot product per entry), which for the small
//! cones here is as fast as a blocked code and needs no workspace.

use std::ffi::c_char;

use super::{ch, export, mat, mat_mut, upper, Real};

/// Factors the symmetric positive definite `n × n` `A` in place: `A = UᵀU` (`uplo = 'U'`, `U`
/// written to the upper triangle) or `A = LLᵀ` (`'L'`, lower triangle). The other triangle is
/// neither read nor written. `info = k > 0`: the leading minor of order `k` is not positive
/// definite (or is NaN); the factorization stopped there, as LAPACK's does.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
unsafe fn potrf<T: Real>(uplo: *const c_char, n: *const i32, a: *mut T, lda: *const i32, info: *mut i32) {
    let up = upper(ch(uplo));
    let (n, lda) = (*n, *lda);
    *info = if up.is_none() {
        -1
    } else if n < 0 {
        -2
    } else if lda < n.max(1) {
        -4
    } else {
        0
    };
    let (Some(up), 0) = (up, *info) else { return };
    let (n, lda) = (n as usize, lda as usize);
    let a = mat_mut(a, n, n, lda);
    // Element (i, j) of the factor's triangle, addressed as the upper factor U.
    let at = |i: usize, j: usize| if up { i + j * lda } else { j + i * lda };
    for j in 0..n {
        let mut ajj = a[at(j, j)];
        for p in 0..j {
            ajj -= a[at(p, j)] * a[at(p, j)];
        }
        // Also stops on NaN, as LAPACK's `ajj <= 0 .or. disnan(ajj)`.
        if !(ajj > T::zero()) {
            a[at(j, j)] = ajj;
            *info = j as i32 + 1;
            return;
        }
        let ajj = ajj.sqrt();
        a[at(j, j)] = ajj;
        for i in j + 1..n {
            let mut aji = a[at(j, i)];
            for p in 0..j {
                aji -= a[at(p, j)] * a[at(p, i)];
            }
            a[at(j, i)] = aji / ajj;
        }
    }
}

export! {
    /// LAPACK `potrf`: Cholesky factorization `A = UᵀU` or `A = LLᵀ`.
    potrf => dpotrf_, spotrf_(uplo: *const c_char, n: *const i32, a: *mut T, lda: *const i32, info: *mut i32)
}

/// Solves `A·X = B` in place of the `n × nrhs` `B`, with `A` factored by [`potrf`] (`UᵀU` or
/// `LLᵀ` per `uplo`): a forward then a backward triangular solve per column.
#[allow(clippy::too_many_arguments)]
unsafe fn potrs<T: Real>(
    uplo: *const c_char,
    n: *const i32,
    nrhs: *const i32,
    a: *const T,
    lda: *const i32,
    b: *mut T,
    ldb: *const i32,
    info: *mut i32,
) {
    let up = upper(ch(uplo));
    let (n, nrhs, lda, ldb) = (*n, *nrhs, *lda, *ldb);
    *info = if up.is_none() {
        -1
    } else if n < 0 {
        -2
    } else if nrhs < 0 {
        -3
    } else if lda < n.max(1) {
        -5
    } else if ldb < n.max(1) {
        -7
    } else {
        0
    };
    let (Some(up), 0) = (up, *info) else { return };
    let (n, nrhs, lda, ldb) = (n as usize, nrhs as usize, lda as usize, ldb as usize);
    if n == 0 || nrhs == 0 {
        return;
    }
    let a = mat(a, n, n, lda);
    let b = mat_mut(b, n, nrhs, ldb);
    // U(i, j) for i ≤ j: the stored triangle, or the transpose of the stored L.
    let u = |i: usize, j: usize| if up { a[i + j * lda] } else { a[j + i * lda] };
    for col in 0..nrhs {
        let x = &mut b[col * ldb..col * ldb + n];
        // Uᵀ·y = b
        for i in 0..n {
            let mut s = x[i];
            for p in 0..i {
                s -= u(p, i) * x[p];
            }
            x[i] = s / u(i, i);
        }
        // U·x = y
        for i in (0..n).rev() {
            let mut s = x[i];
            for p in i + 1..n {
                s -= u(i, p) * x[p];
            }
            x[i] = s / u(i, i);
        }
    }
}

export! {
    /// LAPACK `potrs`: solves `A·X = B` with the Cholesky factor from `potrf`.
    potrs => dpotrs_, spotrs_(
        uplo: *const c_char, n: *const i32, nrhs: *const i32, a: *const T, lda: *const i32,
        b: *mut T, ldb: *const i32, info: *mut i32,
    )
}
