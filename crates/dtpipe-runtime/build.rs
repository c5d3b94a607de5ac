//! Bakes libtorch's directory into the rpath of this crate's tests and benches, so they run
//! without LD_LIBRARY_PATH: their policies are built by `dtpipe-export`, whose `verify` feature
//! (on wherever the workspace is built together) links libtorch, and the latency bench's
//! `bench-tch` reference links it directly. The library itself never links libtorch. torch-sys
//! reports its directory to its direct dependents only, so it comes from `LIBTORCH` (set by
//! `.cargo/config.toml`); an rpath that a binary does not use costs nothing.

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg-tests=-Wl,-rpath,{dir}/lib");
        println!("cargo:rustc-link-arg-benches=-Wl,-rpath,{dir}/lib");
    }
}
