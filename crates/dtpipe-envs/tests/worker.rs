//! The bridge against the real Python worker: protocol round trip, a scripted episode, and
//! recovery from crashed, killed, hung and garbage-writing workers.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use dtpipe_envs::collect::{self, Tier};
use dtpipe_envs::controllers::Task;
use dtpipe_envs::{
    Attempt, EnvSetup, PoolConfig, ResetTo, Worker, WorkerConfig, WorkerError, WorkerPool,
};

/// The set-up's venv Python; a clear failure when it is missing.
fn venv_python() -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        path.is_file(),
        "these tests need the simulator venv at {}: run `bash scripts/setup.sh` first",
        path.display()
    );
    path
}

fn config(timeout: Duration) -> WorkerConfig {
    WorkerConfig {
        timeout,
        ..WorkerConfig::new(venv_python())
    }
}

#[test]
fn protocol_round_trip_and_a_scripted_lift_episode() {
    let mut w = Worker::spawn(&config(Duration::from_secs(60))).unwrap();
    assert_eq!(w.ping().unwrap(), 2);
    // An op needing an env before make is an error answer, not a fault.
    let err = w.get_state().unwrap_err();
    assert!(
        matches!(&err, WorkerError::Remote { message, .. } if message.contains("make")),
        "{err}"
    );
    assert!(!w.is_broken());

    let made = w.make(&EnvSetup::Task("lift".into())).unwrap();
    assert_eq!((made.action_dim, made.state_dim), (7, 32));
    assert_eq!(made.obs_keys["object"], 10);
    assert!(!made.obs_keys.contains_key("robot0_proprio-state"));
    // env_args keep the worker's key order and content.
    let args = w.env_args().unwrap();
    assert_eq!(args, made.env_args);
    let text = serde_json::to_string(&args).unwrap();
    assert!(
        text.starts_with(r#"{"env_name":"Lift","env_version":"#),
        "{text}"
    );
    assert_eq!(args["type"], serde_json::json!(1));
    assert!(!text.contains("seed"));

    let a = w.reset(7).unwrap();
    let b = w.reset(7).unwrap();
    assert_eq!(a.state, b.state);
    assert_eq!(a.model_xml, b.model_xml);
    assert_eq!(w.model_xml().unwrap(), a.model_xml);
    let info = w.info().unwrap();
    assert_eq!(info.env_name, "Lift");
    assert_eq!(info.gripper_speed, 0.2);
    assert!(info.object_slice("cube_pos").is_some());

    let step = w.step(&[0.1, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0]).unwrap();
    assert_eq!(step.state.len(), 32);
    assert!(!step.success);
    assert_eq!(w.get_state().unwrap(), step.state);
    assert_eq!(step.gripper_action.len(), 2);
    // reset_to the first state and the same step again: the same next state.
    w.reset_to(&ResetTo {
        state: &a.state,
        initial_state: Some(&a.state),
        gripper_action: Some(&[0.0]),
        ..Default::default()
    })
    .unwrap();
    let again = w.step(&[0.1, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0]).unwrap();
    let diff = again.state[1..]
        .iter()
        .zip(&step.state[1..])
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(diff < 1e-6, "replayed step differs by {diff}");
    // The evaluation's lean replies: the same obs as the full ones, bit for bit.
    let obs = w.reset_observed(7).unwrap();
    assert_eq!(obs, a.obs);
    let observed = w
        .step_observed(&[0.1, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0])
        .unwrap();
    assert_eq!(w.get_state().unwrap(), step.state);
    assert_eq!(observed.obs, step.obs);
    assert_eq!(
        (observed.reward, observed.success, observed.done),
        (step.reward, step.success, step.done)
    );
    // A bad request is answered and the worker keeps serving.
    let err = w.step(&[0.0; 3]).unwrap_err();
    assert!(matches!(err, WorkerError::Remote { .. }), "{err}");

    // The ported ph controller lifts the cube.
    let spec = &collect::plan(Task::Lift, Tier::Ph, 1, Some(120)).unwrap()[0];
    let ep = collect::rollout(&mut w, spec, 11).unwrap();
    let s = ep
        .first_success
        .expect("ph lifts the cube within 120 steps");
    assert_eq!(ep.len, s + 1 + collect::SUCCESS_TAIL);
    assert_eq!(ep.states.len(), ep.len * 32);
    assert_eq!(*ep.dones.last().unwrap(), 1);
    assert!(ep.actions.iter().all(|a| a.abs() <= 1.0));
    assert_eq!(ep.rewards[s], 1.0);

    assert_eq!(w.close().and_then(|s| s.code()), Some(0));
}

/// Runs `steps` zero-action steps from seed `job` and returns the final state.
fn short_episode(w: &mut Worker, job: usize) -> anyhow::Result<Vec<f64>> {
    w.reset(job as u64)?;
    let mut state = Vec::new();
    for _ in 0..3 {
        state = w.step(&[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0])?.state;
    }
    Ok(state)
}

#[test]
fn crashed_killed_and_hung_workers_are_restarted_and_their_episodes_rerun() {
    let pool = WorkerPool::start(PoolConfig {
        workers: 1,
        worker: config(Duration::from_secs(3)),
        setup: EnvSetup::Task("lift".into()),
        max_retries: 2,
    })
    .unwrap();
    let episode = |w: &mut Worker, at: Attempt| -> anyhow::Result<(usize, Vec<f64>)> {
        if at.retry == 0 {
            match at.job {
                // Crash mid-episode: after the reset, before the steps.
                0 => {
                    w.reset(0)?;
                    w.crash()?;
                }
                // Killed from outside mid-episode.
                1 => {
                    w.reset(1)?;
                    let status = std::process::Command::new("kill")
                        .args(["-9", &w.pid().to_string()])
                        .status()?;
                    assert!(status.success());
                }
                // Hangs: the request times out.
                2 => {
                    let start = Instant::now();
                    let err = w.hang().unwrap_err();
                    assert!(matches!(err, WorkerError::Timeout { .. }), "{err}");
                    assert!(start.elapsed() < Duration::from_secs(10));
                    return Err(err.into());
                }
                _ => {}
            }
        }
        Ok((at.retry, short_episode(w, at.job)?))
    };
    let mut results = Vec::new();
    pool.run(4, episode, |job, value| {
        results.push((job, value));
        Ok(())
    })
    .unwrap();
    assert_eq!(pool.stats().retries, 3);
    assert_eq!(pool.stats().restarts, 3);
    let jobs: Vec<usize> = results.iter().map(|(j, _)| *j).collect();
    assert_eq!(jobs, [0, 1, 2, 3], "results come in job order");
    let retries: Vec<usize> = results.iter().map(|(_, (r, _))| *r).collect();
    assert_eq!(retries, [1, 1, 1, 0]);
    // A re-run episode is the episode: the same as running it on a healthy worker.
    let mut again = Vec::new();
    pool.run(
        3,
        |w, at| short_episode(w, at.job),
        |_, s| {
            again.push(s);
            Ok(())
        },
    )
    .unwrap();
    for (job, state) in again.iter().enumerate() {
        assert_eq!(
            &results[job].1.1, state,
            "episode {job} differs after its re-run"
        );
    }

    // A job that always fails stops the run after its retries instead of looping.
    let err = pool
        .run(
            2,
            |w, _| -> anyhow::Result<()> { Err(w.crash().unwrap_err().into()) },
            |_, _| Ok(()),
        )
        .unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("failed 3 times") && text.contains("exit code 3"),
        "{text}"
    );
    pool.close();
}

/// A shell script standing in for the worker's Python: runs `body`, then idles.
fn fake_worker(dir: &std::path::Path, name: &str, body: &str) -> PathBuf {
    let script = dir.join(name);
    std::fs::write(&script, format!("#!/bin/sh\n{body}\nsleep 30\n")).unwrap();
    std::process::Command::new("chmod")
        .arg("+x")
        .arg(&script)
        .status()
        .unwrap();
    script
}

#[test]
fn a_garbage_writing_worker_is_reported_with_its_stderr() {
    let dir = tempfile::tempdir().unwrap();
    for (name, body) in [
        // Text where frames should be: the "length" is absurd.
        ("text", "printf 'this is not a frame'"),
        // A well-framed payload that is not JSON.
        ("framed", r"printf '\005\000\000\000hello'"),
    ] {
        let script = fake_worker(
            dir.path(),
            name,
            &format!("echo 'junk worker starting' >&2\n{body}"),
        );
        let start = Instant::now();
        let err = Worker::spawn(&WorkerConfig::new(script.clone()))
            .err()
            .unwrap();
        let text = format!("{err:#}");
        assert!(text.contains("garbage"), "{text}");
        assert!(
            text.contains("junk worker starting"),
            "stderr tail missing: {text}"
        );
        assert!(text.contains("scripts/setup.sh"), "{text}");
        assert!(start.elapsed() < Duration::from_secs(10));
        let err = WorkerPool::start(PoolConfig {
            workers: 1,
            worker: WorkerConfig::new(script),
            setup: EnvSetup::Task("lift".into()),
            max_retries: 1,
        })
        .err()
        .unwrap();
        assert!(format!("{err:#}").contains("garbage"));
    }
    // A Python that is not there at all.
    let err = Worker::spawn(&WorkerConfig::new(dir.path().join("missing")))
        .err()
        .unwrap();
    assert!(format!("{err:#}").contains("scripts/setup.sh"));
}

#[test]
fn a_worker_of_another_protocol_version_is_refused_with_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    // Answers the first ping as a protocol-1 worker does.
    let script = fake_worker(
        dir.path(),
        "old-worker",
        r#"printf '\030\000\000\000{"ok":true,"protocol":1}'"#,
    );
    let err = Worker::spawn(&WorkerConfig::new(script)).err().unwrap();
    let text = format!("{err:#}");
    assert!(
        text.contains("speaks env protocol 1; this dtpipe speaks 2"),
        "{text}"
    );
    assert!(text.contains("scripts/setup.sh"), "{text}");
}
