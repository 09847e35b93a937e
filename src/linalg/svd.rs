//! Singular value decomposition: `?gesdd` and `?gesvd`, both on nalgebra's `SVD`
//! (Householder bidiagonalization, implicit-shift QR), for the thin factors only.

use std::ffi::c_char;

use nalgebra::{DMatrix, SVD};

use super::{ch, export, guarded, mat, mat_mut, Real};

/// Which factor is wanted: `'S'` the thin one, `'N'` none. LAPACK's `'A'` (full square factors)
/// and `'O'` (overwrite `A`) are not provided; they give `info = −(argument)`.
fn job(c: u8) -> Option<bool> {
    match c {
        b'S' => Some(true),
        b'N' => Some(false),
        _ => None,
    }
}

/// Thin SVD of the `m × n` `A`: `A = U·diag(s)·Vᵀ`, `k = min(m, n)`, `s` descending and
/// nonnegative, `U` `m × k` and `Vᵀ` `k × n` with orthonormal columns/rows, written when wanted.
/// `false` when the decomposition failed (non-finite input, no convergence).
#[allow(clippy::too_many_arguments)]
unsafe fn thin<T: Real>(
    want_u: bool,
    want_vt: bool,
    m: usize,
    n: usize,
    a: *const T,
    lda: usize,
    s: *mut T,
    u: *mut T,
    ldu: usize,
    vt: *mut T,
    ldvt: usize,
) -> bool {
    let k = m.min(n);
    if k == 0 {
        return true;
    }
    let a = mat(a, m, n, lda);
    let x = DMatrix::from_fn(m, n, |i, j| a[i + j * lda]);
    if x.iter().any(|x| !x.is_finite()) {
        return false;
    }
    // The iteration bound only guards against a stall; nalgebra counts QR sweeps in total.
    let eps = T::EPS * T::of_usize(5);
    let Some(svd) = guarded(|| SVD::try_new_unordered(x, want_u, want_vt, eps, 100 * k.max(2))) else {
        return false;
    };
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&p, &q| svd.singular_values[q].total(&svd.singular_values[p]));
    let s = mat_mut(s, k, 1, k);
    for (c, &p) in order.iter().enumerate() {
        s[c] = svd.singular_values[p];
    }
    if let (true, Some(uu)) = (want_u, &svd.u) {
        let u = mat_mut(u, m, k, ldu);
        for (c, &p) in order.iter().enumerate() {
            u[c * ldu..c * ldu + m].copy_from_slice(uu.column(p).as_slice());
        }
    }
    if let (true, Some(vv)) = (want_vt, &svd.v_t) {
        let vt = mat_mut(vt, k, n, ldvt);
        for (r, &p) in order.iter().enumerate() {
            for j in 0..n {
                vt[r + j * ldvt] = vv[(p, j)];
            }
        }
    }
    true
}

/// Divide-and-conquer SVD in LAPACK, here the same thin SVD as [`gesvd`]: `jobz = 'S'` (`U` and
/// `Vᵀ`) or `'N'` (values only). `A` is not modified (LAPACK destroys it). Workspace:
/// `lwork ≥ 1`, `-1` queries; `iwork` is unused. `info = 1`: non-finite input or no convergence.
#[allow(clippy::too_many_arguments)]
unsafe fn gesdd<T: Real>(
    jobz: *const c_char,
    m: *const i32,
    n: *const i32,
    a: *mut T,
    lda: *const i32,
    s: *mut T,
    u: *mut T,
    ldu: *const i32,
    vt: *mut T,
    ldvt: *const i32,
    work: *mut T,
    lwork: *const i32,
    _iwork: *mut i32,
    info: *mut i32,
) {
    let want = job(ch(jobz));
    let (m, n, lda, ldu, ldvt, lwork) = (*m, *n, *lda, *ldu, *ldvt, *lwork);
    let wanted = want == Some(true);
    *info = if want.is_none() {
        -1
    } else if m < 0 {
        -2
    } else if n < 0 {
        -3
    } else if lda < m.max(1) {
        -5
    } else if ldu < 1 || (wanted && ldu < m) {
        -8
    } else if ldvt < 1 || (wanted && ldvt < m.min(n)) {
        -10
    } else if lwork < 1 && lwork != -1 {
        -12
    } else {
        0
    };
    if *info != 0 {
        return;
    }
    *work = T::one();
    if lwork == -1 {
        return;
    }
    let (m, n) = (m as usize, n as usize);
    if !thin(wanted, wanted, m, n, a, lda as usize, s, u, ldu as usize, vt, ldvt as usize) {
        *info = 1;
    }
}

export! {
    /// LAPACK `gesdd`: singular value decomposition (thin, `jobz = 'S'` or `'N'`).
    gesdd => dgesdd_, sgesdd_(
        jobz: *const c_char, m: *const i32, n: *const i32, a: *mut T, lda: *const i32, s: *mut T,
        u: *mut T, ldu: *const i32, vt: *mut T, ldvt: *const i32, work: *mut T, lwork: *const i32,
        iwork: *mut i32, info: *mut i32,
    )
}

/// QR-iteration SVD: the thin `U` for `jobu = 'S'` (none for `'N'`) and the thin `Vᵀ` for
/// `jobvt = 'S'` (none for `'N'`). `A` is not modified (LAPACK destroys it). Workspace:
/// `lwork ≥ 1`, `-1` queries. `info = 1`: non-finite input or no convergence.
#[allow(clippy::too_many_arguments)]
unsafe fn gesvd<T: Real>(
    jobu: *const c_char,
    jobvt: *const c_char,
    m: *const i32,
    n: *const i32,
    a: *mut T,
    lda: *const i32,
    s: *mut T,
    u: *mut T,
    ldu: *const i32,
    vt: *mut T,
    ldvt: *const i32,
    work: *mut T,
    lwork: *const i32,
    info: *mut i32,
) {
    let (want_u, want_vt) = (job(ch(jobu)), job(ch(jobvt)));
    let (m, n, lda, ldu, ldvt, lwork) = (*m, *n, *lda, *ldu, *ldvt, *lwork);
    *info = if want_u.is_none() {
        -1
    } else if want_vt.is_none() {
        -2
    } else if m < 0 {
        -3
    } else if n < 0 {
        -4
    } else if lda < m.max(1) {
        -6
    } else if ldu < 1 || (want_u == Some(true) && ldu < m) {
        -9
    } else if ldvt < 1 || (want_vt == Some(true) && ldvt < m.min(n)) {
        -11
    } else if lwork < 1 && lwork != -1 {
        -13
    } else {
        0
    };
    let (Some(want_u), Some(want_vt), 0) = (want_u, want_vt, *info) else { return };
    *work = T::one();
    if lwork == -1 {
        return;
    }
    let (m, n) = (m as usize, n as usize);
    if !thin(want_u, want_vt, m, n, a, lda as usize, s, u, ldu as usize, vt, ldvt as usize) {
        *info = 1;
    }
}

export! {
    /// LAPACK `gesvd`: singular value decomposition (thin, `jobu`/`jobvt` = `'S'` or `'N'`).
    gesvd => dgesvd_, sgesvd_(
        jobu: *const c_char, jobvt: *const c_char, m: *const i32, n: *const i32, a: *mut T,
        lda: *const i32, s: *mut T, u: *mut T, ldu: *const i32, vt: *mut T, ldvt: *const i32,
        work: *mut T, lwork: *const i32, info: *mut i32,
    )
}
