//! Bad input: every case exits non-zero with an error naming the file, demo and key, and leaves
//! nothing at the output path.

mod common;

use std::path::{Path, PathBuf};

use common::{dtpipe_err, dtpipe_ok, s, synth};
use dtpipe_robomimic::synthetic::Tier;
use ndarray::{Array1, Array2};

/// A fresh small Lift-like file to break.
fn good(dir: &Path, name: &str) -> PathBuf {
    synth(dir, name, Tier::Ph, 3, 5)
}

fn edit(path: &Path, f: impl FnOnce(&hdf5::File)) {
    let file = hdf5::File::open_rw(path).unwrap();
    f(&file);
    file.close().unwrap();
}

fn replace_2d(file: &hdf5::File, group: &str, key: &str, data: Array2<f64>) {
    let g = file.group(group).unwrap();
    g.unlink(key).unwrap();
    g.new_dataset_builder()
        .with_data(&data)
        .create(key)
        .unwrap();
}

/// Runs preprocess on `inputs`, expects failure mentioning every `needle`, and checks that
/// nothing was left at or beside the output path.
fn fails_cleanly(dir: &Path, inputs: &[&Path], needles: &[&str]) -> String {
    let out = dir.join("out");
    let mut args = vec!["preprocess", "--output", s(&out), "--context", "1,3"];
    for i in inputs {
        args.extend(["--input", s(i)]);
    }
    let err = dtpipe_err(&args);
    for needle in needles {
        assert!(
            err.contains(needle),
            "error should mention `{needle}`:\n{err}"
        );
    }
    assert!(!out.exists(), "output left behind");
    let partial: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(
        partial.is_empty(),
        "partial output left behind: {partial:?}"
    );
    err
}

#[test]
fn not_hdf5_and_truncated_files() {
    let tmp = tempfile::tempdir().unwrap();
    let text = tmp.path().join("notes.hdf5");
    std::fs::write(&text, "these are not demonstrations").unwrap();
    fails_cleanly(
        tmp.path(),
        &[&text],
        &["notes.hdf5", "not a readable HDF5 file"],
    );

    let path = good(tmp.path(), "cut.hdf5");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    fails_cleanly(tmp.path(), &[&path], &["cut.hdf5"]);

    fails_cleanly(
        tmp.path(),
        &[&tmp.path().join("missing.hdf5")],
        &["missing.hdf5", "no such file"],
    );
}

#[test]
fn missing_data_group() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("empty.hdf5");
    hdf5::File::create(&path)
        .unwrap()
        .create_group("other")
        .unwrap();
    fails_cleanly(tmp.path(), &[&path], &["empty.hdf5", "`data`"]);
}

#[test]
fn missing_obs_key() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "f.hdf5");
    edit(&path, |f| {
        f.group("data/demo_1/obs")
            .unwrap()
            .unlink("object")
            .unwrap()
    });
    fails_cleanly(
        tmp.path(),
        &[&path],
        &["f.hdf5", "demo_1", "obs/object", "missing observation key"],
    );
}

#[test]
fn wrong_rank_and_wrong_length() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "rank.hdf5");
    edit(&path, |f| {
        let g = f.group("data/demo_2/obs").unwrap();
        g.unlink("robot0_eef_pos").unwrap();
        g.new_dataset_builder()
            .with_data(&Array1::<f64>::zeros(5))
            .create("robot0_eef_pos")
            .unwrap();
    });
    fails_cleanly(
        tmp.path(),
        &[&path],
        &["rank.hdf5", "demo_2", "obs/robot0_eef_pos", "rank 1"],
    );

    let path = good(tmp.path(), "len.hdf5");
    edit(&path, |f| {
        replace_2d(
            f,
            "data/demo_0/obs",
            "robot0_gripper_qpos",
            Array2::zeros((2, 2)),
        )
    });
    fails_cleanly(
        tmp.path(),
        &[&path],
        &["len.hdf5", "demo_0", "obs/robot0_gripper_qpos", "2 steps"],
    );

    let path = good(tmp.path(), "rewards.hdf5");
    edit(&path, |f| {
        let g = f.group("data/demo_0").unwrap();
        g.unlink("rewards").unwrap();
        g.new_dataset_builder()
            .with_data(&Array1::<f64>::zeros(1))
            .create("rewards")
            .unwrap();
    });
    fails_cleanly(tmp.path(), &[&path], &["rewards.hdf5", "demo_0", "rewards"]);
}

#[test]
fn non_finite_values() {
    for (name, value) in [("nan.hdf5", f64::NAN), ("inf.hdf5", f64::INFINITY)] {
        let tmp = tempfile::tempdir().unwrap();
        let path = good(tmp.path(), name);
        edit(&path, |f| {
            let ds = f.dataset("data/demo_1/obs/object").unwrap();
            let mut data = ds.read_2d::<f64>().unwrap();
            data[[3, 4]] = value;
            replace_2d(f, "data/demo_1/obs", "object", data);
        });
        fails_cleanly(
            tmp.path(),
            &[&path],
            &[name, "demo_1", "obs/object", "non-finite", "step 3, dim 4"],
        );
    }
}

#[test]
fn actions_outside_the_unit_box() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "act.hdf5");
    edit(&path, |f| {
        let mut data = f
            .dataset("data/demo_2/actions")
            .unwrap()
            .read_2d::<f64>()
            .unwrap();
        data[[1, 6]] = 1.5;
        replace_2d(f, "data/demo_2", "actions", data);
    });
    fails_cleanly(
        tmp.path(),
        &[&path],
        &["act.hdf5", "demo_2", "actions", "outside [-1, 1]"],
    );
}

#[test]
fn empty_demo() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "empty_demo.hdf5");
    edit(&path, |f| {
        replace_2d(f, "data/demo_0", "actions", Array2::zeros((0, 7)))
    });
    fails_cleanly(
        tmp.path(),
        &[&path],
        &["empty_demo.hdf5", "demo_0", "empty demo"],
    );
}

#[test]
fn inputs_that_disagree_on_dims() {
    let tmp = tempfile::tempdir().unwrap();
    let a = good(tmp.path(), "a.hdf5");
    let b = good(tmp.path(), "b.hdf5");
    edit(&b, |f| {
        for demo in ["demo_0", "demo_1", "demo_2"] {
            let len = f.dataset(&format!("data/{demo}/actions")).unwrap().shape()[0];
            replace_2d(
                f,
                &format!("data/{demo}/obs"),
                "object",
                Array2::zeros((len, 14)),
            );
        }
    });
    fails_cleanly(
        tmp.path(),
        &[&a, &b],
        &["b.hdf5", "obs/object", "14-dim here but 10-dim", "a.hdf5"],
    );

    let c = good(tmp.path(), "c.hdf5");
    edit(&c, |f| {
        for demo in ["demo_0", "demo_1", "demo_2"] {
            let len = f.dataset(&format!("data/{demo}/actions")).unwrap().shape()[0];
            replace_2d(
                f,
                &format!("data/{demo}"),
                "actions",
                Array2::zeros((len, 6)),
            );
        }
    });
    fails_cleanly(
        tmp.path(),
        &[&a, &c],
        &["c.hdf5", "actions", "6-dim here but 7-dim"],
    );
}

#[test]
fn an_existing_output_is_refused_and_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "f.hdf5");
    let out = tmp.path().join("mine");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("precious.txt"), "keep me").unwrap();
    let err = dtpipe_err(&["preprocess", "--input", s(&path), "--output", s(&out)]);
    assert!(
        err.contains("already exists") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("precious.txt")).unwrap(),
        "keep me"
    );

    // A failing --overwrite run keeps the old output too.
    let bad = tmp.path().join("bad.hdf5");
    std::fs::write(&bad, "nope").unwrap();
    dtpipe_err(&[
        "preprocess",
        "--input",
        s(&bad),
        "--output",
        s(&out),
        "--overwrite",
    ]);
    assert_eq!(
        std::fs::read_to_string(out.join("precious.txt")).unwrap(),
        "keep me"
    );
}

#[test]
fn synth_refuses_an_existing_file_and_replaces_it_only_with_overwrite() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ph.hdf5");
    std::fs::write(&out, "keep me").unwrap();
    let args = [
        "synth",
        "--tier",
        "ph",
        "--demos",
        "2",
        "--seed",
        "1",
        "--output",
        s(&out),
    ];
    let err = dtpipe_err(&args);
    assert!(
        err.contains("already exists") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep me");
    dtpipe_ok(&[&args[..], &["--overwrite"]].concat());
    assert!(dtpipe_robomimic::RobomimicFile::open(&out).is_ok());
}

#[test]
fn unknown_filter_key_and_repeated_tags() {
    let tmp = tempfile::tempdir().unwrap();
    let path = good(tmp.path(), "f.hdf5");
    let out = tmp.path().join("o");
    let err = dtpipe_err(&[
        "preprocess",
        "--input",
        s(&path),
        "--output",
        s(&out),
        "--filter-key",
        "nope",
    ]);
    assert!(
        err.contains("f.hdf5") && err.contains("mask/nope") && err.contains("train"),
        "{err}"
    );
    let err = dtpipe_err(&[
        "preprocess",
        "--input",
        &format!("x={}", s(&path)),
        "--input",
        &format!("x={}", s(&path)),
        "--output",
        s(&out),
    ]);
    assert!(err.contains("`x`"), "{err}");
    assert!(!out.exists());
    // And the good file itself is fine.
    dtpipe_ok(&[
        "preprocess",
        "--input",
        s(&path),
        "--output",
        s(&out),
        "--context",
        "1",
    ]);
}
