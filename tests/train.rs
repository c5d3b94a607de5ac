//! `dtpipe train` end to end: synthetic HDF5 → preprocess → train, from flags and from a TOML
//! file; Ctrl-C saves a checkpoint; bad options are refused.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{dtpipe_err, dtpipe_ok, interrupt, lift_all, preprocess, s};

fn dataset(dir: &Path) -> std::path::PathBuf {
    let [ph, mh, mg] = lift_all(dir);
    let data = dir.join("data");
    preprocess(&[&ph, &mh, &mg], &data, &["--context", "1,3"]);
    data
}

/// The `step` of every row of a run's metrics.jsonl.
fn logged_steps(run: &Path) -> Vec<u64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

#[test]
fn train_from_a_toml_file_then_resume_with_more_steps() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let run = tmp.path().join("run");
    let config = tmp.path().join("tiny.toml");
    std::fs::write(
        &config,
        format!(
            "data = {:?}\nout = {:?}\nmethod = \"dt\"\ncontext = 3\npreset = \"tiny\"\n\
             steps = 12\nbatch = 16\nwarmup-steps = 4\nlog-every = 4\neval-every = 6\nthreads = 1\n",
            s(&data),
            s(&run)
        ),
    )
    .unwrap();
    let out = dtpipe_ok(&["train", "--config", s(&config)]);
    assert!(out.contains("step 12"), "{out}");
    let config_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config_json["model"]["context"], 3);
    assert_eq!(config_json["model"]["d_model"], 32);
    assert_eq!(config_json["train"]["batch"], 16);
    assert_eq!(config_json["data"]["obs_dim"], 19);
    // The target returns are the training episodes' percentiles, as the manifest has them for
    // the same split.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(
        config_json["target_returns"][95],
        manifest["returns"]["overall"]["percentiles"][95]
    );
    let steps = logged_steps(&run);
    assert_eq!(steps, vec![4, 6, 8, 12]);
    // Each row's samples per second names the machine that measured it.
    let metrics = dtpipe_core::read_metrics(&run).unwrap();
    assert_eq!(metrics.len(), 4);
    for row in &metrics {
        assert_eq!(
            row.machine.as_deref(),
            Some(dtpipe_core::machine::this_machine()),
            "step {}",
            row.step
        );
    }

    // Flags win over the file; --resume keeps the schedule and extends it.
    let out = dtpipe_ok(&["train", "--config", s(&config), "--resume", "--steps", "16"]);
    assert!(out.contains("step 16"), "{out}");
    let steps = logged_steps(&run);
    assert_eq!(steps, vec![4, 6, 8, 12, 16]);
    // --resume needs only --out; any other option that differs from the run's is refused.
    let out = dtpipe_ok(&["train", "--out", s(&run), "--resume", "--steps", "20"]);
    assert!(out.contains("step 20"), "{out}");
    for (flag, value) in [
        ("--lr", "0.01"),
        ("--batch", "8"),
        ("--context", "1"),
        ("--oversample", "ph=2"),
        ("--ema-decay", "0.9"),
    ] {
        let e = dtpipe_err(&["train", "--out", s(&run), "--resume", flag, value]);
        assert!(
            e.contains(&format!("{flag} {value} differs from the run's")),
            "{flag}: {e}"
        );
    }
    let e = dtpipe_err(&["train", "--out", s(&run), "--resume", "--preset", "small"]);
    assert!(e.contains("--preset small differs"), "{e}");
    let e = dtpipe_err(&["train", "--out", s(&run), "--resume", "--steps", "10"]);
    assert!(e.contains("cannot go back"), "{e}");
    // The same values as the run's are accepted.
    dtpipe_ok(&[
        "train",
        "--out",
        s(&run),
        "--resume",
        "--batch",
        "16",
        "--steps",
        "20",
    ]);
    assert_eq!(logged_steps(&run).last(), Some(&20));

    let shown = dtpipe_ok(&["inspect", s(&run)]);
    assert!(shown.contains("method     dt  (K = 3, head gmm"), "{shown}");
    assert!(shown.contains("step 20 of 20"), "{shown}");
}

#[test]
fn ctrl_c_saves_a_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let run = tmp.path().join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_dtpipe"))
        .args([
            "train",
            "--data",
            s(&data),
            "--out",
            s(&run),
            "--preset",
            "tiny",
            "--context",
            "3",
            "--steps",
            "1000000",
            "--batch",
            "8",
            "--log-every",
            "1",
            "--threads",
            "1",
        ])
        .env("DTPIPE_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    while !run.join("metrics.jsonl").exists()
        || std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count()
            < 2
    {
        assert!(Instant::now() < deadline, "training did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    interrupt(&child);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    assert!(run.join("checkpoints/last.safetensors").is_file());
    // It continues from where it stopped, with only --out (and a new length) given.
    let at: u64 = stderr
        .split("interrupted at step ")
        .nth(1)
        .and_then(|rest| rest.split(':').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no step in {stderr}"));
    let steps = (at + 2).to_string();
    let out = dtpipe_ok(&["train", "--out", s(&run), "--resume", "--steps", &steps]);
    assert!(out.contains(&format!("step {steps}")), "{out}");
}

#[test]
fn bad_train_options_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let run = tmp.path().join("run");

    let e = dtpipe_err(&[
        "train",
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--context",
        "20",
    ]);
    assert!(e.contains("no windows for context 20"), "{e}");

    let e = dtpipe_err(&["train", "--data", s(&data), "--out", s(&run), "--resume"]);
    assert!(e.contains("--resume") && e.contains(s(&run)), "{e}");

    let e = dtpipe_err(&[
        "train",
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--device",
        "tpu",
    ]);
    assert!(e.contains("--device tpu"), "{e}");

    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "contxt = 3\n").unwrap();
    let e = dtpipe_err(&[
        "train",
        "--config",
        s(&bad),
        "--data",
        s(&data),
        "--out",
        s(&run),
    ]);
    assert!(e.contains(s(&bad)) && e.contains("contxt"), "{e}");

    let e = dtpipe_err(&[
        "train",
        "--data",
        s(&tmp.path().join("nope")),
        "--out",
        s(&run),
    ]);
    assert!(e.contains("manifest.json"), "{e}");
    assert!(!run.exists(), "a refused run left {}", run.display());
}
