//! Symmetric eigendecomposition: `?syevr`.
//!
//! nalgebra's `SymmetricEigen` (Householder tridiagonalization, implicit QR with Wilkinson
//! shifts) does the work, with an iteration bound; nalgebra's loop can stall on some matrices
//! (its open issue #1025), and Clarabel panics on an eigen error, so a cyclic Jacobi method,
//! which converges for every finite symmetric matrix, takes over when it does.

use std::ffi::c_char;

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use super::{ch, export, guarded, mat, mat_mut, upper, Real};

/// Eigenvalues `w` (ascending) and, for `jobz = 'V'`, orthonormal eigenvectors (columns of the
/// `n × m` `Z`) of the symmetric `n × n` `A`, read from its `uplo` triangle: `A = Z·diag(w)·Zᵀ`
/// for `range = 'A'` (all, `m = n`); `range = 'I'` keeps the `il`-th to `iu`-th smallest
/// (1-based) and `range = 'V'` those in `(vl, vu]`. `abstol` is ignored (nalgebra's own relative
/// tolerance applies). `A` is not modified (LAPACK destroys it). `isuppz` gets each vector's
/// support as the whole range `1..=n`. Workspace: `lwork ≥ 1`, `liwork ≥ 1`; `-1` queries.
/// `info = 1`: the input is not finite or no method converged.
#[allow(clippy::too_many_arguments)]
unsafe fn syevr<T: Real>(
    jobz: *const c_char,
    range: *const c_char,
    uplo: *const c_char,
    n: *const i32,
    a: *mut T,
    lda: *const i32,
    vl: *const T,
    vu: *const T,
    il: *const i32,
    iu: *const i32,
    _abstol: *const T,
    m: *mut i32,
    w: *mut T,
    z: *mut T,
    ldz: *const i32,
    isuppz: *mut i32,
    work: *mut T,
    lwork: *const i32,
    iwork: *mut i32,
    liwork: *const i32,
    info: *mut i32,
) {
    let (jobz, range, up) = (ch(jobz), ch(range), upper(ch(uplo)));
    let (n, lda, ldz, lwork, liwork) = (*n, *lda, *ldz, *lwork, *liwork);
    let wantz = jobz == b'V';
    let lquery = lwork == -1 || liwork == -1;
    *info = if !(wantz || jobz == b'N') {
        -1
    } else if !matches!(range, b'A' | b'V' | b'I') {
        -2
    } else if up.is_none() {
        -3
    } else if n < 0 {
        -4
    } else if lda < n.max(1) {
        -6
    } else if range == b'V' && n > 0 && *vu <= *vl {
        -8
    } else if range == b'I' && (*il < 1 || *il > n.max(1)) {
        -9
    } else if range == b'I' && (*iu < n.min(*il) || *iu > n) {
        -10
    } else if ldz < 1 || (wantz && ldz < n) {
        -15
    } else if lwork < 1 && !lquery {
        -18
    } else if liwork < 1 && !lquery {
        -20
    } else {
        0
    };
    let (Some(up), 0) = (up, *info) else { return };
    *work = T::one();
    *iwork = 1;
    *m = 0;
    if lquery || n == 0 {
        return;
    }
    let (n, lda, ldz) = (n as usize, lda as usize, ldz as usize);
    let a = mat(a, n, n, lda);
    let sym = DMatrix::from_fn(n, n, |i, j| {
        let (i, j) = if (i <= j) == up { (i, j) } else { (j, i) };
        a[i + j * lda]
    });
    if sym.iter().any(|x| !x.is_finite()) {
        *info = 1;
        return;
    }
    let Some((values, vectors)) = decompose(sym) else {
        *info = 1;
        return;
    };
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&p, &q| values[p].total(&values[q]));
    let keep: Vec<usize> = match range {
        b'I' => order[*il as usize - 1..*iu as usize].to_vec(),
        b'V' => order.into_iter().filter(|&p| *vl < values[p] && values[p] <= *vu).collect(),
        _ => order,
    };
    let w = mat_mut(w, n, 1, n);
    for (c, &p) in keep.iter().enumerate() {
        w[c] = values[p];
    }
    if wantz && !keep.is_empty() {
        let z = mat_mut(z, n, keep.len(), ldz);
        let isuppz = mat_mut(isuppz, 2 * keep.len(), 1, 2 * keep.len());
        for (c, &p) in keep.iter().enumerate() {
            z[c * ldz..c * ldz + n].copy_from_slice(vectors.column(p).as_slice());
            isuppz[2 * c] = 1;
            isuppz[2 * c + 1] = n as i32;
        }
    }
    *m = keep.len() as i32;
}

export! {
    /// LAPACK `syevr`: eigenvalues and optionally eigenvectors of a symmetric matrix.
    syevr => dsyevr_, ssyevr_(
        jobz: *const c_char, range: *const c_char, uplo: *const c_char, n: *const i32, a: *mut T,
        lda: *const i32, vl: *const T, vu: *const T, il: *const i32, iu: *const i32,
        abstol: *const T, m: *mut i32, w: *mut T, z: *mut T, ldz: *const i32, isuppz: *mut i32,
        work: *mut T, lwork: *const i32, iwork: *mut i32, liwork: *const i32, info: *mut i32,
    )
}

/// Unordered eigenvalues and eigenvectors (columns) of the finite symmetric `a`: nalgebra's QR,
/// else Jacobi.
pub(super) fn decompose<T: Real>(a: DMatrix<T>) -> Option<(DVector<T>, DMatrix<T>)> {
    let n = a.nrows();
    // LAPACK's ?steqr allows 30 QR sweeps per eigenvalue; nalgebra counts sweeps in total.
    let qr = guarded(|| SymmetricEigen::try_new(a.clone(), T::EPS, 30 * n.max(2)));
    match qr {
        Some(e) => Some((e.eigenvalues, e.eigenvectors)),
        None => guarded(|| jacobi(a)),
    }
}

/// Cyclic Jacobi (Rutishauser's rotations): `a = V·diag(λ)·Vᵀ`, as unordered `(λ, V)`. Each sweep
/// zeroes every off-diagonal entry above `ε·‖a‖_F` in turn; the off-diagonal mass falls
/// quadratically, so a sweep with nothing left to rotate comes after a few, and `None` (100
/// sweeps) is not expected for finite input. The entries left are below `ε·‖a‖_F`: backward
/// stable, as the QR method is.
pub(super) fn jacobi<T: Real>(mut a: DMatrix<T>) -> Option<(DVector<T>, DMatrix<T>)> {
    let n = a.nrows();
    let mut v = DMatrix::<T>::identity(n, n);
    let (zero, one, two) = (T::zero(), T::one(), T::one() + T::one());
    let tol = T::EPS * a.norm();
    for _sweep in 0..100 {
        let mut rotated = false;
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[(p, q)];
                if apq.abs() <= tol {
                    continue;
                }
                rotated = true;
                // t = tan θ of the rotation that zeroes a[(p, q)]: the smaller root of
                // t² + 2τt − 1 = 0, τ = cot 2θ (Golub & Van Loan, sym.schur2).
                let tau = (a[(q, q)] - a[(p, p)]) / (two * apq);
                let root = (one + tau * tau).sqrt();
                let t = if tau >= zero { one / (tau + root) } else { -one / (root - tau) };
                let c = one / (one + t * t).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[(k, p)], a[(k, q)]);
                    a[(k, p)] = c * akp - s * akq;
                    a[(k, q)] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[(p, k)], a[(q, k)]);
                    a[(p, k)] = c * apk - s * aqk;
                    a[(q, k)] = s * apk + c * aqk;
                }
                a[(p, q)] = zero;
                a[(q, p)] = zero;
                for k in 0..n {
                    let (vkp, vkq) = (v[(k, p)], v[(k, q)]);
                    v[(k, p)] = c * vkp - s * vkq;
                    v[(k, q)] = s * vkp + c * vkq;
                }
            }
        }
        if !rotated {
            return Some((a.diagonal(), v));
        }
    }
    None
}
