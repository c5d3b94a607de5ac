//! `dtpipe export-onnx` end to end: a tiny trained run → an ONNX file that the runtime
//! (`dtpipe-runtime`) loads and acts with; bad runs, checkpoints and opsets are refused with a
//! message naming what is wrong, and leave no file behind.

mod common;

use std::path::{Path, PathBuf};

use common::{dtpipe_err, dtpipe_ok, s, synth};
use dtpipe_robomimic::synthetic::Tier;
use dtpipe_runtime::{ActionSelection, EpisodeOptions, HeadKind, Policy, TargetReturn};

/// A synthetic PH file → windows for K = 3 → a tiny DT trained for a few steps (with a `best`
/// and a `last` checkpoint).
fn tiny_run(dir: &Path) -> PathBuf {
    tiny_run_with_rule(dir, "episode")
}

/// [`tiny_run`] on windows built under the token rule `rule`.
fn tiny_run_with_rule(dir: &Path, rule: &str) -> PathBuf {
    let ph = synth(dir, "ph.hdf5", Tier::Ph, 6, 4);
    let data = dir.join("data");
    dtpipe_ok(&[
        "preprocess",
        "--input",
        s(&ph),
        "--output",
        s(&data),
        "--context",
        "3",
        "--prev-action",
        rule,
    ]);
    let run = dir.join("run");
    dtpipe_ok(&[
        "train",
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--method",
        "dt",
        "--context",
        "3",
        "--preset",
        "tiny",
        "--steps",
        "6",
        "--batch",
        "16",
        "--warmup-steps",
        "2",
        "--eval-every",
        "3",
        "--checkpoint-every",
        "3",
        "--threads",
        "1",
    ]);
    run
}

/// The token rule chosen at preprocess reaches the policy through the run config, and the
/// runtime follows the one it finds.
#[test]
fn the_window_rule_travels_from_the_dataset_to_the_runtime() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_run_with_rule(tmp.path(), "window");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["data"]["prev_action"], "window");
    let output = tmp.path().join("policy.onnx");
    dtpipe_ok(&["export-onnx", "--run", s(&run), "--output", s(&output)]);
    let policy = Policy::load(&output).unwrap();
    assert_eq!(
        policy.meta().prev_action,
        dtpipe_runtime::PrevActionRule::Window
    );
    let mut ep = policy.episode(EpisodeOptions::default()).unwrap();
    for t in 0..5 {
        let obs: Vec<f32> = (0..policy.meta().obs_dim)
            .map(|i| (i + t) as f32 * 0.01)
            .collect();
        policy.act(&mut ep, &obs).unwrap();
    }
    // A full context's oldest token carries no previous action under this rule.
    let a = policy.meta().action_dim;
    assert!(ep.model_input().prev_action[..a].iter().all(|&x| x == 0.0));
    assert!(
        ep.model_input().prev_action[a..2 * a]
            .iter()
            .any(|&x| x != 0.0)
    );
}

/// The directory's entries, names only, sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn an_exported_run_loads_in_the_runtime_and_acts() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_run(tmp.path());
    let out_dir = tmp.path().join("exported");
    std::fs::create_dir(&out_dir).unwrap();
    let output = out_dir.join("policy.onnx");
    let stdout = dtpipe_ok(&["export-onnx", "--run", s(&run), "--output", s(&output)]);
    assert!(stdout.contains("gmm head, K = 3"), "{stdout}");
    assert!(stdout.contains("verified: tract matches tch"), "{stdout}");
    assert!(stdout.contains("best.safetensors"), "{stdout}");
    assert_eq!(
        entries(&out_dir),
        vec!["policy.onnx"],
        "only the policy is left"
    );

    let policy = Policy::load(&output).unwrap();
    let meta = policy.meta();
    assert_eq!(meta.head, HeadKind::Gmm);
    assert_eq!((meta.context, meta.obs_dim, meta.action_dim), (3, 19, 7));
    assert_eq!(meta.method.name(), "dt");
    assert_eq!(meta.target_returns.len(), 101);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        meta.target_returns[95],
        config["target_returns"][95].as_f64().unwrap() as f32
    );
    // The token rule travels from the manifest through the run config into the policy.
    assert_eq!(config["data"]["prev_action"], "episode");
    assert_eq!(meta.prev_action.name(), "episode");

    let opts = |seed| EpisodeOptions {
        target: TargetReturn::Percentile(90),
        selection: ActionSelection::Sample,
        seed,
    };
    let obs = |t: usize| -> Vec<f32> { (0..19).map(|i| ((t + i) as f32 * 0.2).sin()).collect() };
    let mut episode = policy.episode(opts(1)).unwrap();
    let mut again = policy.episode(opts(1)).unwrap();
    for t in 0..5 {
        let action = policy.act(&mut episode, &obs(t)).unwrap();
        assert_eq!(action.len(), 7);
        assert!(
            action.iter().all(|v| v.is_finite() && v.abs() <= 1.0),
            "{action:?}"
        );
        assert_eq!(
            policy.act(&mut again, &obs(t)).unwrap(),
            action,
            "same seed, same action"
        );
        episode.observe_reward(1.0).unwrap();
        again.observe_reward(1.0).unwrap();
    }
    assert_eq!(episode.len(), 3);
    let mut batch = vec![
        policy.episode(opts(2)).unwrap(),
        policy.episode(opts(3)).unwrap(),
    ];
    let actions = policy
        .act_batch(&mut batch, &[obs(0).as_slice(), obs(1).as_slice()])
        .unwrap();
    assert_eq!(actions.len(), 2);

    // A second export over the first is refused without --overwrite, and with it, from the
    // other checkpoint, replaces it.
    let before = std::fs::read(&output).unwrap();
    let again = ["export-onnx", "--run", s(&run), "--checkpoint", "last"];
    let e = dtpipe_err(&[&again[..], &["--output", s(&output)]].concat());
    assert!(e.contains("already exists (pass --overwrite"), "{e}");
    assert_eq!(std::fs::read(&output).unwrap(), before);
    let stdout = dtpipe_ok(
        &[
            &again[..],
            &["--output", s(&output), "--opset", "20", "--overwrite"],
        ]
        .concat(),
    );
    assert!(stdout.contains("last.safetensors"), "{stdout}");
    assert_ne!(std::fs::read(&output).unwrap(), before);
    assert_eq!(Policy::load(&output).unwrap().meta().opset, 20);
    assert_eq!(entries(&out_dir), vec!["policy.onnx"]);
}

#[test]
fn bad_runs_and_checkpoints_are_refused_and_leave_no_file() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_run(tmp.path());
    let out_dir = tmp.path().join("exported");
    std::fs::create_dir(&out_dir).unwrap();
    let output = out_dir.join("policy.onnx");

    let missing_run = tmp.path().join("no-such-run");
    let e = dtpipe_err(&[
        "export-onnx",
        "--run",
        s(&missing_run),
        "--output",
        s(&output),
    ]);
    assert!(
        e.contains(s(&missing_run.join("config.json"))),
        "the message names the missing file: {e}"
    );

    let missing_ckpt = tmp.path().join("nowhere/step-7.safetensors");
    let e = dtpipe_err(&[
        "export-onnx",
        "--run",
        s(&run),
        "--checkpoint",
        s(&missing_ckpt),
        "--output",
        s(&output),
    ]);
    assert!(
        e.contains("cannot read checkpoint") && e.contains(s(&missing_ckpt)),
        "{e}"
    );

    // Not a safetensors file.
    let junk = tmp.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let e = dtpipe_err(&[
        "export-onnx",
        "--run",
        s(&run),
        "--checkpoint",
        s(&junk),
        "--output",
        s(&output),
    ]);
    assert!(
        e.contains(s(&junk)) && e.contains("not a safetensors file"),
        "{e}"
    );

    let e = dtpipe_err(&[
        "export-onnx",
        "--run",
        s(&run),
        "--output",
        s(&output),
        "--opset",
        "16",
    ]);
    assert!(e.contains("opset 16 is not supported"), "{e}");
    assert!(entries(&out_dir).is_empty(), "{:?}", entries(&out_dir));

    // A refused export leaves an existing file as it was.
    std::fs::write(&output, b"an older policy").unwrap();
    dtpipe_err(&[
        "export-onnx",
        "--run",
        s(&run),
        "--checkpoint",
        s(&missing_ckpt),
        "--output",
        s(&output),
        "--overwrite",
    ]);
    assert_eq!(std::fs::read(&output).unwrap(), b"an older policy");
    assert_eq!(entries(&out_dir), vec!["policy.onnx"]);
}
