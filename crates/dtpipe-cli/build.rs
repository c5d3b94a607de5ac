//! Bakes libtorch's directory into the rpath of the `dtpipe` binary and its tests, so they run
//! without LD_LIBRARY_PATH. torch-sys reports the directory it linked as `DEP_TCH_LIBTORCH_LIB`.

fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
