//! The evaluation loop's plumbing against real robosuite workers (needs the set-up's venv): with
//! several slots stepping at once, each slot's action must reach that slot's env (a random
//! agent's commanded position deltas are compared with how the end effector then moved), and
//! as-ready batching runs the same episodes as lockstep rounds, batched differently.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::Result;
use dtpipe_core::RewardSpec;
use dtpipe_envs::{EnvSetup, Info, Obs, WorkerConfig};
use dtpipe_eval::{Agent, Batching, EpisodeStart, EvalPlan, Fleet, FleetConfig, evaluate};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn venv_python() -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        path.is_file(),
        "these tests need the simulator venv at {}: run `bash scripts/setup.sh` first",
        path.display()
    );
    path
}

/// `workers` robosuite Lift workers.
fn lift_fleet(workers: usize) -> Fleet {
    let mut worker = WorkerConfig::new(venv_python());
    worker.timeout = Duration::from_secs(60);
    Fleet::start(FleetConfig {
        workers,
        worker,
        setup: EnvSetup::Task("lift".into()),
        faults: Default::default(),
    })
    .unwrap_or_else(|e| panic!("{e:#}"))
}

/// `episodes` episodes of `horizon` steps without a target return, no re-runs.
fn plan(episodes: usize, horizon: usize, seed: u64, batching: Batching) -> EvalPlan {
    EvalPlan {
        targets: vec![("none".into(), f32::NAN)],
        episodes,
        shard: None,
        horizon,
        seed,
        reward: RewardSpec::default(),
        max_retries: 0,
        batching,
    }
}

/// One decision: the eef position before the action, and the action.
type Decision = ([f64; 3], Vec<f64>);

/// Uniform random actions; remembers, per episode, each step's eef position and action.
#[derive(Default)]
struct RandomAgent {
    rng: Option<ChaCha8Rng>,
    slot_job: HashMap<usize, usize>,
    /// job → its decisions, in order.
    trace: HashMap<usize, Vec<Decision>>,
    batch_sizes: Vec<usize>,
}

fn eef(obs: &Obs) -> [f64; 3] {
    let p = &obs["robot0_eef_pos"];
    [p[0], p[1], p[2]]
}

impl Agent for RandomAgent {
    fn begin(&mut self, slot: usize, start: EpisodeStart, _obs: &Obs, _info: &Info) -> Result<()> {
        self.slot_job.insert(slot, start.job);
        self.trace.insert(start.job, Vec::new());
        Ok(())
    }

    fn act(&mut self, slots: &[usize], obs: &[&Obs]) -> Result<Vec<Vec<f64>>> {
        self.batch_sizes.push(slots.len());
        let rng = self.rng.get_or_insert_with(|| ChaCha8Rng::seed_from_u64(9));
        let mut out = Vec::new();
        for (slot, o) in slots.iter().zip(obs) {
            let mut a: Vec<f64> = (0..7).map(|_| rng.random_range(-1.0..1.0)).collect();
            a[3..6].fill(0.0); // no rotation: keeps the arm in a plain workspace
            let job = self.slot_job[slot];
            self.trace.get_mut(&job).unwrap().push((eef(o), a.clone()));
            out.push(a);
        }
        Ok(out)
    }

    fn observe(&mut self, _slot: usize, _reward: f32) -> Result<()> {
        Ok(())
    }

    fn rtg(&self, _slot: usize) -> Option<f32> {
        None
    }
}

#[test]
fn each_slot_steps_its_own_env_with_its_own_actions() {
    let fleet = lift_fleet(3);
    let plan = plan(5, 30, 1, Batching::Lockstep);
    let mut agent = RandomAgent::default();
    let stop = AtomicBool::new(false);
    let outcome =
        evaluate(&fleet, &mut agent, &plan, &stop, &mut |_| {}).unwrap_or_else(|e| panic!("{e:#}"));
    assert!(outcome.complete);
    assert_eq!(outcome.env_steps, 5 * 30);
    // Three slots: most rounds step several episodes in one batch.
    assert!(agent.batch_sizes.contains(&3), "{:?}", agent.batch_sizes);

    // Within each episode, the eef moves the way the previous action pushed it: OSC_POSE
    // position deltas. If a slot's action went to another slot's env, this would be noise.
    let (mut agree, mut total) = (0usize, 0usize);
    for trace in agent.trace.values() {
        assert_eq!(trace.len(), 30, "one recorded decision per step");
        for pair in trace.windows(2) {
            let ((before, action), (after, _)) = (&pair[0], &pair[1]);
            for d in 0..3 {
                if action[d].abs() > 0.3 {
                    total += 1;
                    agree += usize::from((after[d] - before[d]).signum() == action[d].signum());
                }
            }
        }
    }
    let share = agree as f64 / total as f64;
    eprintln!("eef moved with the action in {agree}/{total} cases");
    assert!(
        share > 0.8,
        "eef moved with the action in {agree}/{total} cases"
    );
}

/// One seeded decision: the eef position's bits before the action, and the action.
type SeededDecision = ([u64; 3], Vec<f64>);

/// Actions that depend only on the episode's seed, its step and what it observes: an agent
/// whose episodes are the same under any batching, so the two batchings' traces must be equal.
#[derive(Default)]
struct SeededAgent {
    slot_run: HashMap<usize, (usize, u64, usize)>,
    /// job → (eef position bits, action) per step.
    trace: HashMap<usize, Vec<SeededDecision>>,
    batch_sizes: Vec<usize>,
}

impl Agent for SeededAgent {
    fn begin(&mut self, slot: usize, start: EpisodeStart, _obs: &Obs, _info: &Info) -> Result<()> {
        self.slot_run.insert(slot, (start.job, start.seed, 0));
        self.trace.insert(start.job, Vec::new());
        Ok(())
    }

    fn act(&mut self, slots: &[usize], obs: &[&Obs]) -> Result<Vec<Vec<f64>>> {
        self.batch_sizes.push(slots.len());
        let mut out = Vec::new();
        for (slot, o) in slots.iter().zip(obs) {
            let (job, seed, step) = self.slot_run[slot];
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1000).wrapping_add(step as u64));
            let p = eef(o);
            let mut a: Vec<f64> = (0..7).map(|_| rng.random_range(-1.0..1.0)).collect();
            a[3..6].fill(0.0);
            a[2] = (a[2] + 4.0 * (1.0 - p[2])).clamp(-1.0, 1.0); // reacts to what it sees
            self.trace
                .get_mut(&job)
                .unwrap()
                .push((p.map(f64::to_bits), a.clone()));
            self.slot_run.insert(*slot, (job, seed, step + 1));
            out.push(a);
        }
        Ok(out)
    }

    fn observe(&mut self, _slot: usize, _reward: f32) -> Result<()> {
        Ok(())
    }

    fn rtg(&self, _slot: usize) -> Option<f32> {
        None
    }
}

#[test]
fn as_ready_batching_runs_the_episodes_of_lockstep_rounds() {
    let fleet = lift_fleet(3);
    let run = |batching| {
        let plan = plan(5, 25, 3, batching);
        let mut agent = SeededAgent::default();
        let stop = AtomicBool::new(false);
        let outcome = evaluate(&fleet, &mut agent, &plan, &stop, &mut |_| {})
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert!(outcome.complete);
        assert_eq!(outcome.env_steps, 5 * 25);
        (agent.trace, agent.batch_sizes, outcome.rows)
    };
    let (lockstep, lockstep_batches, lockstep_rows) = run(Batching::Lockstep);
    let (as_ready, as_ready_batches, as_ready_rows) = run(Batching::AsReady);
    assert_eq!(lockstep.len(), 5);
    for job in 0..5 {
        assert_eq!(lockstep[&job].len(), 25);
        assert_eq!(
            as_ready[&job], lockstep[&job],
            "episode {job} differs between the batchings"
        );
    }
    assert_eq!(as_ready_rows, lockstep_rows);
    // The two did batch differently: lockstep rounds hold every live episode; as-ready
    // acts for whichever replies came in, mostly one at a time.
    let mean = |b: &[usize]| b.iter().sum::<usize>() as f64 / b.len() as f64;
    eprintln!(
        "mean batch: lockstep {:.2} ({} calls), as-ready {:.2} ({} calls)",
        mean(&lockstep_batches),
        lockstep_batches.len(),
        mean(&as_ready_batches),
        as_ready_batches.len()
    );
    assert!(lockstep_batches.contains(&3), "{lockstep_batches:?}");
    assert!(
        mean(&as_ready_batches) < mean(&lockstep_batches),
        "as-ready {as_ready_batches:?} vs lockstep {lockstep_batches:?}"
    );
}
