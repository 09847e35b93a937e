//! Each routine against the identity it must satisfy, checked with nalgebra (reconstructions,
//! orthogonality, solves, products), on seeded random matrices whose leading dimension exceeds
//! their row count. The padding rows and the unreferenced triangles hold NaN: reading them would
//! poison the result, and they must come back unchanged. tests/it/lapack_diff.rs compares the same
//! routines with the system LAPACK.

use std::ffi::c_char;

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::blas::{dgemm_::dgemm_, dgemv_::dgemv_, dsymv_::dsymv_, dsyr2k_::dsyr2k_, dsyrk_::dsyrk_, sgemm_::sgemm_};
use super::cholesky::{dpotrf_::dpotrf_, dpotrs_::dpotrs_, spotrf_::spotrf_};
use super::eigen::{dsyevr_::dsyevr_, jacobi, ssyevr_::ssyevr_};
use super::lu::dgesv_::dgesv_;
use super::svd::{dgesdd_::dgesdd_, dgesvd_::dgesvd_, sgesdd_::sgesdd_};

fn c(b: u8) -> c_char {
    b as c_char
}

/// A column-major `rows × cols` matrix with leading dimension `ld`; padding rows are NaN.
#[derive(Clone)]
struct M {
    rows: usize,
    cols: usize,
    ld: usize,
    data: Vec<f64>,
}

impl M {
    fn from_fn(rows: usize, cols: usize, ld: usize, f: impl Fn(usize, usize) -> f64) -> M {
        let mut data = vec![f64::NAN; ld * cols.max(1)];
        for j in 0..cols {
            for i in 0..rows {
                data[i + j * ld] = f(i, j);
            }
        }
        M { rows, cols, ld, data }
    }

    fn random(rng: &mut ChaCha8Rng, rows: usize, cols: usize, ld: usize) -> M {
        let v: Vec<f64> = (0..rows * cols).map(|_| rng.random_range(-1.0..1.0)).collect();
        M::from_fn(rows, cols, ld, |i, j| v[i + j * rows])
    }

    fn na(&self) -> DMatrix<f64> {
        DMatrix::from_fn(self.rows, self.cols, |i, j| self.data[i + j * self.ld])
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.data[i + j * self.ld]
    }

    /// The padding rows are still NaN.
    fn padding_intact(&self) -> bool {
        (0..self.cols).all(|j| (self.rows..self.ld).all(|i| self.data[i + j * self.ld].is_nan()))
    }

    fn ld32(&self) -> i32 {
        self.ld as i32
    }
}

fn close(x: &DMatrix<f64>, y: &DMatrix<f64>, tol: f64) -> bool {
    let scale = y.amax().max(1.0);
    x.shape() == y.shape() && (x - y).amax() <= tol * scale
}

/// A random symmetric matrix, full (both triangles set).
fn sym(rng: &mut ChaCha8Rng, n: usize) -> DMatrix<f64> {
    let a = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    (&a + a.transpose()) * 0.5
}

/// Whether `(i, j)` is in the upper (`up`) or lower triangle, diagonal included.
fn in_tri(i: usize, j: usize, up: bool) -> bool {
    i == j || (i < j) == up
}

/// `s` stored with leading dimension `ld`, only its `uplo` triangle kept, the other one NaN.
fn triangle(s: &DMatrix<f64>, ld: usize, up: bool) -> M {
    M::from_fn(s.nrows(), s.ncols(), ld, |i, j| if in_tri(i, j, up) { s[(i, j)] } else { f64::NAN })
}

#[test]
fn gemm_is_the_product_for_every_transpose_and_scaling() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (m, n, k) in [(1, 1, 1), (3, 5, 4), (7, 2, 9), (0, 3, 2), (4, 4, 0), (16, 9, 12)] {
        for (ta, tb) in [(b'N', b'N'), (b'T', b'N'), (b'N', b'T'), (b'C', b'T')] {
            for (alpha, beta) in [(1.0, 0.0), (1.5, 1.0), (-0.5, 2.0), (0.0, 0.5), (0.0, 1.0)] {
                let a = if ta == b'N' { M::random(&mut rng, m, k, m + 2) } else { M::random(&mut rng, k, m, k + 1) };
                let b = if tb == b'N' { M::random(&mut rng, k, n, k + 3) } else { M::random(&mut rng, n, k, n + 1) };
                let c0 = if beta == 0.0 { M::from_fn(m, n, m + 2, |_, _| f64::NAN) } else { M::random(&mut rng, m, n, m + 2) };
                let opa = if ta == b'N' { a.na() } else { a.na().transpose() };
                let opb = if tb == b'N' { b.na() } else { b.na().transpose() };
                let want = if beta == 0.0 { &opa * &opb * alpha } else { &opa * &opb * alpha + c0.na() * beta };
                let mut cc = c0.clone();
                let (mi, ni, ki) = (m as i32, n as i32, k as i32);
                unsafe {
                    dgemm_(&c(ta), &c(tb), &mi, &ni, &ki, &alpha, a.data.as_ptr(), &a.ld32(), b.data.as_ptr(), &b.ld32(), &beta, cc.data.as_mut_ptr(), &cc.ld32());
                }
                assert!(close(&cc.na(), &want, 1e-14), "gemm {m}x{n}x{k} {ta} {tb} α={alpha} β={beta}");
                assert!(cc.padding_intact());
            }
        }
    }
}

#[test]
fn gemv_is_the_product_with_strides() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (m, n) in [(1, 1), (5, 3), (3, 7), (12, 12)] {
        for t in [b'N', b'T'] {
            for (incx, incy) in [(1i32, 1i32), (2, 3), (-1, 1), (-2, -3)] {
                for (alpha, beta) in [(1.0, 0.0), (0.7, -1.0), (0.0, 2.0)] {
                    let a = M::random(&mut rng, m, n, m + 1);
                    let (lx, ly) = if t == b'N' { (n, m) } else { (m, n) };
                    let x: Vec<f64> = (0..lx).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let y0: Vec<f64> = (0..ly).map(|_| if beta == 0.0 { f64::NAN } else { rng.random_range(-1.0..1.0) }).collect();
                    let pack = |v: &[f64], inc: i32| {
                        let s = inc.unsigned_abs() as usize;
                        let mut out = vec![f64::NAN; 1 + (v.len() - 1) * s];
                        for (i, &vi) in v.iter().enumerate() {
                            out[if inc > 0 { i * s } else { (v.len() - 1 - i) * s }] = vi;
                        }
                        out
                    };
                    let (px, mut py) = (pack(&x, incx), pack(&y0, incy));
                    let opa = if t == b'N' { a.na() } else { a.na().transpose() };
                    let xv = DMatrix::from_column_slice(lx, 1, &x);
                    let yv = DMatrix::from_column_slice(ly, 1, &y0);
                    let want = if beta == 0.0 { &opa * &xv * alpha } else { &opa * &xv * alpha + yv * beta };
                    let (mi, ni) = (m as i32, n as i32);
                    unsafe {
                        dgemv_(&c(t), &mi, &ni, &alpha, a.data.as_ptr(), &a.ld32(), px.as_ptr(), &incx, &beta, py.as_mut_ptr(), &incy);
                    }
                    let s = incy.unsigned_abs() as usize;
                    let got = DMatrix::from_fn(ly, 1, |i, _| py[if incy > 0 { i * s } else { (ly - 1 - i) * s }]);
                    assert!(close(&got, &want, 1e-14), "gemv {m}x{n} {t} incx={incx} incy={incy}");
                    let strided = (0..py.len()).filter(|i| i % s != 0);
                    assert!(strided.clone().all(|i| py[i].is_nan()), "gemv wrote between strides");
                }
            }
        }
    }
}

#[test]
fn symv_reads_one_triangle() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for n in [1, 2, 5, 13] {
        for up in [true, false] {
            for (incx, incy) in [(1i32, 1i32), (2, -1)] {
                let s = sym(&mut rng, n);
                let a = triangle(&s, n + 2, up);
                let x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                let y0: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                let (alpha, beta) = (1.3, -0.4);
                let at = |inc: i32, i: usize| if inc > 0 { i * inc as usize } else { (n - 1 - i) * inc.unsigned_abs() as usize };
                let mut px = vec![0.0; 1 + (n - 1) * incx.unsigned_abs() as usize];
                let mut py = vec![0.0; 1 + (n - 1) * incy.unsigned_abs() as usize];
                for i in 0..n {
                    px[at(incx, i)] = x[i];
                    py[at(incy, i)] = y0[i];
                }
                let want = &s * DMatrix::from_column_slice(n, 1, &x) * alpha + DMatrix::from_column_slice(n, 1, &y0) * beta;
                let ni = n as i32;
                let uplo = c(if up { b'U' } else { b'L' });
                unsafe {
                    dsymv_(&uplo, &ni, &alpha, a.data.as_ptr(), &a.ld32(), px.as_ptr(), &incx, &beta, py.as_mut_ptr(), &incy);
                }
                let got = DMatrix::from_fn(n, 1, |i, _| py[at(incy, i)]);
                assert!(close(&got, &want, 1e-14), "symv n={n} up={up}");
            }
        }
    }
}

#[test]
fn syrk_and_syr2k_update_one_triangle() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for (n, k) in [(1, 1), (4, 3), (3, 6), (11, 7), (5, 0)] {
        for up in [true, false] {
            for t in [b'N', b'T'] {
                for (alpha, beta) in [(1.0, 0.0), (0.5, 1.0), (-2.0, 0.25), (0.0, 3.0)] {
                    let (r, cl) = if t == b'N' { (n, k) } else { (k, n) };
                    let a = M::random(&mut rng, r, cl, r + 2);
                    let b = M::random(&mut rng, r, cl, r + 1);
                    let c0 = sym(&mut rng, n);
                    let (opa, opb) = if t == b'N' { (a.na(), b.na()) } else { (a.na().transpose(), b.na().transpose()) };
                    let base = if beta == 0.0 { DMatrix::zeros(n, n) } else { &c0 * beta };
                    let want1 = &opa * opa.transpose() * alpha + &base;
                    let want2 = (&opa * opb.transpose() + &opb * opa.transpose()) * alpha + &base;
                    let uplo = c(if up { b'U' } else { b'L' });
                    let (ni, ki) = (n as i32, k as i32);
                    // With β = 0 the old triangle must not be read: NaN there.
                    let start = if beta == 0.0 { DMatrix::from_element(n, n, f64::NAN) } else { c0.clone() };
                    let mut c1 = triangle(&start, n + 3, up);
                    let mut c2 = c1.clone();
                    unsafe {
                        dsyrk_(&uplo, &c(t), &ni, &ki, &alpha, a.data.as_ptr(), &a.ld32(), &beta, c1.data.as_mut_ptr(), &c1.ld32());
                        dsyr2k_(&uplo, &c(t), &ni, &ki, &alpha, a.data.as_ptr(), &a.ld32(), b.data.as_ptr(), &b.ld32(), &beta, c2.data.as_mut_ptr(), &c2.ld32());
                    }
                    for (got, want, name) in [(&c1, &want1, "syrk"), (&c2, &want2, "syr2k")] {
                        for j in 0..n {
                            for i in 0..n {
                                if in_tri(i, j, up) {
                                    let tol = 1e-14 * want.amax().max(1.0);
                                    assert!((got.at(i, j) - want[(i, j)]).abs() <= tol, "{name} n={n} k={k} up={up} {t} α={alpha} β={beta}");
                                } else {
                                    assert!(got.at(i, j).is_nan(), "{name} wrote the other triangle");
                                }
                            }
                        }
                        assert!(got.padding_intact());
                    }
                }
            }
        }
    }
}

/// A random symmetric positive definite matrix.
fn spd(rng: &mut ChaCha8Rng, n: usize) -> DMatrix<f64> {
    let b = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    &b * b.transpose() + DMatrix::identity(n, n) * n as f64
}

#[test]
fn potrf_factors_and_potrs_solves() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for n in [1, 2, 3, 4, 10, 33] {
        for up in [true, false] {
            let s = spd(&mut rng, n);
            let mut a = triangle(&s, n + 2, up);
            let uplo = c(if up { b'U' } else { b'L' });
            let (ni, mut info) = (n as i32, 99);
            unsafe { dpotrf_(&uplo, &ni, a.data.as_mut_ptr(), &a.ld32(), &mut info) };
            assert_eq!(info, 0);
            // The factor's triangle, zero elsewhere; the other triangle stayed NaN.
            let f = DMatrix::from_fn(n, n, |i, j| if in_tri(i, j, up) { a.at(i, j) } else { 0.0 });
            assert!((0..n).all(|j| (0..n).all(|i| in_tri(i, j, up) || a.at(i, j).is_nan())));
            let rebuilt = if up { f.transpose() * &f } else { &f * f.transpose() };
            assert!(close(&rebuilt, &s, 1e-13), "potrf n={n} up={up}");
            let x = M::random(&mut rng, n, 3, n);
            let mut b = M::from_fn(n, 3, n + 1, |i, j| (&s * x.na())[(i, j)]);
            let nrhs = 3;
            unsafe { dpotrs_(&uplo, &ni, &nrhs, a.data.as_ptr(), &a.ld32(), b.data.as_mut_ptr(), &b.ld32(), &mut info) };
            assert_eq!(info, 0);
            assert!(close(&b.na(), &x.na(), 1e-12), "potrs n={n} up={up}");
            assert!(b.padding_intact());
        }
    }
}

#[test]
fn potrf_reports_the_first_minor_that_is_not_positive_definite() {
    for (diag, want) in [(vec![1.0, 2.0, -1.0, 3.0], 3), (vec![0.0, 1.0], 1), (vec![1.0, f64::NAN], 2)] {
        let n = diag.len();
        let mut a = M::from_fn(n, n, n, |i, j| if i == j { diag[i] } else { 0.0 });
        let (ni, mut info) = (n as i32, 0);
        unsafe { dpotrf_(&c(b'L'), &ni, a.data.as_mut_ptr(), &a.ld32(), &mut info) };
        assert_eq!(info, want);
    }
    let mut a = [4.0];
    let mut info = 0;
    unsafe { dpotrf_(&c(b'X'), &1, a.as_mut_ptr(), &1, &mut info) };
    assert_eq!(info, -1);
    unsafe { dpotrf_(&c(b'u'), &2, a.as_mut_ptr(), &1, &mut info) };
    assert_eq!(info, -4);
}

#[test]
fn gesv_solves_with_pivoting() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for n in [1, 2, 3, 6, 20] {
        for nrhs in [1, 4] {
            let a0 = M::random(&mut rng, n, n, n + 2);
            let x = M::random(&mut rng, n, nrhs, n);
            let mut b = M::from_fn(n, nrhs, n + 1, |i, j| (a0.na() * x.na())[(i, j)]);
            let mut a = a0.clone();
            let mut ipiv = vec![0; n];
            let (ni, nr, mut info) = (n as i32, nrhs as i32, 99);
            unsafe { dgesv_(&ni, &nr, a.data.as_mut_ptr(), &a.ld32(), ipiv.as_mut_ptr(), b.data.as_mut_ptr(), &b.ld32(), &mut info) };
            assert_eq!(info, 0);
            assert!(close(&b.na(), &x.na(), 1e-10), "gesv n={n}");
            // P·L·U = A, the swaps applied to A in order.
            let l = DMatrix::from_fn(n, n, |i, j| if i == j { 1.0 } else if i > j { a.at(i, j) } else { 0.0 });
            let u = DMatrix::from_fn(n, n, |i, j| if i <= j { a.at(i, j) } else { 0.0 });
            let mut pa = a0.na();
            for (i, &p) in ipiv.iter().enumerate() {
                assert!((i as i32 + 1..=n as i32).contains(&p));
                pa.swap_rows(i, p as usize - 1);
            }
            assert!(close(&(l * u), &pa, 1e-13));
        }
    }
    // An exactly zero column: U(3, 3) = 0.
    let mut a = M::from_fn(4, 4, 4, |i, j| if j == 2 { 0.0 } else { (i * 4 + j) as f64 + if i == j { 10.0 } else { 0.0 } });
    let mut b = vec![1.0; 4];
    let mut ipiv = vec![0; 4];
    let mut info = 0;
    unsafe { dgesv_(&4, &1, a.data.as_mut_ptr(), &4, ipiv.as_mut_ptr(), b.as_mut_ptr(), &4, &mut info) };
    assert_eq!(info, 3);
    assert_eq!(b, vec![1.0; 4], "B is left unsolved");
}

/// Calls `dsyevr_` on `a` (its `uplo` triangle): `(info, values, vectors as n × m)`.
fn syevr(a: &M, jobz: u8, range: u8, up: bool, (vl, vu, il, iu): (f64, f64, i32, i32)) -> (i32, Vec<f64>, DMatrix<f64>) {
    let n = a.rows;
    let mut a = a.clone();
    let ni = n as i32;
    let ldz = n.max(1) + 1;
    let mut z = vec![f64::NAN; ldz * n.max(1)];
    let (mut w, mut isuppz) = (vec![f64::NAN; n.max(1)], vec![0; 2 * n.max(1)]);
    let (mut work, mut iwork) = (vec![0.0; 1], vec![0; 1]);
    let (mut m, mut info) = (0, 0);
    let uplo = c(if up { b'U' } else { b'L' });
    let call = |a: &mut M, z: &mut [f64], w: &mut [f64], isuppz: &mut [i32], work: &mut [f64], iwork: &mut [i32], lwork: i32, liwork: i32, m: &mut i32, info: &mut i32| unsafe {
        dsyevr_(&c(jobz), &c(range), &uplo, &ni, a.data.as_mut_ptr(), &a.ld32(), &vl, &vu, &il, &iu, &-1.0, m, w.as_mut_ptr(), z.as_mut_ptr(), &(ldz as i32), isuppz.as_mut_ptr(), work.as_mut_ptr(), &lwork, iwork.as_mut_ptr(), &liwork, info)
    };
    call(&mut a, &mut z, &mut w, &mut isuppz, &mut work, &mut iwork, -1, -1, &mut m, &mut info);
    if info != 0 {
        return (info, vec![], DMatrix::zeros(0, 0));
    }
    let (lwork, liwork) = (work[0] as i32, iwork[0]);
    assert!(lwork >= 1 && liwork >= 1);
    work.resize(lwork as usize, 0.0);
    iwork.resize(liwork as usize, 0);
    call(&mut a, &mut z, &mut w, &mut isuppz, &mut work, &mut iwork, lwork, liwork, &mut m, &mut info);
    let m = m as usize;
    let vectors = if jobz == b'V' { DMatrix::from_fn(n, m, |i, j| z[i + j * ldz]) } else { DMatrix::zeros(0, 0) };
    (info, w[..m].to_vec(), vectors)
}

const ALL: (f64, f64, i32, i32) = (0.0, 0.0, 0, 0);

/// `s = Z·diag(w)·Zᵀ`, `ZᵀZ = I`, `w` ascending, and `jobz = 'N'` gives the same `w`.
fn check_eigen(s: &DMatrix<f64>, tol: f64) {
    let n = s.nrows();
    for up in [true, false] {
        let a = triangle(s, n + 3, up);
        let (info, w, z) = syevr(&a, b'V', b'A', up, ALL);
        assert_eq!(info, 0);
        assert_eq!(w.len(), n);
        assert!(w.windows(2).all(|p| p[0] <= p[1]), "ascending");
        let lam = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(w.clone()));
        assert!(close(&(&z * lam * z.transpose()), s, tol), "A = ZΛZᵀ, n={n}");
        assert!(close(&(z.transpose() * &z), &DMatrix::identity(n, n), tol), "ZᵀZ = I, n={n}");
        let (info, w2, _) = syevr(&a, b'N', b'A', up, ALL);
        assert_eq!(info, 0);
        let scale = w.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        assert!(w.iter().zip(&w2).all(|(x, y)| (x - y).abs() <= tol * scale));
    }
}

#[test]
fn syevr_decomposes_random_and_structured_matrices() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for n in [1, 2, 3, 4, 9, 33, 64] {
        check_eigen(&sym(&mut rng, n), 1e-13);
    }
    check_eigen(&DMatrix::identity(6, 6), 1e-14);
    check_eigen(&DMatrix::zeros(5, 5), 1e-14);
    // Repeated eigenvalues, a graded diagonal, a rank-one matrix.
    let mut block = DMatrix::<f64>::zeros(8, 8);
    for i in 0..8 {
        block[(i, i)] = if i < 4 { 2.0 } else { -1.0 };
    }
    check_eigen(&block, 1e-14);
    check_eigen(&DMatrix::from_fn(6, 6, |i, j| if i == j { 10f64.powi(3 * i as i32 - 6) } else { 0.0 }), 1e-14);
    let v = DMatrix::from_fn(7, 1, |i, _| i as f64 - 3.0);
    check_eigen(&(&v * v.transpose()), 1e-13);
    // 0/1 pattern with zero rows, of the kind in nalgebra's issue #1025.
    let pat = DMatrix::from_fn(33, 33, |i, j| {
        let on = |k: usize| [1, 7, 21, 27, 28].contains(&k);
        if on(i) && on(j) { 1.0 } else { 0.0 }
    });
    check_eigen(&pat, 1e-13);
}

#[test]
fn syevr_selects_by_index_and_by_value() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let n = 9;
    let s = sym(&mut rng, n);
    let a = triangle(&s, n, true);
    let (_, all, zall) = syevr(&a, b'V', b'A', true, ALL);
    let (info, w, z) = syevr(&a, b'V', b'I', true, (0.0, 0.0, 3, 7));
    assert_eq!(info, 0);
    assert_eq!(w, all[2..7].to_vec());
    for j in 0..5 {
        let d = (z.column(j) - zall.column(j + 2)).amax().min((z.column(j) + zall.column(j + 2)).amax());
        assert!(d < 1e-12);
    }
    let (vl, vu) = (all[1] + 1e-3, all[5] + 1e-3);
    let (info, w, z) = syevr(&a, b'V', b'V', true, (vl, vu, 0, 0));
    assert_eq!((info, w.clone()), (0, all[2..6].to_vec()));
    assert_eq!(z.ncols(), 4);
    let (info, w, _) = syevr(&a, b'N', b'V', true, (1e3, 2e3, 0, 0));
    assert_eq!((info, w.len()), (0, 0));
}

#[test]
fn syevr_reports_illegal_arguments_and_non_finite_input() {
    let a = M::from_fn(2, 2, 2, |i, j| (i + j) as f64);
    assert_eq!(syevr(&a, b'X', b'A', true, ALL).0, -1);
    assert_eq!(syevr(&a, b'V', b'X', true, ALL).0, -2);
    assert_eq!(syevr(&a, b'V', b'V', true, (1.0, 1.0, 0, 0)).0, -8);
    assert_eq!(syevr(&a, b'V', b'I', true, (0.0, 0.0, 0, 1)).0, -9);
    assert_eq!(syevr(&a, b'V', b'I', true, (0.0, 0.0, 1, 3)).0, -10);
    let bad = M::from_fn(3, 3, 3, |i, j| if i == 1 && j == 2 { f64::INFINITY } else { 1.0 });
    assert_eq!(syevr(&bad, b'N', b'A', true, ALL).0, 1);
    assert_eq!(syevr(&M::from_fn(0, 0, 1, |_, _| 0.0), b'V', b'A', true, ALL).0, 0);
}

#[test]
fn jacobi_fallback_decomposes() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for n in [1, 2, 5, 20] {
        let s = sym(&mut rng, n);
        let (w, v) = jacobi(s.clone()).expect("jacobi converges");
        let rebuilt = &v * DMatrix::from_diagonal(&w) * v.transpose();
        assert!(close(&rebuilt, &s, 1e-13));
        assert!(close(&(v.transpose() * &v), &DMatrix::identity(n, n), 1e-13));
    }
    let (w, _) = jacobi(DMatrix::<f64>::zeros(3, 3)).expect("zero matrix");
    assert_eq!(w.as_slice(), &[0.0; 3]);
}

/// Calls `dgesdd_` (`gesvd = false`) or `dgesvd_` with the same job for `U` and `Vᵀ`.
fn svd(a: &M, job: (u8, u8), gesvd: bool) -> (i32, Vec<f64>, DMatrix<f64>, DMatrix<f64>) {
    let (m, n) = (a.rows, a.cols);
    let k = m.min(n);
    let mut a = a.clone();
    let (ldu, ldvt) = (m + 1, k.max(1) + 2);
    let mut s = vec![f64::NAN; k.max(1)];
    let mut u = vec![f64::NAN; ldu * k.max(1)];
    let mut vt = vec![f64::NAN; ldvt * n.max(1)];
    let mut work = vec![0.0; 1];
    let mut iwork = vec![0; 8 * k.max(1)];
    let mut info = 0;
    let (mi, ni) = (m as i32, n as i32);
    for lwork in [-1, 0] {
        let lwork = if lwork == -1 { -1 } else { work[0] as i32 };
        work.resize(lwork.max(1) as usize, 0.0);
        unsafe {
            if gesvd {
                dgesvd_(&c(job.0), &c(job.1), &mi, &ni, a.data.as_mut_ptr(), &a.ld32(), s.as_mut_ptr(), u.as_mut_ptr(), &(ldu as i32), vt.as_mut_ptr(), &(ldvt as i32), work.as_mut_ptr(), &lwork, &mut info);
            } else {
                dgesdd_(&c(job.0), &mi, &ni, a.data.as_mut_ptr(), &a.ld32(), s.as_mut_ptr(), u.as_mut_ptr(), &(ldu as i32), vt.as_mut_ptr(), &(ldvt as i32), work.as_mut_ptr(), &lwork, iwork.as_mut_ptr(), &mut info);
            }
        }
        if info != 0 {
            return (info, vec![], DMatrix::zeros(0, 0), DMatrix::zeros(0, 0));
        }
    }
    let uu = DMatrix::from_fn(m, k, |i, j| u[i + j * ldu]);
    let vv = DMatrix::from_fn(k, n, |i, j| vt[i + j * ldvt]);
    (info, s[..k].to_vec(), uu, vv)
}

#[test]
fn gesdd_and_gesvd_decompose_square_and_rectangular_matrices() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let mut cases: Vec<M> = [(1, 1), (4, 4), (7, 3), (3, 7), (20, 13), (16, 16)].iter().map(|&(m, n)| M::random(&mut rng, m, n, m + 2)).collect();
    let (p, q) = (DMatrix::from_fn(6, 2, |i, j| (i + j) as f64), DMatrix::from_fn(2, 5, |i, j| (i * j) as f64 - 1.0));
    let low_rank = &p * &q;
    cases.push(M::from_fn(6, 5, 7, |i, j| low_rank[(i, j)]));
    cases.push(M::from_fn(4, 5, 4, |_, _| 0.0));
    for a in &cases {
        let (m, n) = (a.rows, a.cols);
        let k = m.min(n);
        for gesvd in [false, true] {
            let (info, s, u, vt) = svd(a, (b'S', b'S'), gesvd);
            assert_eq!(info, 0);
            assert!(s.windows(2).all(|p| p[0] >= p[1]) && s.iter().all(|&x| x >= 0.0), "descending, nonnegative");
            let sig = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(s.clone()));
            assert!(close(&(&u * sig * &vt), &a.na(), 1e-13), "A = UΣVᵀ, {m}x{n}");
            assert!(close(&(u.transpose() * &u), &DMatrix::identity(k, k), 1e-13), "UᵀU = I");
            assert!(close(&(&vt * vt.transpose()), &DMatrix::identity(k, k), 1e-13), "VᵀV = I");
            let (info, s2, _, _) = svd(a, (b'N', b'N'), gesvd);
            assert_eq!(info, 0);
            assert!(s.iter().zip(&s2).all(|(x, y)| (x - y).abs() <= 1e-13 * s[0].max(1.0)));
        }
        for job in [(b'S', b'N'), (b'N', b'S')] {
            let (info, s, _, _) = svd(a, job, true);
            assert_eq!((info, s.len()), (0, k));
        }
    }
    let a = M::from_fn(3, 3, 3, |i, j| (i + j) as f64);
    assert_eq!(svd(&a, (b'A', b'A'), false).0, -1);
    assert_eq!(svd(&a, (b'O', b'S'), true).0, -1);
    assert_eq!(svd(&a, (b'S', b'A'), true).0, -2);
    assert_eq!(svd(&M::from_fn(2, 2, 2, |_, _| f64::NAN), (b'S', b'S'), false).0, 1);
}

#[test]
fn single_precision_routines_agree_with_double() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 6;
    let s = spd(&mut rng, n);
    let a32: Vec<f32> = s.iter().map(|&x| x as f32).collect();
    let ni = n as i32;
    // spotrf against the f64 factor.
    let mut l = a32.clone();
    let mut info = 0;
    unsafe { spotrf_(&c(b'L'), &ni, l.as_mut_ptr(), &ni, &mut info) };
    assert_eq!(info, 0);
    let mut l64 = M::from_fn(n, n, n, |i, j| s[(i, j)]);
    unsafe { dpotrf_(&c(b'L'), &ni, l64.data.as_mut_ptr(), &ni, &mut info) };
    assert!((0..n).all(|j| (j..n).all(|i| (l[i + j * n] as f64 - l64.at(i, j)).abs() < 1e-4 * n as f64)));
    // ssyevr values against dsyevr's.
    let (_, w64, _) = syevr(&M::from_fn(n, n, n, |i, j| s[(i, j)]), b'N', b'A', true, ALL);
    let (mut w, mut z, mut isuppz) = (vec![0f32; n], vec![0f32; 1], vec![0; 2 * n]);
    let (mut work, mut iwork, mut m) = ([0f32; 1], [0; 1], 0);
    let mut a = a32.clone();
    unsafe {
        ssyevr_(&c(b'N'), &c(b'A'), &c(b'U'), &ni, a.as_mut_ptr(), &ni, &0.0, &0.0, &0, &0, &-1.0, &mut m, w.as_mut_ptr(), z.as_mut_ptr(), &ni, isuppz.as_mut_ptr(), work.as_mut_ptr(), &1, iwork.as_mut_ptr(), &1, &mut info)
    };
    assert_eq!((info, m), (0, n as i32));
    assert!(w.iter().zip(&w64).all(|(x, y)| (*x as f64 - y).abs() < 1e-4 * w64[n - 1]));
    // sgesdd singular values of an SPD matrix are its eigenvalues, descending.
    let (mut sv, mut u, mut vt, mut iw) = (vec![0f32; n], vec![0f32; n * n], vec![0f32; n * n], vec![0; 8 * n]);
    let mut a = a32.clone();
    unsafe { sgesdd_(&c(b'S'), &ni, &ni, a.as_mut_ptr(), &ni, sv.as_mut_ptr(), u.as_mut_ptr(), &ni, vt.as_mut_ptr(), &ni, work.as_mut_ptr(), &1, iw.as_mut_ptr(), &mut info) };
    assert_eq!(info, 0);
    assert!(sv.iter().zip(w64.iter().rev()).all(|(x, y)| (*x as f64 - y).abs() < 1e-4 * w64[n - 1]));
    // sgemm: A·Aᵀ.
    let mut cc = vec![f32::NAN; n * n];
    unsafe { sgemm_(&c(b'N'), &c(b'T'), &ni, &ni, &ni, &1.0, a32.as_ptr(), &ni, a32.as_ptr(), &ni, &0.0, cc.as_mut_ptr(), &ni) };
    let want = &s * &s;
    assert!((0..n * n).all(|k| (cc[k] as f64 - want[(k % n, k / n)]).abs() < 1e-4 * want.amax()));
}

/// End to end through Clarabel's PSD cone at a size where it calls these routines (n ≥ 4):
/// `min ⟨C, X⟩ s.t. tr X = 1, X ⪰ 0` is the smallest eigenvalue of `C`.
#[test]
fn clarabel_psd_cone_finds_the_smallest_eigenvalue() {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for n in [4, 6] {
        let cm = sym(&mut rng, n);
        // svec: the upper triangle column by column, off-diagonal entries scaled by √2.
        let dim = n * (n + 1) / 2;
        let idx = |i: usize, j: usize| j * (j + 1) / 2 + i;
        let mut q = vec![0.0; dim];
        for j in 0..n {
            for i in 0..=j {
                q[idx(i, j)] = if i == j { cm[(i, i)] } else { std::f64::consts::SQRT_2 * cm[(i, j)] };
            }
        }
        // Rows: tr X = 1 (zero cone), then −x + s = 0 with s in the PSD cone.
        let (mut ri, mut ci, mut v) = (vec![], vec![], vec![]);
        for i in 0..n {
            ri.push(0);
            ci.push(idx(i, i));
            v.push(1.0);
        }
        for k in 0..dim {
            ri.push(1 + k);
            ci.push(k);
            v.push(-1.0);
        }
        let a = CscMatrix::new_from_triplets(1 + dim, dim, ri, ci, v);
        let p = CscMatrix::new_from_triplets(dim, dim, vec![], vec![], vec![]);
        let mut b = vec![0.0; 1 + dim];
        b[0] = 1.0;
        let cones = [SupportedConeT::ZeroConeT(1), SupportedConeT::PSDTriangleConeT(n)];
        let settings = DefaultSettings { verbose: false, ..DefaultSettings::default() };
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).expect("valid problem");
        solver.solve();
        assert_eq!(solver.solution.status, SolverStatus::Solved);
        let lmin = cm.symmetric_eigenvalues().min();
        assert!((solver.solution.obj_val - lmin).abs() < 1e-6, "n={n}: {} vs {lmin}", solver.solution.obj_val);
    }
}
