//! LU solve with partial pivoting: `?gesv`.

use super::{export, mat_mut, Real};

/// Solves `A·X = B` for the `n × n` `A` and the `n × nrhs` `B`: factors `A = P·L·U` in place
/// (unit lower `L` below the diagonal, `U` on and above it, `ipiv[i]` the 1-based row swapped
/// with row `i`, as LAPACK's `?getrf`), then overwrites `B` with `X`. The pivot is the first
/// entry of largest magnitude in its column (`i?amax`). `info = i > 0`: `U(i, i)` is exactly
/// zero; the factorization is completed but `B` is left unsolved, as LAPACK does.
#[allow(clippy::too_many_arguments)]
unsafe fn gesv<T: Real>(
    n: *const i32,
    nrhs: *const i32,
    a: *mut T,
    lda: *const i32,
    ipiv: *mut i32,
    b: *mut T,
    ldb: *const i32,
    info: *mut i32,
) {
    let (n, nrhs, lda, ldb) = (*n, *nrhs, *lda, *ldb);
    *info = if n < 0 {
        -1
    } else if nrhs < 0 {
        -2
    } else if lda < n.max(1) {
        -4
    } else if ldb < n.max(1) {
        -7
    } else {
        0
    };
    if *info != 0 {
        return;
    }
    let (n, nrhs, lda, ldb) = (n as usize, nrhs as usize, lda as usize, ldb as usize);
    if n == 0 {
        return;
    }
    let a = mat_mut(a, n, n, lda);
    let ipiv = mat_mut(ipiv, n, 1, n);
    for j in 0..n {
        let mut p = j;
        for i in j + 1..n {
            if a[i + j * lda].abs() > a[p + j * lda].abs() {
                p = i;
            }
        }
        ipiv[j] = p as i32 + 1;
        let pivot = a[p + j * lda];
        if pivot != T::zero() {
            if p != j {
                for c in 0..n {
                    a.swap(j + c * lda, p + c * lda);
                }
            }
            for i in j + 1..n {
                a[i + j * lda] /= pivot;
            }
        } else if *info == 0 {
            *info = j as i32 + 1;
        }
        for c in j + 1..n {
            let ajc = a[j + c * lda];
            if ajc != T::zero() {
                for i in j + 1..n {
                    let lij = a[i + j * lda];
                    a[i + c * lda] -= lij * ajc;
                }
            }
        }
    }
    if *info != 0 || nrhs == 0 {
        return;
    }
    let b = mat_mut(b, n, nrhs, ldb);
    for col in 0..nrhs {
        let x = &mut b[col * ldb..col * ldb + n];
        for (i, &p) in ipiv.iter().enumerate() {
            x.swap(i, p as usize - 1);
        }
        // L·y = P·b (unit diagonal)
        for i in 0..n {
            let mut s = x[i];
            for p in 0..i {
                s -= a[i + p * lda] * x[p];
            }
            x[i] = s;
        }
        // U·x = y
        for i in (0..n).rev() {
            let mut s = x[i];
            for p in i + 1..n {
                s -= a[i + p * lda] * x[p];
            }
            x[i] = s / a[i + i * lda];
        }
    }
}

export! {
    /// LAPACK `gesv`: solves `A·X = B` by LU factorization with partial pivoting.
    gesv => dgesv_, sgesv_(
        n: *const i32, nrhs: *const i32, a: *mut T, lda: *const i32, ipiv: *mut i32, b: *mut T,
        ldb: *const i32, info: *mut i32,
    )
}
