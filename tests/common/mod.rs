//! Helpers shared by the end-to-end tests: small generated robomimic files and the dtpipe binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use dtpipe_robomimic::synthetic::{self, SyntheticConfig, Tier};

/// Fails the test with what to run when the set-up's simulator venv is missing.
pub fn require_venv() {
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        venv.is_file(),
        "these tests need the simulator venv at {}: run `bash scripts/setup.sh` first",
        venv.display()
    );
}

pub fn dtpipe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dtpipe"))
        .args(args)
        .env("DTPIPE_LOG", "warn")
        .output()
        .expect("dtpipe runs")
}

/// Runs dtpipe and asserts success; returns stdout.
pub fn dtpipe_ok(args: &[&str]) -> String {
    let out = dtpipe(args);
    assert!(
        out.status.success(),
        "dtpipe {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs dtpipe and asserts a non-zero exit; returns stderr.
pub fn dtpipe_err(args: &[&str]) -> String {
    let out = dtpipe(args);
    assert!(!out.status.success(), "dtpipe {args:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Sends SIGINT (a terminal's Ctrl-C) to a running dtpipe.
pub fn interrupt(child: &std::process::Child) {
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success(), "kill -INT {} failed", child.id());
}

pub fn synth(dir: &Path, name: &str, tier: Tier, demos: usize, seed: u64) -> PathBuf {
    let path = dir.join(name);
    synthetic::write(&path, SyntheticConfig { tier, demos, seed }, false).expect("synthetic file");
    path
}

/// A small "All" set: ph, mh and mg files.
pub fn lift_all(dir: &Path) -> [PathBuf; 3] {
    [
        synth(dir, "ph.hdf5", Tier::Ph, 10, 1),
        synth(dir, "mh.hdf5", Tier::Mh, 12, 2),
        synth(dir, "mg.hdf5", Tier::Mg, 12, 3),
    ]
}

/// `dtpipe preprocess` of `inputs` into `out` with `extra` flags; returns stdout.
pub fn preprocess(inputs: &[&Path], out: &Path, extra: &[&str]) -> String {
    let mut args = vec!["preprocess", "--output", s(out)];
    for i in inputs {
        args.extend(["--input", s(i)]);
    }
    args.extend(extra);
    dtpipe_ok(&args)
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Every file under `dir`, relative, sorted.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}
