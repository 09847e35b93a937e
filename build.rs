//! Links the system LAPACK and BLAS that Clarabel's semidefinite cone calls (its `sdp` feature
//! declares the routines but ships no implementation). On Debian: `apt-get install liblapack-dev`.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let target_os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let found = ["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"]
        .iter()
        .any(|dir| std::path::Path::new(dir).join("liblapack.so").exists() || std::path::Path::new(dir).join("liblapack.a").exists());
    if target_os == "linux" && !found {
        println!(
            "cargo:warning=liblapack not found: the robust beam step (Clarabel's PSD cone) needs LAPACK and BLAS; on Debian/Ubuntu run `apt-get install liblapack-dev`"
        );
    }
    println!("cargo:rustc-link-lib=lapack");
    println!("cargo:rustc-link-lib=blas");
}
