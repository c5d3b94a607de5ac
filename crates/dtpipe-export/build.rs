//! Bakes libtorch's directory into the rpath of whatever this crate links (its tests, which
//! compare the export with the trainer's tch model through the `verify` feature), so they run
//! without LD_LIBRARY_PATH. Without `verify` the library never links libtorch. Cargo passes torch-sys's `DEP_TCH_LIBTORCH_LIB` only to normal dependents, so for
//! this dev-dependency the directory comes from `LIBTORCH` (set by `.cargo/config.toml`).

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").ok().or_else(|| {
        std::env::var("LIBTORCH")
            .ok()
            .map(|dir| format!("{dir}/lib"))
    });
    if let Some(lib) = lib {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
