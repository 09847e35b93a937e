//! Differential test of src/linalg (the Rust LAPACK/BLAS routines Clarabel's PSD cone calls)
//! against the system LAPACK and BLAS.
//!
//! Both define the same Fortran symbols, so they cannot be linked into one binary: this test links
//! the Rust routines (through `isac_uav`), declared by the very `lapack-sys`/`blas-sys` bindings
//! Clarabel calls them through, and loads `liblapack.so.3`/`libblas.so.3` at run time with
//! `dlopen(RTLD_LOCAL | RTLD_DEEPBIND)`, so the system LAPACK's own BLAS calls bind to the system
//! BLAS, never to the Rust routines. Every routine and every mode Clarabel uses (and the others
//! provided) runs on the same seeded random inputs in both, with leading dimensions above the row
//! counts (padding NaN) and sizes from 1×1 up; outputs agree to 1e-10 relative in f64 (1e-3 in
//! f32), eigenvectors and singular vectors up to sign.
//!
//! Without the system libraries the tests print `SKIPPED` and pass; with
//! `ISAC_UAV_REQUIRE_SYSTEM_LAPACK` set (CI, after installing liblapack-dev) they fail instead.
//! `ISAC_UAV_SYSTEM_LAPACK` and `ISAC_UAV_SYSTEM_BLAS` name other libraries to load (e.g.
//! `libopenblas.so.0` for both).
#![cfg(all(target_os = "linux", target_env = "gnu", not(feature = "system-lapack")))]

use std::ffi::{c_char, c_void, CStr};
use std::sync::OnceLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// The provider's symbols come with the library.
use isac_uav as _;

type Gemm<T> = unsafe extern "C" fn(*const c_char, *const c_char, *const i32, *const i32, *const i32, *const T, *const T, *const i32, *const T, *const i32, *const T, *mut T, *const i32);
type Gemv<T> = unsafe extern "C" fn(*const c_char, *const i32, *const i32, *const T, *const T, *const i32, *const T, *const i32, *const T, *mut T, *const i32);
type Symv<T> = unsafe extern "C" fn(*const c_char, *const i32, *const T, *const T, *const i32, *const T, *const i32, *const T, *mut T, *const i32);
type Syrk<T> = unsafe extern "C" fn(*const c_char, *const c_char, *const i32, *const i32, *const T, *const T, *const i32, *const T, *mut T, *const i32);
type Syr2k<T> = unsafe extern "C" fn(*const c_char, *const c_char, *const i32, *const i32, *const T, *const T, *const i32, *const T, *const i32, *const T, *mut T, *const i32);
type Potrf<T> = unsafe extern "C" fn(*const c_char, *const i32, *mut T, *const i32, *mut i32);
type Potrs<T> = unsafe extern "C" fn(*const c_char, *const i32, *const i32, *const T, *const i32, *mut T, *const i32, *mut i32);
type Gesv<T> = unsafe extern "C" fn(*const i32, *const i32, *mut T, *const i32, *mut i32, *mut T, *const i32, *mut i32);
type Syevr<T> = unsafe extern "C" fn(*const c_char, *const c_char, *const c_char, *const i32, *mut T, *const i32, *const T, *const T, *const i32, *const i32, *const T, *mut i32, *mut T, *mut T, *const i32, *mut i32, *mut T, *const i32, *mut i32, *const i32, *mut i32);
type Gesdd<T> = unsafe extern "C" fn(*const c_char, *const i32, *const i32, *mut T, *const i32, *mut T, *mut T, *const i32, *mut T, *const i32, *mut T, *const i32, *mut i32, *mut i32);
type Gesvd<T> = unsafe extern "C" fn(*const c_char, *const c_char, *const i32, *const i32, *mut T, *const i32, *mut T, *mut T, *const i32, *mut T, *const i32, *mut T, *const i32, *mut i32);

/// One implementation's routines in one precision.
#[derive(Clone, Copy)]
struct Lib<T> {
    gemm: Gemm<T>,
    gemv: Gemv<T>,
    symv: Symv<T>,
    syrk: Syrk<T>,
    syr2k: Syr2k<T>,
    potrf: Potrf<T>,
    potrs: Potrs<T>,
    gesv: Gesv<T>,
    syevr: Syevr<T>,
    gesdd: Gesdd<T>,
    gesvd: Gesvd<T>,
}

/// The precision a comparison runs in.
trait Flt: Copy + PartialEq + std::fmt::Debug + Send + Sync + 'static {
    /// Relative tolerance of the comparison.
    const TOL: f64;
    const NAME: &'static str;
    fn of(x: f64) -> Self;
    fn f(self) -> f64;
    fn rust() -> Lib<Self>;
    fn system() -> Option<&'static Lib<Self>>;
}

impl Flt for f64 {
    const TOL: f64 = 1e-10;
    const NAME: &'static str = "f64";
    fn of(x: f64) -> Self {
        x
    }
    fn f(self) -> f64 {
        self
    }
    fn rust() -> Lib<f64> {
        Lib {
            gemm: blas_sys::dgemm_,
            gemv: blas_sys::dgemv_,
            symv: blas_sys::dsymv_,
            syrk: blas_sys::dsyrk_,
            syr2k: blas_sys::dsyr2k_,
            potrf: lapack_sys::dpotrf_,
            potrs: lapack_sys::dpotrs_,
            gesv: lapack_sys::dgesv_,
            syevr: lapack_sys::dsyevr_,
            gesdd: lapack_sys::dgesdd_,
            gesvd: lapack_sys::dgesvd_,
        }
    }
    fn system() -> Option<&'static Lib<f64>> {
        system().map(|s| &s.0)
    }
}

impl Flt for f32 {
    const TOL: f64 = 1e-3;
    const NAME: &'static str = "f32";
    fn of(x: f64) -> Self {
        x as f32
    }
    fn f(self) -> f64 {
        self as f64
    }
    fn rust() -> Lib<f32> {
        Lib {
            gemm: blas_sys::sgemm_,
            gemv: blas_sys::sgemv_,
            symv: blas_sys::ssymv_,
            syrk: blas_sys::ssyrk_,
            syr2k: blas_sys::ssyr2k_,
            potrf: lapack_sys::spotrf_,
            potrs: lapack_sys::spotrs_,
            gesv: lapack_sys::sgesv_,
            syevr: lapack_sys::ssyevr_,
            gesdd: lapack_sys::sgesdd_,
            gesvd: lapack_sys::sgesvd_,
        }
    }
    fn system() -> Option<&'static Lib<f32>> {
        system().map(|s| &s.1)
    }
}

/// The system libraries' routines, loaded once; `None` when a library or a symbol is missing.
fn system() -> Option<&'static (Lib<f64>, Lib<f32>)> {
    static SYSTEM: OnceLock<Option<(Lib<f64>, Lib<f32>)>> = OnceLock::new();
    SYSTEM
        .get_or_init(|| unsafe {
            let open = |var: &str, default: &str| {
                let name = std::ffi::CString::new(std::env::var(var).unwrap_or_else(|_| default.into())).ok()?;
                let h = libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL | libc::RTLD_DEEPBIND);
                (!h.is_null()).then_some(h)
            };
            let lapack = open("ISAC_UAV_SYSTEM_LAPACK", "liblapack.so.3")?;
            let blas = open("ISAC_UAV_SYSTEM_BLAS", "libblas.so.3")?;
            Some((
                Lib {
                    gemm: sym(blas, c"dgemm_")?,
                    gemv: sym(blas, c"dgemv_")?,
                    symv: sym(blas, c"dsymv_")?,
                    syrk: sym(blas, c"dsyrk_")?,
                    syr2k: sym(blas, c"dsyr2k_")?,
                    potrf: sym(lapack, c"dpotrf_")?,
                    potrs: sym(lapack, c"dpotrs_")?,
                    gesv: sym(lapack, c"dgesv_")?,
                    syevr: sym(lapack, c"dsyevr_")?,
                    gesdd: sym(lapack, c"dgesdd_")?,
                    gesvd: sym(lapack, c"dgesvd_")?,
                },
                Lib {
                    gemm: sym(blas, c"sgemm_")?,
                    gemv: sym(blas, c"sgemv_")?,
                    symv: sym(blas, c"ssymv_")?,
                    syrk: sym(blas, c"ssyrk_")?,
                    syr2k: sym(blas, c"ssyr2k_")?,
                    potrf: sym(lapack, c"spotrf_")?,
                    potrs: sym(lapack, c"spotrs_")?,
                    gesv: sym(lapack, c"sgesv_")?,
                    syevr: sym(lapack, c"ssyevr_")?,
                    gesdd: sym(lapack, c"sgesdd_")?,
                    gesvd: sym(lapack, c"sgesvd_")?,
                },
            ))
        })
        .as_ref()
}

/// The files the system `dsyevr_` and `dgemm_` were loaded from, for the report.
fn system_files() -> String {
    let Some((lib, _)) = system() else { return "none".into() };
    let file = |p: *const c_void| {
        let mut info: libc::Dl_info = unsafe { std::mem::zeroed() };
        let found = unsafe { libc::dladdr(p, &mut info) } != 0 && !info.dli_fname.is_null();
        if found { unsafe { CStr::from_ptr(info.dli_fname) }.to_string_lossy().into_owned() } else { "?".into() }
    };
    format!("{} and {}", file(lib.syevr as *const c_void), file(lib.gemm as *const c_void))
}

/// The function pointer `name` of the library `h`, as the routine type `F`.
unsafe fn sym<F: Copy>(h: *mut c_void, name: &CStr) -> Option<F> {
    assert_eq!(std::mem::size_of::<F>(), std::mem::size_of::<*mut c_void>());
    let p = unsafe { libc::dlsym(h, name.as_ptr()) };
    (!p.is_null()).then(|| unsafe { std::mem::transmute_copy::<*mut c_void, F>(&p) })
}

/// Both implementations of precision `T`, or `None` after saying why the comparison is skipped.
fn pair<T: Flt>() -> Option<(Lib<T>, Lib<T>)> {
    match T::system() {
        Some(sys) => {
            // A load that resolved to the Rust routines themselves would compare them with themselves.
            assert_ne!(T::rust().syevr as usize, sys.syevr as usize, "dlsym returned the Rust routine");
            assert_ne!(T::rust().gemm as usize, sys.gemm as usize, "dlsym returned the Rust routine");
            Some((T::rust(), *sys))
        }
        None => {
            let msg = "SKIPPED: liblapack.so.3/libblas.so.3 not loadable, so the Rust LAPACK/BLAS \
                       routines were not compared with the system ones (apt-get install -y \
                       liblapack-dev libblas-dev)";
            if std::env::var_os("ISAC_UAV_REQUIRE_SYSTEM_LAPACK").is_some() {
                panic!("{msg}, and ISAC_UAV_REQUIRE_SYSTEM_LAPACK is set");
            }
            // Straight to stderr: libtest captures `eprintln!` of passing tests, and a skip must show.
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| {
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "tests/it/lapack_diff.rs {msg}");
            });
            None
        }
    }
}

fn c(b: u8) -> c_char {
    b as c_char
}

/// Collects mismatches; panics listing them when dropped with any.
struct Report {
    what: String,
    cases: usize,
    failures: Vec<String>,
}

impl Report {
    fn new<T: Flt>(what: &str) -> Report {
        Report { what: format!("{what} ({})", T::NAME), cases: 0, failures: vec![] }
    }

    /// `got` against `want` elementwise, to `T::TOL` relative to `want`'s largest entry; NaN
    /// (padding, unreferenced triangles) must stay NaN in both.
    fn same<T: Flt>(&mut self, case: &str, got: &[T], want: &[T]) {
        self.cases += 1;
        let scale = want.iter().map(|x| x.f().abs()).filter(|x| x.is_finite()).fold(f64::MIN_POSITIVE, f64::max);
        let bad = got.iter().zip(want).position(|(g, w)| {
            let (g, w) = (g.f(), w.f());
            if g.is_nan() || w.is_nan() {
                g.is_nan() != w.is_nan()
            } else {
                (g - w).abs() > T::TOL * scale
            }
        });
        if got.len() != want.len() {
            self.failures.push(format!("{case}: {} values vs {}", got.len(), want.len()));
        } else if let Some(i) = bad {
            self.failures.push(format!("{case}: element {i}: {:?} vs system {:?} (scale {scale:e})", got[i], want[i]));
        }
    }

    fn eq<V: PartialEq + std::fmt::Debug>(&mut self, case: &str, got: V, want: V) {
        self.cases += 1;
        if got != want {
            self.failures.push(format!("{case}: {got:?} vs system {want:?}"));
        }
    }

    /// Columns `0..count` of the two `rows × count` matrices (leading dimension `ld`, or rows of
    /// a matrix stored transposed when `by_row`) agree up to the sign of each vector.
    #[allow(clippy::too_many_arguments)]
    fn same_up_to_sign<T: Flt>(&mut self, case: &str, got: &[T], want: &[T], len: usize, count: usize, ld: usize, by_row: bool) {
        let at = |v: usize, i: usize| if by_row { v + i * ld } else { i + v * ld };
        for v in 0..count {
            let dot: f64 = (0..len).map(|i| got[at(v, i)].f() * want[at(v, i)].f()).sum();
            let s = if dot < 0.0 { -1.0 } else { 1.0 };
            let g: Vec<T> = (0..len).map(|i| T::of(s * got[at(v, i)].f())).collect();
            let w: Vec<T> = (0..len).map(|i| want[at(v, i)]).collect();
            self.same(&format!("{case} vector {v}"), &g, &w);
        }
    }
}

impl Drop for Report {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return;
        }
        eprintln!("{}: {} comparisons with {}, {} mismatches", self.what, self.cases, system_files(), self.failures.len());
        assert!(self.failures.is_empty(), "{}: {} mismatches, first: {:#?}", self.what, self.failures.len(), &self.failures[..self.failures.len().min(10)]);
    }
}

/// A `rows × cols` matrix with leading dimension `ld`, entries uniform in [−1, 1], padding NaN.
fn random<T: Flt>(rng: &mut ChaCha8Rng, rows: usize, cols: usize, ld: usize) -> Vec<T> {
    let mut v = vec![T::of(f64::NAN); ld.max(1) * cols.max(1)];
    for j in 0..cols {
        for i in 0..rows {
            v[i + j * ld] = T::of(rng.random_range(-1.0..1.0));
        }
    }
    v
}

/// The storage of a BLAS vector of `n` elements with stride `inc`, entries uniform in [−1, 1].
fn vector<T: Flt>(rng: &mut ChaCha8Rng, n: usize, inc: i32) -> Vec<T> {
    let len = 1 + (n - 1) * inc.unsigned_abs() as usize;
    random(rng, len, 1, len)
}

/// A random symmetric `n × n` matrix with only its `uplo` triangle set (the other NaN).
fn symmetric<T: Flt>(rng: &mut ChaCha8Rng, n: usize, ld: usize, up: bool, spd: bool) -> Vec<T> {
    let b: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut v = vec![T::of(f64::NAN); ld.max(1) * n.max(1)];
    for j in 0..n {
        for i in 0..n {
            if i == j || (i < j) == up {
                let x = if spd {
                    (0..n).map(|k| b[i + k * n] * b[j + k * n]).sum::<f64>() + if i == j { n as f64 } else { 0.0 }
                } else {
                    0.5 * (b[i + j * n] + b[j + i * n])
                };
                v[i + j * ld] = T::of(x);
            }
        }
    }
    v
}

const TRANS: [u8; 3] = [b'N', b'T', b'C'];
const UPLO: [u8; 2] = [b'U', b'L'];
const SCALINGS: [(f64, f64); 5] = [(1.0, 0.0), (1.5, 1.0), (-0.5, 0.25), (0.0, 2.0), (0.0, 1.0)];

fn gemm_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("gemm");
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for (m, n, k) in [(1, 1, 1), (2, 3, 4), (7, 5, 3), (16, 16, 16), (33, 20, 9), (0, 3, 2), (3, 3, 0), (64, 64, 64)] {
        for ta in TRANS {
            for tb in TRANS {
                for (alpha, beta) in SCALINGS {
                    let (ar, ac) = if ta == b'N' { (m, k) } else { (k, m) };
                    let (br, bc) = if tb == b'N' { (k, n) } else { (n, k) };
                    let (lda, ldb, ldc) = (ar.max(1) + 2, br.max(1) + 1, m.max(1) + 3);
                    let a = random::<T>(&mut rng, ar, ac, lda);
                    let b = random::<T>(&mut rng, br, bc, ldb);
                    let c0 = random::<T>(&mut rng, m, n, ldc);
                    let (mut c1, mut c2) = (c0.clone(), c0);
                    let dims = (m as i32, n as i32, k as i32, lda as i32, ldb as i32, ldc as i32);
                    let (al, be) = (T::of(alpha), T::of(beta));
                    for (f, cc) in [(rs.gemm, &mut c1), (sy.gemm, &mut c2)] {
                        unsafe { f(&c(ta), &c(tb), &dims.0, &dims.1, &dims.2, &al, a.as_ptr(), &dims.3, b.as_ptr(), &dims.4, &be, cc.as_mut_ptr(), &dims.5) };
                    }
                    r.same(&format!("{m}x{n}x{k} {} {} α={alpha} β={beta}", ta as char, tb as char), &c1, &c2);
                }
            }
        }
    }
}

fn gemv_symv_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("gemv, symv");
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let incs = [(1, 1), (2, -1), (-3, 2)];
    for (m, n) in [(1, 1), (4, 7), (9, 3), (20, 20), (64, 33)] {
        for t in TRANS {
            for (incx, incy) in incs {
                for (alpha, beta) in SCALINGS {
                    let lda = m + 2;
                    let a = random::<T>(&mut rng, m, n, lda);
                    let (lx, ly) = if t == b'N' { (n, m) } else { (m, n) };
                    let x = vector::<T>(&mut rng, lx, incx);
                    let y0 = vector::<T>(&mut rng, ly, incy);
                    let (mut y1, mut y2) = (y0.clone(), y0);
                    let (mi, ni, ldai) = (m as i32, n as i32, lda as i32);
                    let (al, be) = (T::of(alpha), T::of(beta));
                    for (f, y) in [(rs.gemv, &mut y1), (sy.gemv, &mut y2)] {
                        unsafe { f(&c(t), &mi, &ni, &al, a.as_ptr(), &ldai, x.as_ptr(), &incx, &be, y.as_mut_ptr(), &incy) };
                    }
                    r.same(&format!("gemv {m}x{n} {} inc {incx},{incy} α={alpha} β={beta}", t as char), &y1, &y2);
                }
            }
        }
    }
    for n in [1, 3, 8, 21, 64] {
        for up in UPLO {
            for (incx, incy) in incs {
                for (alpha, beta) in SCALINGS {
                    let lda = n + 3;
                    let a = symmetric::<T>(&mut rng, n, lda, up == b'U', false);
                    let x = vector::<T>(&mut rng, n, incx);
                    let y0 = vector::<T>(&mut rng, n, incy);
                    let (mut y1, mut y2) = (y0.clone(), y0);
                    let (ni, ldai) = (n as i32, lda as i32);
                    let (al, be) = (T::of(alpha), T::of(beta));
                    for (f, y) in [(rs.symv, &mut y1), (sy.symv, &mut y2)] {
                        unsafe { f(&c(up), &ni, &al, a.as_ptr(), &ldai, x.as_ptr(), &incx, &be, y.as_mut_ptr(), &incy) };
                    }
                    r.same(&format!("symv n={n} {} inc {incx},{incy} α={alpha} β={beta}", up as char), &y1, &y2);
                }
            }
        }
    }
}

fn syrk_syr2k_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("syrk, syr2k");
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for (n, k) in [(1, 1), (4, 2), (5, 9), (17, 6), (3, 0), (64, 64)] {
        for up in UPLO {
            for t in TRANS {
                for (alpha, beta) in SCALINGS {
                    let (ar, ac) = if t == b'N' { (n, k) } else { (k, n) };
                    let (lda, ldb, ldc) = (ar.max(1) + 1, ar.max(1) + 2, n + 2);
                    let a = random::<T>(&mut rng, ar, ac, lda);
                    let b = random::<T>(&mut rng, ar, ac, ldb);
                    let c0 = symmetric::<T>(&mut rng, n, ldc, up == b'U', false);
                    let (ni, ki, ldai, ldbi, ldci) = (n as i32, k as i32, lda as i32, ldb as i32, ldc as i32);
                    let (al, be) = (T::of(alpha), T::of(beta));
                    let case = format!("n={n} k={k} {} {} α={alpha} β={beta}", up as char, t as char);
                    let (mut c1, mut c2) = (c0.clone(), c0.clone());
                    for (f, cc) in [(rs.syrk, &mut c1), (sy.syrk, &mut c2)] {
                        unsafe { f(&c(up), &c(t), &ni, &ki, &al, a.as_ptr(), &ldai, &be, cc.as_mut_ptr(), &ldci) };
                    }
                    r.same(&format!("syrk {case}"), &c1, &c2);
                    let (mut c1, mut c2) = (c0.clone(), c0);
                    for (f, cc) in [(rs.syr2k, &mut c1), (sy.syr2k, &mut c2)] {
                        unsafe { f(&c(up), &c(t), &ni, &ki, &al, a.as_ptr(), &ldai, b.as_ptr(), &ldbi, &be, cc.as_mut_ptr(), &ldci) };
                    }
                    r.same(&format!("syr2k {case}"), &c1, &c2);
                }
            }
        }
    }
}

const SQUARE: [usize; 10] = [1, 2, 3, 4, 5, 8, 13, 16, 33, 64];

fn potrf_potrs_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("potrf, potrs");
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    for n in SQUARE {
        for up in UPLO {
            let lda = n + 2;
            let a0 = symmetric::<T>(&mut rng, n, lda, up == b'U', true);
            let (ni, ldai) = (n as i32, lda as i32);
            let (mut a1, mut a2, mut i1, mut i2) = (a0.clone(), a0.clone(), -99, -99);
            unsafe {
                (rs.potrf)(&c(up), &ni, a1.as_mut_ptr(), &ldai, &mut i1);
                (sy.potrf)(&c(up), &ni, a2.as_mut_ptr(), &ldai, &mut i2);
            }
            r.eq(&format!("potrf n={n} {} info", up as char), i1, i2);
            r.same(&format!("potrf n={n} {}", up as char), &a1, &a2);
            for nrhs in [1, 3] {
                let ldb = n + 1;
                let b0 = random::<T>(&mut rng, n, nrhs, ldb);
                let (mut b1, mut b2) = (b0.clone(), b0);
                let (nr, ldbi) = (nrhs as i32, ldb as i32);
                // Both solve with the system's factor, so only potrs differs.
                unsafe {
                    (rs.potrs)(&c(up), &ni, &nr, a2.as_ptr(), &ldai, b1.as_mut_ptr(), &ldbi, &mut i1);
                    (sy.potrs)(&c(up), &ni, &nr, a2.as_ptr(), &ldai, b2.as_mut_ptr(), &ldbi, &mut i2);
                }
                r.eq(&format!("potrs n={n} {} nrhs={nrhs} info", up as char), i1, i2);
                r.same(&format!("potrs n={n} {} nrhs={nrhs}", up as char), &b1, &b2);
            }
            // Not positive definite from the middle on: the same failing minor.
            if n > 1 {
                let mut bad = a0;
                bad[n / 2 + (n / 2) * lda] = T::of(-1.0);
                let (mut a1, mut a2) = (bad.clone(), bad);
                unsafe {
                    (rs.potrf)(&c(up), &ni, a1.as_mut_ptr(), &ldai, &mut i1);
                    (sy.potrf)(&c(up), &ni, a2.as_mut_ptr(), &ldai, &mut i2);
                }
                r.eq(&format!("potrf n={n} {} not PD: info", up as char), i1, i2);
            }
        }
    }
}

fn gesv_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("gesv");
    let mut rng = ChaCha8Rng::seed_from_u64(25);
    for n in SQUARE {
        for nrhs in [1, 4] {
            for singular in [false, true] {
                let (lda, ldb) = (n + 3, n + 1);
                let mut a0 = random::<T>(&mut rng, n, n, lda);
                if singular {
                    for i in 0..n {
                        a0[i + (n / 2) * lda] = T::of(0.0);
                    }
                }
                let b0 = random::<T>(&mut rng, n, nrhs, ldb);
                let (mut a1, mut a2, mut b1, mut b2) = (a0.clone(), a0, b0.clone(), b0);
                let (mut p1, mut p2, mut i1, mut i2) = (vec![0; n], vec![0; n], -99, -99);
                let (ni, nr, ldai, ldbi) = (n as i32, nrhs as i32, lda as i32, ldb as i32);
                unsafe {
                    (rs.gesv)(&ni, &nr, a1.as_mut_ptr(), &ldai, p1.as_mut_ptr(), b1.as_mut_ptr(), &ldbi, &mut i1);
                    (sy.gesv)(&ni, &nr, a2.as_mut_ptr(), &ldai, p2.as_mut_ptr(), b2.as_mut_ptr(), &ldbi, &mut i2);
                }
                let case = format!("n={n} nrhs={nrhs}{}", if singular { " singular" } else { "" });
                r.eq(&format!("{case} info"), i1, i2);
                r.eq(&format!("{case} ipiv"), &p1, &p2);
                r.same(&format!("{case} LU"), &a1, &a2);
                if !singular {
                    r.same(&format!("{case} X"), &b1, &b2);
                }
            }
        }
    }
}

/// One `?syevr` call pair on the same input; each library sizes its own workspace by a query.
/// Returns the system's eigenvalues, for choosing value ranges.
#[allow(clippy::too_many_arguments)]
fn syevr_pair<T: Flt>(r: &mut Report, rs: &Lib<T>, sy: &Lib<T>, a0: &[T], n: usize, lda: usize, jobz: u8, range: u8, up: u8, (vl, vu, il, iu): (f64, f64, i32, i32)) -> Vec<T> {
    let ldz = n + 2;
    let mut out = vec![];
    for lib in [rs, sy] {
        let mut a = a0.to_vec();
        let (mut w, mut z, mut isuppz) = (vec![T::of(f64::NAN); n], vec![T::of(f64::NAN); ldz * n], vec![0; 2 * n]);
        let (mut work, mut iwork) = (vec![T::of(0.0)], vec![0]);
        let (mut m, mut info) = (0, 0);
        let (ni, ldai, ldzi) = (n as i32, lda as i32, ldz as i32);
        let (vl, vu, abstol) = (T::of(vl), T::of(vu), T::of(-1.0));
        for query in [true, false] {
            let (lwork, liwork) = if query { (-1, -1) } else { (work[0].f() as i32, iwork[0]) };
            if !query {
                work.resize(lwork as usize, T::of(0.0));
                iwork.resize(liwork as usize, 0);
            }
            unsafe {
                (lib.syevr)(&c(jobz), &c(range), &c(up), &ni, a.as_mut_ptr(), &ldai, &vl, &vu, &il, &iu, &abstol, &mut m, w.as_mut_ptr(), z.as_mut_ptr(), &ldzi, isuppz.as_mut_ptr(), work.as_mut_ptr(), &lwork, iwork.as_mut_ptr(), &liwork, &mut info)
            };
            if info != 0 {
                break;
            }
        }
        out.push((info, m, w, z));
    }
    let case = format!("n={n} jobz={} range={} uplo={} il..iu={il}..{iu}", jobz as char, range as char, up as char);
    let ((i1, m1, w1, z1), (i2, m2, w2, z2)) = (&out[0], &out[1]);
    r.eq(&format!("{case} info, m"), (i1, m1), (i2, m2));
    let m = (*m2 as usize).min(*m1 as usize);
    r.same(&format!("{case} w"), &w1[..m], &w2[..m]);
    if jobz == b'V' {
        r.same_up_to_sign(&format!("{case} Z"), z1, z2, n, m, ldz, false);
    }
    w2[..m].to_vec()
}

fn syevr_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("syevr");
    let mut rng = ChaCha8Rng::seed_from_u64(26);
    for n in SQUARE {
        for up in UPLO {
            let lda = n + 3;
            let a0 = symmetric::<T>(&mut rng, n, lda, up == b'U', false);
            for jobz in [b'N', b'V'] {
                let all = syevr_pair(&mut r, &rs, &sy, &a0, n, lda, jobz, b'A', up, (0.0, 0.0, 0, 0));
                let (il, iu) = if n >= 3 { (2, n as i32 - 1) } else { (1, n as i32) };
                syevr_pair(&mut r, &rs, &sy, &a0, n, lda, jobz, b'I', up, (0.0, 0.0, il, iu));
                if n >= 2 {
                    // Bounds halfway between eigenvalues, so rounding cannot move one across.
                    let mid = |i: usize| 0.5 * (all[i].f() + all[i + 1].f());
                    let (vl, vu) = (mid(0), if n >= 4 { mid(n - 2) } else { all[n - 1].f() + 1.0 });
                    syevr_pair(&mut r, &rs, &sy, &a0, n, lda, jobz, b'V', up, (vl, vu, 0, 0));
                }
            }
        }
    }
}

/// One `?gesdd` (`jobvt = None`) or `?gesvd` call pair on the same input.
#[allow(clippy::too_many_arguments)]
fn svd_pair<T: Flt>(r: &mut Report, rs: &Lib<T>, sy: &Lib<T>, a0: &[T], m: usize, n: usize, lda: usize, jobu: u8, jobvt: Option<u8>) {
    let k = m.min(n);
    let (ldu, ldvt) = (m + 1, k + 3);
    let mut out = vec![];
    for lib in [rs, sy] {
        let mut a = a0.to_vec();
        let (mut s, mut u, mut vt) = (vec![T::of(f64::NAN); k], vec![T::of(f64::NAN); ldu * k], vec![T::of(f64::NAN); ldvt * n]);
        let (mut work, mut iwork, mut info) = (vec![T::of(0.0)], vec![0; 8 * k], 0);
        let (mi, ni, ldai, ldui, ldvti) = (m as i32, n as i32, lda as i32, ldu as i32, ldvt as i32);
        for query in [true, false] {
            let lwork = if query { -1 } else { work[0].f() as i32 };
            if !query {
                work.resize(lwork as usize, T::of(0.0));
            }
            unsafe {
                match jobvt {
                    None => (lib.gesdd)(&c(jobu), &mi, &ni, a.as_mut_ptr(), &ldai, s.as_mut_ptr(), u.as_mut_ptr(), &ldui, vt.as_mut_ptr(), &ldvti, work.as_mut_ptr(), &lwork, iwork.as_mut_ptr(), &mut info),
                    Some(jv) => (lib.gesvd)(&c(jobu), &c(jv), &mi, &ni, a.as_mut_ptr(), &ldai, s.as_mut_ptr(), u.as_mut_ptr(), &ldui, vt.as_mut_ptr(), &ldvti, work.as_mut_ptr(), &lwork, &mut info),
                }
            }
            if info != 0 {
                break;
            }
        }
        out.push((info, s, u, vt));
    }
    let case = match jobvt {
        None => format!("gesdd {m}x{n} jobz={}", jobu as char),
        Some(jv) => format!("gesvd {m}x{n} jobu={} jobvt={}", jobu as char, jv as char),
    };
    let ((i1, s1, u1, vt1), (i2, s2, u2, vt2)) = (&out[0], &out[1]);
    r.eq(&format!("{case} info"), i1, i2);
    r.same(&format!("{case} s"), s1, s2);
    let (want_u, want_vt) = (jobu == b'S', jobvt.unwrap_or(jobu) == b'S');
    if want_u {
        r.same_up_to_sign(&format!("{case} U"), u1, u2, m, k, ldu, false);
    }
    if want_vt {
        r.same_up_to_sign(&format!("{case} Vᵀ"), vt1, vt2, n, k, ldvt, true);
    }
}

fn svd_case<T: Flt>() {
    let Some((rs, sy)) = pair::<T>() else { return };
    let mut r = Report::new::<T>("gesdd, gesvd");
    let mut rng = ChaCha8Rng::seed_from_u64(27);
    let shapes = [(1, 1), (2, 2), (4, 4), (5, 3), (3, 5), (8, 8), (16, 9), (9, 16), (33, 33), (64, 40), (40, 64)];
    for (m, n) in shapes {
        let lda = m + 2;
        let a0 = random::<T>(&mut rng, m, n, lda);
        for jobz in [b'S', b'N'] {
            svd_pair(&mut r, &rs, &sy, &a0, m, n, lda, jobz, None);
        }
        for (ju, jv) in [(b'S', b'S'), (b'S', b'N'), (b'N', b'S'), (b'N', b'N')] {
            svd_pair(&mut r, &rs, &sy, &a0, m, n, lda, ju, Some(jv));
        }
    }
}

macro_rules! both_precisions {
    ($($name:ident => $case:ident),* $(,)?) => {$(
        #[test]
        fn $name() {
            $case::<f64>();
            $case::<f32>();
        }
    )*};
}

both_precisions! {
    gemm_matches_system_blas => gemm_case,
    gemv_and_symv_match_system_blas => gemv_symv_case,
    syrk_and_syr2k_match_system_blas => syrk_syr2k_case,
    potrf_and_potrs_match_system_lapack => potrf_potrs_case,
    gesv_matches_system_lapack => gesv_case,
    syevr_matches_system_lapack => syevr_case,
    gesdd_and_gesvd_match_system_lapack => svd_case,
}
