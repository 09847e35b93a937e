//! Clarabel's semidefinite cone (the robust beam step) calls LAPACK and BLAS routines that its
//! `sdp` feature only declares. By default src/linalg defines them in Rust and nothing is linked
//! here, so the build needs only the Rust toolchain. With the `system-lapack` feature the system
//! LAPACK and BLAS are linked instead, and a missing library stops the build here with the
//! command that installs it, rather than as a link error after this crate's minutes of compiling.
//! (Cargo runs this script once the dependencies are built: seconds into a build whose
//! dependencies are, minutes into a cold one.)

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_SYSTEM_LAPACK").is_none() {
        return;
    }
    println!("cargo:rerun-if-env-changed=LIBRARY_PATH");
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        let missing: Vec<&str> = ["lapack", "blas"].into_iter().filter(|lib| !found(lib)).collect();
        if !missing.is_empty() {
            let libs: Vec<String> = missing.iter().map(|l| format!("lib{l}")).collect();
            panic!(
                "the `system-lapack` feature links the system LAPACK and BLAS, and {} {} not found; \
                 on Debian/Ubuntu run `apt-get install -y liblapack-dev libblas-dev`, or build without \
                 `--features system-lapack` (the Rust routines of src/linalg need nothing installed)",
                libs.join(" and "),
                if libs.len() > 1 { "were" } else { "was" }
            );
        }
    }
    println!("cargo:rustc-link-lib=lapack");
    println!("cargo:rustc-link-lib=blas");
}

/// Whether `lib<name>.so` or `.a` is in a directory the linker searches: the usual system ones,
/// `LIBRARY_PATH`, and `-L` flags in RUSTFLAGS.
fn found(name: &str) -> bool {
    let mut dirs: Vec<std::path::PathBuf> =
        ["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"]
            .iter()
            .map(Into::into)
            .collect();
    if let Some(paths) = std::env::var_os("LIBRARY_PATH") {
        dirs.extend(std::env::split_paths(&paths));
    }
    let flags = std::env::var("CARGO_ENCODED_RUSTFLAGS").unwrap_or_default();
    let mut flags = flags.split('\x1f');
    while let Some(flag) = flags.next() {
        let dir = match flag.strip_prefix("-L") {
            Some("") => flags.next().unwrap_or_default(),
            Some(rest) => rest,
            None => continue,
        };
        // `-L native=/path` and the like name a kind before the path.
        dirs.push(dir.rsplit_once('=').map_or(dir, |(_, path)| path).into());
    }
    dirs.iter().any(|dir| ["so", "a"].iter().any(|ext| dir.join(format!("lib{name}.{ext}")).exists()))
}
