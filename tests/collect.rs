//! `dtpipe collect` end to end against the real robosuite worker (needs the set-up's venv):
//! scripted demos written in robomimic's layout, read back, preprocessed and replayed.

mod common;

use std::collections::BTreeSet;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::sync::Mutex;

use common::{dtpipe, dtpipe_err, dtpipe_ok, s};
use dtpipe_robomimic::RobomimicFile;
use dtpipe_train::data::{DataPlan, EpisodeFilter, Loader};

/// Each collect starts simulator processes (~750 MB, seconds each): one test at a time.
static SIM: Mutex<()> = Mutex::new(());

fn keys(file: &RobomimicFile, demo: &str) -> Vec<String> {
    file.obs_keys(demo)
        .unwrap()
        .into_iter()
        .map(|(k, _)| k)
        .collect()
}

fn set(file: &RobomimicFile, mask: &str) -> BTreeSet<String> {
    file.masks()[mask].iter().cloned().collect()
}

/// Negates one recorded action, so the step no longer reproduces the recorded next state.
fn tamper(path: &Path, demo: &str, step: usize) {
    let file = hdf5::File::open_rw(path).unwrap();
    let ds = file.dataset(&format!("data/{demo}/actions")).unwrap();
    let mut actions = ds.read_2d::<f64>().unwrap();
    for d in 0..3 {
        actions[[step, d]] = if actions[[step, d]] > 0.0 { -1.0 } else { 1.0 };
    }
    ds.write(&actions).unwrap();
}

/// The share of K = 1 training rows the loader serves whose previous action is non-zero.
fn prev_action_nonzero_share(ds: &Path) -> f64 {
    let m = dtpipe_dataset::Manifest::load(ds).unwrap();
    let plan = DataPlan::new(ds, &m, 1, EpisodeFilter::All, &Default::default()).unwrap();
    let loader = Loader::start(std::sync::Arc::new(plan), 16, 64, 2, 0, 0).unwrap();
    let (s, a, d) = (m.obs_dim, m.action_dim, m.token_dim);
    let (mut nonzero, mut rows) = (0, 0);
    for _ in 0..8 {
        let batch = loader.next_batch().unwrap();
        for token in batch.tokens.chunks(d) {
            nonzero += usize::from(token[s..s + a].iter().any(|&x| x != 0.0));
            rows += 1;
        }
    }
    nonzero as f64 / rows as f64
}

#[test]
fn ph_lift_collects_reads_preprocesses_and_replays() {
    common::require_venv();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lift_ph.hdf5");
    let args = [
        "collect",
        "--task",
        "lift",
        "--tier",
        "ph",
        "--episodes",
        "3",
        "--horizon",
        "100",
        "--workers",
        "2",
        "--seed",
        "5",
        "--output",
        s(&out),
    ];
    let stdout = dtpipe_ok(&args);
    assert!(stdout.contains("3 lift ph demos, 3 successful"), "{stdout}");
    let leftovers: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    let file = RobomimicFile::open(&out).unwrap();
    assert_eq!(file.demo_names(), ["demo_0", "demo_1", "demo_2"]);
    let env_args: serde_json::Value = serde_json::from_str(file.env_args()).unwrap();
    assert_eq!(env_args["env_name"], "Lift");
    assert_eq!(env_args["type"], 1);
    let kwargs = &env_args["env_kwargs"];
    assert_eq!(kwargs["control_freq"], 20);
    assert_eq!(kwargs["ignore_done"], true);
    assert_eq!(
        kwargs["controller_configs"]["body_parts"]["right"]["type"],
        "OSC_POSE"
    );
    let mut total = 0;
    for demo in file.demo_names() {
        let k = keys(&file, demo);
        assert!(k.contains(&"object".to_owned()) && k.contains(&"robot0_joint_pos_cos".to_owned()));
        assert!(!k.iter().any(|k| k.contains("proprio")));
        let arrays = file.read_demo(demo, &k).unwrap();
        let rec = file.read_record(demo).unwrap();
        total += arrays.len;
        // Success, then SUCCESS_TAIL more steps; dones: success steps and the last.
        let first = arrays
            .rewards
            .iter()
            .position(|&r| r >= 1.0)
            .expect("a ph demo succeeds");
        assert_eq!(arrays.len, first + 6, "{demo}");
        assert!(arrays.dones[first] && *arrays.dones.last().unwrap());
        assert!(arrays.dones[..first].iter().all(|d| !d));
        assert!(arrays.rewards.iter().all(|&r| r == 0.0 || r == 1.0));
        assert_eq!(rec.states.dim(), (arrays.len, 32));
        assert!(rec.model_file.starts_with("<mujoco") && rec.model_file.len() > 20_000);
        // next_obs[t] is obs[t + 1].
        for (key, obs) in &rec.obs {
            let next = &rec.next_obs.iter().find(|(k, _)| k == key).unwrap().1;
            assert_eq!(obs.row(1), next.row(0), "{demo} {key}");
        }
    }
    assert_eq!(file.total(), Some(total as u64));
    // Seeds differ per demo: each start (and Lift's cube size, so the model) differs.
    let x0 = file.read_record("demo_0").unwrap();
    let x1 = file.read_record("demo_1").unwrap();
    assert_ne!(x0.states.row(0), x1.states.row(0));
    assert_eq!(
        &set(&file, "train") | &set(&file, "valid"),
        file.demo_names().iter().cloned().collect()
    );
    assert_eq!(set(&file, "valid").len(), 1);

    // The preprocess reader takes it.
    let ds = dir.path().join("ds");
    let stdout = dtpipe_ok(&[
        "preprocess",
        "--input",
        s(&out),
        "--output",
        s(&ds),
        "--context",
        "1,3",
    ]);
    assert!(stdout.contains("3 episodes (3 successful)"), "{stdout}");
    // K = 1 batches (what bc-action and DT-1 train on) carry the previous action under the
    // default `episode` rule, and never under `window`.
    assert!(prev_action_nonzero_share(&ds) > 0.9);
    let ds_window = dir.path().join("ds-window");
    dtpipe_ok(&[
        "preprocess",
        "--input",
        s(&out),
        "--output",
        s(&ds_window),
        "--context",
        "1",
        "--prev-action",
        "window",
    ]);
    assert_eq!(prev_action_nonzero_share(&ds_window), 0.0);

    // Same seed, same demos.
    let again = dir.path().join("again.hdf5");
    let mut args2 = args.to_vec();
    *args2.last_mut().unwrap() = s(&again);
    args2[10] = "1"; // one worker: the result does not depend on who ran what
    dtpipe_ok(&args2);
    let other = RobomimicFile::open(&again).unwrap();
    for demo in file.demo_names() {
        assert_eq!(
            file.read_record(demo).unwrap().actions,
            other.read_record(demo).unwrap().actions
        );
    }
    drop(other);
    // An existing output is refused.
    assert!(dtpipe_err(&args).contains("--overwrite"));

    // The replay reproduces every step...
    let stdout = dtpipe_ok(&["collect", "--replay", s(&out)]);
    assert!(stdout.contains("every step within tolerance"), "{stdout}");
    assert!(stdout.contains(&format!("{total} steps")), "{stdout}");
    // ...bit for bit, since collection steps in the sim the stored model XML compiles to.
    assert!(
        stdout.contains(&format!("{total} of {total} steps replay exactly")),
        "{stdout}"
    );
    // ...and catches a step whose action does not produce the recorded next state.
    tamper(&again, "demo_1", 10);
    let err = dtpipe(&["collect", "--replay", s(&again)]);
    assert!(!err.status.success());
    let text = String::from_utf8_lossy(&err.stdout);
    assert!(text.contains("over tolerance: demo_1 step 10"), "{text}");
    assert!(String::from_utf8_lossy(&err.stderr).contains("do not replay within tolerance"));
}

#[test]
fn mh_masks_and_mg_fixed_length_rollouts() {
    common::require_venv();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let mh = dir.path().join("mh.hdf5");
    dtpipe_ok(&[
        "collect",
        "--task",
        "lift",
        "--tier",
        "mh",
        "--episodes",
        "6",
        "--workers",
        "2",
        "--output",
        s(&mh),
    ]);
    let file = RobomimicFile::open(&mh).unwrap();
    let all: BTreeSet<String> = file.demo_names().iter().cloned().collect();
    assert_eq!(all.len(), 6);
    let (b, o, w) = (
        set(&file, "better"),
        set(&file, "okay"),
        set(&file, "worse"),
    );
    assert_eq!(&(&b | &o) | &w, all);
    assert!(b.is_disjoint(&o) && o.is_disjoint(&w) && b.is_disjoint(&w));
    for (level, demos) in [("better", &b), ("okay", &o), ("worse", &w)] {
        let one = set(&file, &format!("{level}_operator_1"));
        let two = set(&file, &format!("{level}_operator_2"));
        assert!(one.is_disjoint(&two) && !one.is_empty() && !two.is_empty());
        assert_eq!(&(&one | &two), demos);
    }
    assert_eq!(set(&file, "okay_better"), &o | &b);
    assert_eq!(set(&file, "worse_okay"), &w | &o);
    assert_eq!(set(&file, "worse_better"), &w | &b);
    assert_eq!(&set(&file, "train") | &set(&file, "valid"), all);
    assert!(set(&file, "train").is_disjoint(&set(&file, "valid")));
    for demo in file.demo_names() {
        let a = file.read_demo(demo, &keys(&file, demo)).unwrap();
        assert!(a.rewards.contains(&1.0), "every mh demo succeeds");
    }

    let mg = dir.path().join("mg.hdf5");
    dtpipe_ok(&[
        "collect",
        "--task",
        "lift",
        "--tier",
        "mg",
        "--episodes",
        "2",
        "--horizon",
        "25",
        "--workers",
        "1",
        "--output",
        s(&mg),
    ]);
    let file = RobomimicFile::open(&mg).unwrap();
    for demo in file.demo_names() {
        let a = file.read_demo(demo, &keys(&file, demo)).unwrap();
        assert_eq!(a.len, 25, "mg rollouts have exactly the horizon");
        assert!(*a.dones.last().unwrap());
    }
    assert_eq!(file.masks().keys().collect::<Vec<_>>(), ["train", "valid"]);
}

/// A collection killed midway keeps its finished parts; the same command then collects only the
/// rest, and the file equals one collected straight through.
#[test]
fn an_interrupted_collection_continues_from_its_finished_parts() {
    common::require_venv();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        let mut a: Vec<String> = [
            "collect",
            "--task",
            "lift",
            "--tier",
            "mg",
            "--episodes",
            "5",
            "--workers",
            "1",
            "--seed",
            "3",
            "--part-episodes",
            "2",
            "--output",
        ]
        .map(String::from)
        .to_vec();
        a.push(s(out).to_owned());
        a
    };
    let straight = dir.path().join("straight.hdf5");
    let stdout = dtpipe_ok(
        &args(&straight)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(!stdout.contains("earlier run"), "{stdout}");

    let resumed = dir.path().join("resumed.hdf5");
    let parts = dir.path().join(".resumed.hdf5.parts");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_dtpipe"))
        .args(args(&resumed))
        .env("DTPIPE_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    // Stop it once its first part (demos 0 and 1 of 150 steps each) is in place.
    while !parts.join("part-00000.hdf5").exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before its first part"
        );
        assert!(started.elapsed().as_secs() < 300, "no part finished");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // The whole group (dtpipe and its env workers), as a crash or an OOM kill would: SIGKILL,
    // since a process started in the background with SIGINT ignored would not see a Ctrl-C.
    let status = std::process::Command::new("kill")
        .args(["-KILL", "--", &format!("-{}", child.id())])
        .status()
        .unwrap();
    assert!(status.success());
    assert!(!child.wait().unwrap().success());
    assert!(
        !resumed.exists(),
        "an interrupted collection leaves no output"
    );
    assert!(
        !parts.join("part-00002.hdf5").exists(),
        "stopped too late to test resuming"
    );

    let stdout = dtpipe_ok(
        &args(&resumed)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(
        stdout.contains("5 lift mg demos") && stdout.contains("of them from the finished parts"),
        "{stdout}"
    );
    assert!(
        !parts.exists(),
        "the parts are removed once the file is whole"
    );
    let (a, b) = (
        RobomimicFile::open(&straight).unwrap(),
        RobomimicFile::open(&resumed).unwrap(),
    );
    assert_eq!(a.demo_names(), b.demo_names());
    assert_eq!(a.demo_names().len(), 5);
    assert_eq!(a.masks(), b.masks());
    assert_eq!(a.env_args(), b.env_args());
    assert_eq!(a.total(), b.total());
    for demo in a.demo_names() {
        let (x, y) = (a.read_record(demo).unwrap(), b.read_record(demo).unwrap());
        assert_eq!(x.actions, y.actions, "{demo}");
        assert_eq!(x.states, y.states, "{demo}");
        assert_eq!(x.rewards, y.rewards, "{demo}");
        assert_eq!(x.dones, y.dones, "{demo}");
        assert_eq!(x.obs, y.obs, "{demo}");
        assert_eq!(x.next_obs, y.next_obs, "{demo}");
        assert_eq!(x.model_file, y.model_file, "{demo}");
    }
}

/// Can's grasp and carry are contact-heavy: the steps where a sim rebuilt from the stored XML
/// diverged from the one a reset built, before collection stepped in the rebuilt one.
#[test]
fn a_can_demo_replays_exactly() {
    common::require_venv();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("can_ph.hdf5");
    dtpipe_ok(&[
        "collect",
        "--task",
        "can",
        "--tier",
        "ph",
        "--episodes",
        "1",
        "--workers",
        "1",
        "--seed",
        "3",
        "--output",
        s(&out),
    ]);
    let file = RobomimicFile::open(&out).unwrap();
    let steps = file
        .read_demo("demo_0", &keys(&file, "demo_0"))
        .unwrap()
        .len;
    assert!(
        steps > 50,
        "a Can demo grasps, carries and places ({steps} steps)"
    );
    let stdout = dtpipe_ok(&["collect", "--replay", s(&out), "--workers", "1"]);
    assert!(
        stdout.contains(&format!("{steps} of {steps} steps replay exactly")),
        "{stdout}"
    );
}

#[test]
fn a_missing_python_is_a_clear_error() {
    let err = dtpipe_err(&[
        "collect",
        "--task",
        "lift",
        "--tier",
        "ph",
        "--episodes",
        "1",
        "--output",
        "/nonexistent/x.hdf5",
        "--python",
        "/nonexistent/bin/python",
    ]);
    assert!(err.contains("scripts/setup.sh"), "{err}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_dtpipe"))
        .args([
            "collect",
            "--task",
            "lift",
            "--tier",
            "ph",
            "--output",
            "/nonexistent/x.hdf5",
        ])
        .env("DTPIPE_PYTHON", "/nonexistent/python3")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("DTPIPE_PYTHON") && err.contains("scripts/setup.sh"),
        "{err}"
    );
}

/// Evaluation steps with the lean reply (`Worker::step_observed`: obs, reward, success and done,
/// the floats as raw float64), collection records the full one. Driven by a collected demo's
/// actions from its first state, the evaluation path observes exactly what the file recorded:
/// the obs the policy was trained on, bit for bit, and the same rewards.
#[test]
fn evaluation_steps_observe_what_collect_recorded() {
    common::require_venv();
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lift_ph.hdf5");
    dtpipe_ok(&[
        "collect",
        "--task",
        "lift",
        "--tier",
        "ph",
        "--episodes",
        "1",
        "--horizon",
        "100",
        "--workers",
        "1",
        "--seed",
        "9",
        "--output",
        s(&out),
    ]);
    let file = RobomimicFile::open(&out).unwrap();
    let rec = file.read_record("demo_0").unwrap();
    let env_args: serde_json::Value = serde_json::from_str(file.env_args()).unwrap();

    let python = dtpipe_envs::find_python(None).unwrap();
    let mut worker = dtpipe_envs::Worker::spawn(&dtpipe_envs::WorkerConfig::new(python)).unwrap();
    worker
        .make(&dtpipe_envs::EnvSetup::EnvArgs(env_args))
        .unwrap();
    let first = rec.states.row(0).to_vec();
    worker
        .reset_to(&dtpipe_envs::ResetTo {
            state: &first,
            model_xml: Some(&rec.model_file),
            initial_state: Some(&first),
            gripper_action: Some(&[0.0]),
        })
        .unwrap();
    let steps = rec.actions.nrows();
    assert!(steps > 10, "{steps}");
    for t in 0..steps {
        let action = rec.actions.row(t).to_vec();
        let step = worker.step_observed(&action).unwrap();
        assert_eq!(step.reward, rec.rewards[t], "step {t}");
        assert_eq!(step.success, rec.rewards[t] >= 1.0, "step {t}");
        assert_eq!(step.obs.len(), rec.next_obs.len());
        for (key, recorded) in &rec.next_obs {
            let seen = &step.obs[key];
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(seen),
                bits(&recorded.row(t).to_vec()),
                "next_obs/{key} at step {t}"
            );
        }
    }
    worker.close();
}
