//! BLAS level 2 and 3: `?gemm`, `?gemv`, `?symv`, `?syrk`, `?syr2k`.
//!
//! The loops follow the reference BLAS (column order, the same quick returns, `β = 0` overwrites
//! without reading, so a NaN in the output is not propagated), so results agree with it to
//! rounding. `op(X)` is `X` for `trans = 'N'` and `Xᵀ` for `'T'`/`'C'`. An illegal argument
//! returns with the output untouched (the reference library would stop in `XERBLA`).

use std::ffi::c_char;

use super::{ch, export, mat, mat_mut, transposed, upper, Real, Strided};

/// `C ← α·op(A)·op(B) + β·C`, with `C` `m × n`, `op(A)` `m × k`, `op(B)` `k × n`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm<T: Real>(
    transa: *const c_char,
    transb: *const c_char,
    m: *const i32,
    n: *const i32,
    k: *const i32,
    alpha: *const T,
    a: *const T,
    lda: *const i32,
    b: *const T,
    ldb: *const i32,
    beta: *const T,
    c: *mut T,
    ldc: *const i32,
) {
    let (Some(ta), Some(tb)) = (transposed(ch(transa)), transposed(ch(transb))) else { return };
    let (m, n, k, lda, ldb, ldc) = (*m, *n, *k, *lda, *ldb, *ldc);
    let (nrowa, nrowb) = (if ta { k } else { m }, if tb { n } else { k });
    if m < 0 || n < 0 || k < 0 || lda < nrowa.max(1) || ldb < nrowb.max(1) || ldc < m.max(1) {
        return;
    }
    let (m, n, k, lda, ldb, ldc) = (m as usize, n as usize, k as usize, lda as usize, ldb as usize, ldc as usize);
    let (alpha, beta) = (*alpha, *beta);
    let (zero, one) = (T::zero(), T::one());
    if m == 0 || n == 0 || ((alpha == zero || k == 0) && beta == one) {
        return;
    }
    let c = mat_mut(c, m, n, ldc);
    // k = 0 leaves β·C, as α = 0 does.
    if alpha == zero || k == 0 {
        for j in 0..n {
            scale(&mut c[j * ldc..j * ldc + m], beta);
        }
        return;
    }
    let a = mat(a, if ta { k } else { m }, if ta { m } else { k }, lda);
    let b = mat(b, if tb { n } else { k }, if tb { k } else { n }, ldb);
    let bl = |l: usize, j: usize| if tb { b[j + l * ldb] } else { b[l + j * ldb] };
    for j in 0..n {
        let cj = &mut c[j * ldc..j * ldc + m];
        if !ta {
            scale(cj, beta);
            for l in 0..k {
                let temp = alpha * bl(l, j);
                let al = &a[l * lda..l * lda + m];
                for (ci, &ail) in cj.iter_mut().zip(al) {
                    *ci += temp * ail;
                }
            }
        } else {
            for (i, ci) in cj.iter_mut().enumerate() {
                let ai = &a[i * lda..i * lda + k];
                let mut temp = zero;
                for (l, &ali) in ai.iter().enumerate() {
                    temp += ali * bl(l, j);
                }
                *ci = if beta == zero { alpha * temp } else { alpha * temp + beta * *ci };
            }
        }
    }
}

export! {
    /// BLAS `gemm`: `C ← α·op(A)·op(B) + β·C`.
    gemm => dgemm_, sgemm_(
        transa: *const c_char, transb: *const c_char, m: *const i32, n: *const i32, k: *const i32,
        alpha: *const T, a: *const T, lda: *const i32, b: *const T, ldb: *const i32,
        beta: *const T, c: *mut T, ldc: *const i32,
    )
}

/// `y ← α·op(A)·x + β·y`, with `A` `m × n`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemv<T: Real>(
    trans: *const c_char,
    m: *const i32,
    n: *const i32,
    alpha: *const T,
    a: *const T,
    lda: *const i32,
    x: *const T,
    incx: *const i32,
    beta: *const T,
    y: *mut T,
    incy: *const i32,
) {
    let Some(t) = transposed(ch(trans)) else { return };
    let (m, n, lda, incx, incy) = (*m, *n, *lda, *incx, *incy);
    if m < 0 || n < 0 || lda < m.max(1) || incx == 0 || incy == 0 {
        return;
    }
    let (m, n, lda) = (m as usize, n as usize, lda as usize);
    let (alpha, beta) = (*alpha, *beta);
    let (zero, one) = (T::zero(), T::one());
    if m == 0 || n == 0 || (alpha == zero && beta == one) {
        return;
    }
    let (lenx, leny) = if t { (m, n) } else { (n, m) };
    let sx = Strided { n: lenx, inc: incx as isize };
    let sy = Strided { n: leny, inc: incy as isize };
    let x = mat(x, sx.len(), 1, sx.len());
    let y = mat_mut(y, sy.len(), 1, sy.len());
    if beta != one {
        for i in 0..leny {
            let yi = &mut y[sy.at(i)];
            *yi = if beta == zero { zero } else { beta * *yi };
        }
    }
    if alpha == zero {
        return;
    }
    let a = mat(a, m, n, lda);
    for j in 0..n {
        let aj = &a[j * lda..j * lda + m];
        if !t {
            let temp = alpha * x[sx.at(j)];
            for (i, &aij) in aj.iter().enumerate() {
                y[sy.at(i)] += temp * aij;
            }
        } else {
            let mut temp = zero;
            for (i, &aij) in aj.iter().enumerate() {
                temp += aij * x[sx.at(i)];
            }
            y[sy.at(j)] += alpha * temp;
        }
    }
}

export! {
    /// BLAS `gemv`: `y ← α·op(A)·x + β·y`.
    gemv => dgemv_, sgemv_(
        trans: *const c_char, m: *const i32, n: *const i32, alpha: *const T, a: *const T,
        lda: *const i32, x: *const T, incx: *const i32, beta: *const T, y: *mut T, incy: *const i32,
    )
}

/// `y ← α·A·x + β·y`, with `A` symmetric `n × n` read from its `uplo` triangle only.
#[allow(clippy::too_many_arguments)]
unsafe fn symv<T: Real>(
    uplo: *const c_char,
    n: *const i32,
    alpha: *const T,
    a: *const T,
    lda: *const i32,
    x: *const T,
    incx: *const i32,
    beta: *const T,
    y: *mut T,
    incy: *const i32,
) {
    let Some(up) = upper(ch(uplo)) else { return };
    let (n, lda, incx, incy) = (*n, *lda, *incx, *incy);
    if n < 0 || lda < n.max(1) || incx == 0 || incy == 0 {
        return;
    }
    let (n, lda) = (n as usize, lda as usize);
    let (alpha, beta) = (*alpha, *beta);
    let (zero, one) = (T::zero(), T::one());
    if n == 0 || (alpha == zero && beta == one) {
        return;
    }
    let sx = Strided { n, inc: incx as isize };
    let sy = Strided { n, inc: incy as isize };
    let x = mat(x, sx.len(), 1, sx.len());
    let y = mat_mut(y, sy.len(), 1, sy.len());
    if beta != one {
        for i in 0..n {
            let yi = &mut y[sy.at(i)];
            *yi = if beta == zero { zero } else { beta * *yi };
        }
    }
    if alpha == zero {
        return;
    }
    let a = mat(a, n, n, lda);
    for j in 0..n {
        let temp1 = alpha * x[sx.at(j)];
        let mut temp2 = zero;
        let ajj = a[j + j * lda];
        if up {
            for i in 0..j {
                let aij = a[i + j * lda];
                y[sy.at(i)] += temp1 * aij;
                temp2 += aij * x[sx.at(i)];
            }
            y[sy.at(j)] += temp1 * ajj + alpha * temp2;
        } else {
            y[sy.at(j)] += temp1 * ajj;
            for i in j + 1..n {
                let aij = a[i + j * lda];
                y[sy.at(i)] += temp1 * aij;
                temp2 += aij * x[sx.at(i)];
            }
            y[sy.at(j)] += alpha * temp2;
        }
    }
}

export! {
    /// BLAS `symv`: `y ← α·A·x + β·y`, `A` symmetric, one triangle referenced.
    symv => dsymv_, ssymv_(
        uplo: *const c_char, n: *const i32, alpha: *const T, a: *const T, lda: *const i32,
        x: *const T, incx: *const i32, beta: *const T, y: *mut T, incy: *const i32,
    )
}

/// `C ← α·A·Aᵀ + β·C` (`trans = 'N'`, `A` `n × k`) or `C ← α·Aᵀ·A + β·C` (`'T'`/`'C'`, `A`
/// `k × n`), updating only the `uplo` triangle of the symmetric `n × n` `C`.
#[allow(clippy::too_many_arguments)]
unsafe fn syrk<T: Real>(
    uplo: *const c_char,
    trans: *const c_char,
    n: *const i32,
    k: *const i32,
    alpha: *const T,
    a: *const T,
    lda: *const i32,
    beta: *const T,
    c: *mut T,
    ldc: *const i32,
) {
    let (Some(up), Some(t)) = (upper(ch(uplo)), transposed(ch(trans))) else { return };
    let (n, k, lda, ldc) = (*n, *k, *lda, *ldc);
    let nrowa = if t { k } else { n };
    if n < 0 || k < 0 || lda < nrowa.max(1) || ldc < n.max(1) {
        return;
    }
    let (n, k, lda, ldc) = (n as usize, k as usize, lda as usize, ldc as usize);
    let (alpha, beta) = (*alpha, *beta);
    let (zero, one) = (T::zero(), T::one());
    if n == 0 || ((alpha == zero || k == 0) && beta == one) {
        return;
    }
    let c = mat_mut(c, n, n, ldc);
    // Rows of column j in the referenced triangle.
    let rows = |j: usize| if up { 0..j + 1 } else { j..n };
    if alpha == zero || k == 0 {
        for j in 0..n {
            scale(&mut c[j * ldc + rows(j).start..j * ldc + rows(j).end], beta);
        }
        return;
    }
    let a = mat(a, if t { k } else { n }, if t { n } else { k }, lda);
    for j in 0..n {
        let r = rows(j);
        if !t {
            scale(&mut c[j * ldc + r.start..j * ldc + r.end], beta);
            for l in 0..k {
                let ajl = a[j + l * lda];
                if ajl != zero {
                    let temp = alpha * ajl;
                    for i in r.clone() {
                        c[i + j * ldc] += temp * a[i + l * lda];
                    }
                }
            }
        } else {
            for i in r {
                let mut temp = zero;
                for l in 0..k {
                    temp += a[l + i * lda] * a[l + j * lda];
                }
                let cij = &mut c[i + j * ldc];
                *cij = if beta == zero { alpha * temp } else { alpha * temp + beta * *cij };
            }
        }
    }
}

export! {
    /// BLAS `syrk`: `C ← α·A·Aᵀ + β·C` or `C ← α·Aᵀ·A + β·C`, one triangle of `C` updated.
    syrk => dsyrk_, ssyrk_(
        uplo: *const c_char, trans: *const c_char, n: *const i32, k: *const i32, alpha: *const T,
        a: *const T, lda: *const i32, beta: *const T, c: *mut T, ldc: *const i32,
    )
}

/// `C ← α·A·Bᵀ + α·B·Aᵀ + β·C` (`trans = 'N'`, `A`, `B` `n × k`) or
/// `C ← α·Aᵀ·B + α·Bᵀ·A + β·C` (`'T'`/`'C'`, `A`, `B` `k × n`), updating only the `uplo`
/// triangle of the symmetric `n × n` `C`.
#[allow(clippy::too_many_arguments)]
unsafe fn syr2k<T: Real>(
    uplo: *const c_char,
    trans: *const c_char,
    n: *const i32,
    k: *const i32,
    alpha: *const T,
    a: *const T,
    lda: *const i32,
    b: *const T,
    ldb: *const i32,
    beta: *const T,
    c: *mut T,
    ldc: *const i32,
) {
    let (Some(up), Some(t)) = (upper(ch(uplo)), transposed(ch(trans))) else { return };
    let (n, k, lda, ldb, ldc) = (*n, *k, *lda, *ldb, *ldc);
    let nrowa = if t { k } else { n };
    if n < 0 || k < 0 || lda < nrowa.max(1) || ldb < nrowa.max(1) || ldc < n.max(1) {
        return;
    }
    let (n, k, lda, ldb, ldc) = (n as usize, k as usize, lda as usize, ldb as usize, ldc as usize);
    let (alpha, beta) = (*alpha, *beta);
    let (zero, one) = (T::zero(), T::one());
    if n == 0 || ((alpha == zero || k == 0) && beta == one) {
        return;
    }
    let c = mat_mut(c, n, n, ldc);
    let rows = |j: usize| if up { 0..j + 1 } else { j..n };
    if alpha == zero || k == 0 {
        for j in 0..n {
            scale(&mut c[j * ldc + rows(j).start..j * ldc + rows(j).end], beta);
        }
        return;
    }
    let (ar, ac) = if t { (k, n) } else { (n, k) };
    let a = mat(a, ar, ac, lda);
    let b = mat(b, ar, ac, ldb);
    for j in 0..n {
        let r = rows(j);
        if !t {
            scale(&mut c[j * ldc + r.start..j * ldc + r.end], beta);
            for l in 0..k {
                let (ajl, bjl) = (a[j + l * lda], b[j + l * ldb]);
                if ajl != zero || bjl != zero {
                    let (temp1, temp2) = (alpha * bjl, alpha * ajl);
                    for i in r.clone() {
                        c[i + j * ldc] += a[i + l * lda] * temp1 + b[i + l * ldb] * temp2;
                    }
                }
            }
        } else {
            for i in r {
                let (mut temp1, mut temp2) = (zero, zero);
                for l in 0..k {
                    temp1 += a[l + i * lda] * b[l + j * ldb];
                    temp2 += b[l + i * ldb] * a[l + j * lda];
                }
                let cij = &mut c[i + j * ldc];
                *cij = if beta == zero {
                    alpha * temp1 + alpha * temp2
                } else {
                    beta * *cij + alpha * temp1 + alpha * temp2
                };
            }
        }
    }
}

export! {
    /// BLAS `syr2k`: `C ← α·A·Bᵀ + α·B·Aᵀ + β·C` or `C ← α·Aᵀ·B + α·Bᵀ·A + β·C`, one triangle
    /// of `C` updated.
    syr2k => dsyr2k_, ssyr2k_(
        uplo: *const c_char, trans: *const c_char, n: *const i32, k: *const i32, alpha: *const T,
        a: *const T, lda: *const i32, b: *const T, ldb: *const i32, beta: *const T, c: *mut T,
        ldc: *const i32,
    )
}

/// `x ← β·x`, writing zeros for `β = 0` (the reference BLAS does not read `x` then).
fn scale<T: Real>(x: &mut [T], beta: T) {
    if beta == T::zero() {
        x.fill(T::zero());
    } else if beta != T::one() {
        for xi in x {
            *xi *= beta;
        }
    }
}
