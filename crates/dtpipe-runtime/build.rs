//! Only with the `bench-tch` feature (the latency bench's tch reference, which links libtorch):
//! bakes libtorch's directory into the benches' rpath so they run without LD_LIBRARY_PATH.
//! torch-sys reports it to its direct dependents only, so it comes from `LIBTORCH` (set by
//! `.cargo/config.toml`). Without the feature this does nothing.

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if std::env::var_os("CARGO_FEATURE_BENCH_TCH").is_none() {
        return;
    }
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg-benches=-Wl,-rpath,{dir}/lib");
    }
}
