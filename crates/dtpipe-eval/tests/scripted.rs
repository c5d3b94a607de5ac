//! The evaluation loop against real robosuite workers (needs the set-up's venv), with the
//! scripted agent: episodes end at success, rows are pure functions of their seeds, and a
//! crashed or hung worker is replaced and its episode re-run to the same result.

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use dtpipe_envs::controllers::Task;
use dtpipe_eval::{AgentSpec, EvalOptions, FaultKind, FaultPlan, InjectedFault, Report, eval_seed};

/// Each evaluation starts simulator processes (~750 MB, seconds each): one test at a time.
static SIM: Mutex<()> = Mutex::new(());

fn venv_python() -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        path.is_file(),
        "these tests need the simulator venv at {}: run `bash scripts/setup.sh` first",
        path.display()
    );
    path
}

fn options(episodes: usize, faults: Vec<InjectedFault>) -> EvalOptions {
    EvalOptions {
        python: venv_python(),
        workers: 2,
        episodes,
        shard: None,
        horizon: 120,
        seed: 5,
        task: Some(Task::Lift),
        worker_timeout: Duration::from_secs(8),
        max_retries: 2,
        policy_threads: 1,
        batching: Default::default(),
        faults: FaultPlan::new(faults),
    }
}

fn scripted() -> AgentSpec {
    AgentSpec::Scripted {
        task: Task::Lift,
        skill: "ph".into(),
    }
}

fn run(opts: &EvalOptions) -> Report {
    let stop = AtomicBool::new(false);
    dtpipe_eval::run(&scripted(), opts, &stop, &mut |_| {}).unwrap_or_else(|e| panic!("{e:#}"))
}

#[test]
fn scripted_lift_succeeds_and_faulty_workers_rerun_episodes_to_the_same_result() {
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let clean = run(&options(3, vec![]));
    assert!(clean.complete);
    assert_eq!(clean.agent.kind, "scripted");
    assert_eq!(clean.task, "lift");
    assert_eq!(clean.env_args["env_name"], "Lift");
    let r = &clean.results[0];
    assert_eq!((r.requested, r.finished), (3, 3));
    // The proficient controller lifts the cube in ~40 steps; every episode ends at success.
    assert_eq!(r.successes, 3, "{:?}", r.episodes);
    for (i, row) in r.episodes.iter().enumerate() {
        assert_eq!(row.episode, i);
        assert_eq!(row.seed, eval_seed(5, i));
        assert!(row.steps < 120, "{row:?}");
        // Semi-sparse reward: the whole return is the bonus 500 − success step.
        assert_eq!(row.episode_return, 500.0 - row.steps as f32);
        assert_eq!(
            (row.target_rtg, row.final_rtg, row.retries),
            (None, None, 0)
        );
    }
    let steps: usize = r.episodes.iter().map(|e| e.steps).sum();
    assert_eq!(clean.throughput.env_steps, steps as u64);
    assert_eq!(clean.faults.retries, 0);

    // Episode 1's worker crashes before its 5th step and episode 2's hangs before its 3rd:
    // both are re-run on fresh workers and end exactly as without faults.
    let faulty = run(&options(
        3,
        vec![
            InjectedFault {
                job: 1,
                step: 4,
                kind: FaultKind::Crash,
            },
            InjectedFault {
                job: 2,
                step: 2,
                kind: FaultKind::Hang,
            },
        ],
    ));
    assert!(faulty.complete);
    assert_eq!(faulty.faults.retries, 2);
    assert_eq!(faulty.faults.restarts, 2);
    let rows = &faulty.results[0].episodes;
    assert_eq!(
        rows.iter().map(|r| r.retries).collect::<Vec<_>>(),
        vec![0, 1, 1]
    );
    for (a, b) in rows.iter().zip(&r.episodes) {
        assert_eq!(
            (a.seed, a.success, a.steps, a.episode_return),
            (b.seed, b.success, b.steps, b.episode_return)
        );
    }
    // The table names what happened.
    let table = faulty.table();
    assert!(
        table.contains("3/3") && table.contains("2 episode re-runs"),
        "{table}"
    );
}

#[test]
fn an_episode_out_of_retries_fails_the_evaluation_with_the_worker_error() {
    let _sim = SIM.lock().unwrap_or_else(|e| e.into_inner());
    let crash = |step| InjectedFault {
        job: 0,
        step,
        kind: FaultKind::Crash,
    };
    // Each fault fires once: three at the same step break the first run and both re-runs.
    let opts = EvalOptions {
        workers: 1,
        ..options(1, vec![crash(1), crash(1), crash(1)])
    };
    let stop = AtomicBool::new(false);
    let err = dtpipe_eval::run(&scripted(), &opts, &stop, &mut |_| {}).unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("failed 3 times") && text.contains("exited"),
        "{text}"
    );
}
