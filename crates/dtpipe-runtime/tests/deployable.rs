//! The runtime is what a deployment builds: its normal dependency tree (default features) holds
//! no libtorch, HDF5, Python binding, Parquet or trainer, only tract, serde and the shared
//! contract crate (with thiserror and serde below it).

use std::process::Command;

#[test]
fn the_runtime_links_no_libtorch_hdf5_or_python() {
    let workspace = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "--offline",
            "-p",
            "dtpipe-runtime",
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .current_dir(workspace)
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tree = String::from_utf8_lossy(&out.stdout);
    let crates: Vec<&str> = tree
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(crates.contains(&"tract-onnx"), "{tree}");
    assert!(crates.contains(&"dtpipe-core"), "{tree}");
    for banned in [
        "tch",
        "torch-sys",
        "hdf5",
        "hdf5-metno",
        "hdf5-metno-sys",
        "pyo3",
        "parquet",
        "arrow",
        "dtpipe-train",
        "dtpipe-dataset",
        "dtpipe-robomimic",
        "dtpipe-envs",
    ] {
        assert!(
            !crates.contains(&banned),
            "dtpipe-runtime depends on {banned}:\n{tree}"
        );
    }
}
