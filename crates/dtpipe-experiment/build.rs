//! Bakes libtorch's directory into the rpath of this crate's test binary (its only linked target), so they run without
//! LD_LIBRARY_PATH: `dtpipe-export`, whose `verify` feature (on wherever the workspace is built
//! together) links libtorch, is a dependency. torch-sys reports its directory to its direct
//! dependents only, so it comes from `LIBTORCH` (set by `.cargo/config.toml`).

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
}
