//! `dtpipe eval` end to end against real robosuite (needs the set-up's venv): a tiny collected
//! Lift dataset → preprocess → a few training steps → export-onnx → eval, then the report's
//! structure, counts and RTG bookkeeping, the checks that refuse bad requests, and Ctrl-C.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use common::{dtpipe_err, dtpipe_ok, interrupt, s};
use serde_json::Value;

/// Each evaluation starts simulator processes (~750 MB, seconds each): one test at a time.
static SIM: Mutex<()> = Mutex::new(());

/// collect (Lift ph 3 + mg 2) → preprocess (K = 1 and 3) → train (4 steps) → export, once per test
/// binary. Returns the directory and the policy file.
fn policy() -> &'static (tempfile::TempDir, PathBuf) {
    static POLICY: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    POLICY.get_or_init(|| {
        common::require_venv();
        let tmp = tempfile::tempdir().unwrap();
        let d = |name: &str| tmp.path().join(name);
        for (tier, n) in [("ph", "3"), ("mg", "2")] {
            let file = d(&format!("{tier}.hdf5"));
            dtpipe_ok(&[
                "collect",
                "--task",
                "lift",
                "--tier",
                tier,
                "--episodes",
                n,
                "--output",
                s(&file),
                "--seed",
                "11",
                "--horizon",
                "150",
            ]);
        }
        let ph = format!("ph={}", s(&d("ph.hdf5")));
        let mg = format!("mg={}", s(&d("mg.hdf5")));
        dtpipe_ok(&[
            "preprocess",
            "--input",
            &ph,
            "--input",
            &mg,
            "--output",
            s(&d("data")),
            "--context",
            "1,3",
        ]);
        let onnx = train_tiny_and_export(tmp.path(), "policy", &["--context", "3"], 4);
        (tmp, onnx)
    })
}

/// Trains a `tiny` policy on `dir/data` for `steps` steps (plus `method`'s flags) into
/// `dir/run-NAME` and exports it to `dir/NAME.onnx`.
fn train_tiny_and_export(dir: &Path, name: &str, method: &[&str], steps: usize) -> PathBuf {
    let (data, run) = (dir.join("data"), dir.join(format!("run-{name}")));
    let (steps, warmup) = (steps.to_string(), (steps / 2).to_string());
    let mut args = vec!["train", "--data", s(&data), "--out", s(&run)];
    args.extend_from_slice(method);
    args.extend([
        "--preset",
        "tiny",
        "--steps",
        &steps,
        "--batch",
        "16",
        "--warmup-steps",
        &warmup,
        "--eval-every",
        &steps,
        "--threads",
        "1",
    ]);
    dtpipe_ok(&args);
    let onnx = dir.join(format!("{name}.onnx"));
    dtpipe_ok(&["export-onnx", "--run", s(&run), "--output", s(&onnx)]);
    onnx
}

fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_trained_policy_is_evaluated_in_robosuite_and_reported() {
    let (dir, onnx) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let report_path = dir.path().join("reports/lift.json");
    let out = dtpipe_ok(&[
        "eval",
        "--policy",
        s(onnx),
        "--task",
        "lift",
        "--episodes",
        "3",
        "--workers",
        "2",
        "--horizon",
        "25",
        "--seed",
        "3",
        "--report",
        s(&report_path),
    ]);
    // The console table: one line for the target, the throughput line, the report's path.
    assert!(
        out.contains("p95") && out.contains("/3 ") && out.contains("env steps"),
        "{out}"
    );
    let r = read(&report_path);
    assert_eq!(r["format"], "dtpipe-eval-report");
    assert_eq!(r["complete"], true);
    assert_eq!(r["task"], "lift");
    assert_eq!(r["agent"]["kind"], "policy");
    assert_eq!(r["agent"]["selection"], "sample");
    assert_eq!(r["agent"]["threads"], 2, "--policy-threads defaults to 2");
    // The env was rebuilt from the first source's recorded env_args.
    assert_eq!(r["env_source"], "ph");
    assert_eq!(r["env_args"]["env_name"], "Lift");
    assert_eq!(r["policy"]["context"], 3);
    assert_eq!(r["policy"]["env_args"]["ph"]["env_name"], "Lift");
    let results = r["results"].as_array().unwrap();
    assert_eq!(results.len(), 1);
    let res = &results[0];
    assert_eq!(res["target"], "p95");
    let target = res["target_rtg"].as_f64().unwrap();
    assert_eq!(target, r["policy"]["target_returns"][95].as_f64().unwrap());
    assert_eq!(
        (res["requested"].as_u64(), res["finished"].as_u64()),
        (Some(3), Some(3))
    );
    let rows = res["episodes"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    let mut steps = 0;
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["episode"], i);
        assert!(row["seed"].as_u64().unwrap() >= 1 << 31, "{row}");
        let n = row["steps"].as_u64().unwrap();
        let success = row["success"].as_bool().unwrap();
        assert!((1..=25).contains(&n) && (success || n == 25), "{row}");
        steps += n;
        // The RTG was decremented by exactly the shaped rewards.
        let ret = row["return"].as_f64().unwrap();
        assert_eq!(row["target_rtg"].as_f64().unwrap(), target);
        assert!(
            (row["final_rtg"].as_f64().unwrap() - (target - ret)).abs() < 1e-3,
            "{row}"
        );
        if success {
            assert_eq!(ret, 500.0 - n as f64);
        } else {
            assert_eq!(ret, 0.0);
        }
    }
    let t = &r["throughput"];
    assert_eq!(t["env_steps"].as_u64(), Some(steps));
    assert!(t["policy_ms_per_step"].as_f64().unwrap() > 0.0);
    assert_eq!(r["faults"]["retries"], 0);
    let [lo, hi] = [0, 1].map(|i| res["success_ci95"][i].as_f64().unwrap());
    let rate = res["success_rate"].as_f64().unwrap();
    assert!(lo <= rate && rate <= hi && hi > lo, "{res}");

    // An existing report is not replaced without --overwrite.
    let before = std::fs::read(&report_path).unwrap();
    let err = dtpipe_err(&[
        "eval",
        "--policy",
        s(onnx),
        "--episodes",
        "1",
        "--report",
        s(&report_path),
    ]);
    assert!(
        err.contains("--overwrite") && err.contains(s(&report_path)),
        "{err}"
    );
    assert_eq!(std::fs::read(&report_path).unwrap(), before);
}

#[test]
fn a_sweep_writes_one_result_per_target_and_a_figure() {
    let (dir, onnx) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let report_path = dir.path().join("sweep.json");
    dtpipe_ok(&[
        "eval",
        "--policy",
        s(onnx),
        "--episodes",
        "2",
        "--workers",
        "2",
        "--horizon",
        "8",
        "--sweep-rtg",
        "p0:p100:3",
        "--mode",
        "--policy-threads",
        "1",
        "--report",
        s(&report_path),
    ]);
    let r = read(&report_path);
    assert_eq!(r["agent"]["selection"], "mode");
    assert_eq!(r["agent"]["threads"], 1);
    let results = r["results"].as_array().unwrap();
    let targets: Vec<&str> = results
        .iter()
        .map(|x| x["target"].as_str().unwrap())
        .collect();
    assert_eq!(targets, ["p0", "p50", "p100"]);
    // Every target runs on the same env seeds.
    let seeds = |x: &Value| -> Vec<u64> {
        x["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["seed"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(seeds(&results[0]), seeds(&results[2]));
    let png = std::fs::read(dir.path().join("sweep.png")).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");
}

/// A behaviour-cloning policy reads no return: it is run once, its target reported as `none`
/// with no RTG, and a target sweep is refused rather than run the same episodes again.
#[test]
fn a_policy_trained_without_returns_is_reported_without_a_target() {
    let (dir, _) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let d = |name: &str| dir.path().join(name);
    let onnx = train_tiny_and_export(dir.path(), "bc", &["--method", "bc"], 2);
    let report_path = d("bc.json");
    let out = dtpipe_ok(&[
        "eval",
        "--policy",
        s(&onnx),
        "--episodes",
        "2",
        "--workers",
        "2",
        "--horizon",
        "6",
        "--report",
        s(&report_path),
    ]);
    assert!(out.contains("none") && !out.contains("p95"), "{out}");
    let r = read(&report_path);
    assert_eq!(r["policy"]["method"], "bc");
    let results = r["results"].as_array().unwrap();
    assert_eq!(results.len(), 1);
    assert_eq!(results[0]["target"], "none");
    assert!(results[0]["target_rtg"].is_null(), "{}", results[0]);
    for row in results[0]["episodes"].as_array().unwrap() {
        assert!(
            row["target_rtg"].is_null() && row["final_rtg"].is_null(),
            "{row}"
        );
    }
    let sweep = d("bc-sweep.json");
    let err = dtpipe_err(&[
        "eval",
        "--policy",
        s(&onnx),
        "--sweep-rtg",
        "p0:p100:3",
        "--report",
        s(&sweep),
    ]);
    assert!(
        err.contains("without returns") && err.contains("3 times"),
        "{err}"
    );
    assert!(!sweep.exists());
}

#[test]
fn mismatched_tasks_unknown_sources_and_bad_targets_are_refused() {
    let (dir, onnx) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let report = dir.path().join("refused.json");
    let err = dtpipe_err(&[
        "eval",
        "--policy",
        s(onnx),
        "--task",
        "can",
        "--report",
        s(&report),
    ]);
    assert!(err.contains("--task can") && err.contains("lift"), "{err}");
    let err = dtpipe_err(&[
        "eval",
        "--policy",
        s(onnx),
        "--env-source",
        "mh",
        "--report",
        s(&report),
    ]);
    assert!(
        err.contains("no source `mh`") && err.contains("ph, mg"),
        "{err}"
    );
    let err = dtpipe_err(&[
        "eval",
        "--policy",
        s(onnx),
        "--target-rtg",
        "p120",
        "--report",
        s(&report),
    ]);
    assert!(err.contains("p120"), "{err}");
    let err = dtpipe_err(&["eval", "--scripted", "--report", s(&report)]);
    assert!(err.contains("--task"), "{err}");
    let missing = dir.path().join("nope.onnx");
    let err = dtpipe_err(&["eval", "--policy", s(&missing), "--report", s(&report)]);
    assert!(err.contains(s(&missing)), "{err}");
    assert!(!report.exists(), "a refused evaluation wrote a report");
}

#[test]
fn ctrl_c_writes_a_partial_report() {
    let (dir, onnx) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let report_path = dir.path().join("partial.json");
    let child = Command::new(env!("CARGO_BIN_EXE_dtpipe"))
        .args([
            "eval",
            "--policy",
            s(onnx),
            "--episodes",
            "400",
            "--workers",
            "2",
            "--report",
            s(&report_path),
        ])
        .env("DTPIPE_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Long enough for the workers to start and some episodes to run on most machines; the
    // report must be a valid partial one whenever the interrupt lands.
    std::thread::sleep(Duration::from_secs(20));
    interrupt(&child);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("partial report"), "{stderr}");
    let r = read(&report_path);
    assert_eq!(r["complete"], false);
    let res = &r["results"][0];
    assert_eq!(res["requested"], 400);
    let finished = res["finished"].as_u64().unwrap();
    assert!(finished < 400);
    assert_eq!(res["episodes"].as_array().unwrap().len() as u64, finished);
}

/// Shards of an evaluation (`--episodes-range`) merge (`--merge`) into exactly the report one
/// run of all the episodes writes, but for the throughput; shards of other evaluations, gaps
/// and overlaps are refused.
#[test]
fn shards_merge_into_the_report_of_one_run() {
    let (dir, onnx) = policy();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let d = |name: &str| dir.path().join("shards").join(name);
    let eval = |report: &Path, workers: &str, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--policy",
            s(onnx),
            "--episodes",
            "5",
            "--workers",
            workers,
            "--horizon",
            "20",
            "--seed",
            "4",
            "--report",
            s(report),
        ];
        args.extend_from_slice(extra);
        dtpipe_ok(&args);
    };
    eval(&d("whole.json"), "2", &[]);
    // Uneven shards, on other worker counts than the whole run's.
    eval(&d("a.json"), "1", &["--episodes-range", "0:2"]);
    eval(&d("b.json"), "2", &["--episodes-range", "2:5"]);
    let a = read(&d("a.json"));
    let here = dtpipe_core::machine::this_machine();
    assert_eq!(a["throughput"]["machines"], serde_json::json!([here]));
    // As if shard b had run on another node: the merged report names both machines.
    let mut b = read(&d("b.json"));
    b["throughput"]["machines"] = serde_json::json!(["Another CPU, 64 CPUs"]);
    std::fs::write(d("b.json"), serde_json::to_string_pretty(&b).unwrap()).unwrap();
    assert_eq!(a["episodes_range"], serde_json::json!([0, 2]));
    assert_eq!(a["episodes_total"], 5);
    assert_eq!(a["results"][0]["requested"], 2);
    dtpipe_ok(&[
        "eval",
        "--merge",
        s(&d("b.json")),
        s(&d("a.json")),
        "--report",
        s(&d("merged.json")),
    ]);
    let whole = read(&d("whole.json"));
    let merged = read(&d("merged.json"));
    for key in whole.as_object().unwrap().keys() {
        if !["throughput", "workers", "agent", "policy"].contains(&key.as_str()) {
            assert_eq!(merged[key], whole[key], "{key}");
        }
    }
    assert!(merged.get("episodes_range").is_none());
    assert_eq!(merged["workers"], 3);
    let both: std::collections::BTreeSet<&str> = ["Another CPU, 64 CPUs", here].into();
    assert_eq!(merged["throughput"]["machines"], serde_json::json!(both));
    // Batching as-ready runs the same episodes as the lockstep default.
    eval(&d("as-ready.json"), "2", &["--batching", "as-ready"]);
    assert_eq!(read(&d("as-ready.json"))["results"], whole["results"]);
    let steps = |r: &Value| r["throughput"]["env_steps"].as_u64().unwrap();
    assert_eq!(steps(&merged), steps(&a) + steps(&read(&d("b.json"))));
    assert_eq!(steps(&merged), steps(&whole));

    // Refused: a gap, an overlap, a shard of another seed.
    let e = dtpipe_err(&[
        "eval",
        "--merge",
        s(&d("b.json")),
        "--report",
        s(&d("x.json")),
    ]);
    assert!(e.contains("episodes 0..2 are in no shard"), "{e}");
    let e = dtpipe_err(&[
        "eval",
        "--merge",
        s(&d("a.json")),
        s(&d("b.json")),
        s(&d("whole.json")),
        "--report",
        s(&d("x.json")),
    ]);
    assert!(
        e.contains("not a shard of the same evaluation") && e.contains("episodes_total"),
        "{e}"
    );
    dtpipe_ok(&[
        "eval",
        "--policy",
        s(onnx),
        "--episodes",
        "5",
        "--workers",
        "2",
        "--horizon",
        "20",
        "--seed",
        "5",
        "--episodes-range",
        "2:5",
        "--report",
        s(&d("c.json")),
    ]);
    let e = dtpipe_err(&[
        "eval",
        "--merge",
        s(&d("a.json")),
        s(&d("c.json")),
        "--report",
        s(&d("x.json")),
    ]);
    assert!(e.contains("its seed differ"), "{e}");
    assert!(!d("x.json").exists());
    let e = dtpipe_err(&[
        "eval",
        "--policy",
        s(onnx),
        "--episodes",
        "5",
        "--episodes-range",
        "3:7",
        "--report",
        s(&d("x.json")),
    ]);
    assert!(e.contains("goes past --episodes 5"), "{e}");
}
