//! Planning and running the episodes of a robomimic-style collection: the quality tiers,
//! episode seeds, the episode loop and the filter-key masks. Writing files is the caller's job.
//!
//! **Seeds.** Every collection episode's env seed lies in `[0, 2^31)`; evaluation uses seeds
//! from [`EVAL_SEED_START`] = 2^31 up, so a policy is never evaluated on a start it was
//! trained on. Episode `job`'s attempt `a` (ph/mh discard failed attempts) gets
//! `(h(seed, tier) + 64·job + a) mod 2^31`, with `h` a 64-bit mix of `--seed` and the tier
//! reduced mod 2^31: distinct for every episode and attempt of one file (up to 2^25 episodes,
//! 64 attempts each). The controller's own randomness is seeded from a mix of the env seed,
//! so an episode is a pure function of its seed, whichever worker ran it and however often it
//! was re-run after a worker fault.

use std::collections::BTreeMap;

use anyhow::{Result, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::controllers::{self, MG_HORIZON, MG_LEVELS, MH_LEVELS, Skill, Task};
use crate::worker::{Obs, Worker};

/// The first seed evaluation may use; every collection seed is below it.
pub const EVAL_SEED_START: u64 = 1 << 31;
/// Attempts per ph/mh demo before giving up (each attempt's seed must stay distinct).
pub const MAX_ATTEMPTS: usize = 64;
/// ph/mh demos end this many steps after the first success step, as a human operator stops
/// shortly after the task is done.
pub const SUCCESS_TAIL: usize = 5;

pub use dtpipe_core::Tier;

/// robomimic's dataset size for the tier.
pub fn paper_episodes(tier: Tier, task: Task) -> usize {
    match (tier, task) {
        (Tier::Ph, _) => 200,
        (Tier::Mh, _) => 300,
        (Tier::Mg, Task::Lift) => 1500,
        (Tier::Mg, Task::Can) => 3900,
    }
}

/// Horizon when none is given: mg rollouts are exactly 150 steps; for ph/mh it is the
/// step budget of one attempt.
pub fn default_horizon(tier: Tier, task: Task) -> usize {
    match (tier, task) {
        (Tier::Mg, _) => MG_HORIZON,
        (_, Task::Lift) => 400,
        (_, Task::Can) => 800,
    }
}

fn tier_code(tier: Tier) -> u64 {
    match tier {
        Tier::Ph => 1,
        Tier::Mh => 2,
        Tier::Mg => 3,
    }
}

/// How one episode of a collection is run.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    pub task: Task,
    pub tier: Tier,
    /// Preset name (`ph`, `mh-okay`, `mg-3`, ...).
    pub skill_name: String,
    pub skill: Skill,
    /// mh: skill level and 1-based operator index within it.
    pub operator: Option<(&'static str, usize)>,
    pub horizon: usize,
    /// ph/mh: keep only successes, ending `SUCCESS_TAIL` steps after the first success.
    /// mg: run exactly `horizon` steps whatever happens.
    pub until_success: bool,
}

/// The episodes of a collection, in demo order. mh operators come in blocks (as in
/// robomimic's MH files): demo `i` of `n` is operator `6i / n`; mg levels alternate.
pub fn plan(
    task: Task,
    tier: Tier,
    episodes: usize,
    horizon: Option<usize>,
) -> Result<Vec<EpisodeSpec>> {
    let horizon = horizon.unwrap_or(default_horizon(tier, task));
    if horizon == 0 {
        bail!("the horizon must be at least 1 step");
    }
    (0..episodes)
        .map(|i| {
            let (skill_name, skill, operator) = match tier {
                Tier::Ph => ("ph".to_owned(), controllers::preset(task, "ph")?, None),
                Tier::Mh => {
                    let op = i * 6 / episodes.max(1);
                    let level = MH_LEVELS[op / 2];
                    let index = op % 2;
                    (
                        format!("mh-{level}"),
                        controllers::operator_skill(task, level, index)?,
                        Some((level, index + 1)),
                    )
                }
                Tier::Mg => {
                    let name = MG_LEVELS[i % MG_LEVELS.len()];
                    (name.to_owned(), controllers::preset(task, name)?, None)
                }
            };
            Ok(EpisodeSpec {
                task,
                tier,
                skill_name,
                skill,
                operator,
                horizon,
                until_success: tier != Tier::Mg,
            })
        })
        .collect()
}

fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The env seed of attempt `attempt` of episode `job` (see the module docs).
pub fn episode_seed(seed: u64, tier: Tier, job: usize, attempt: usize) -> u64 {
    assert!(attempt < MAX_ATTEMPTS, "attempt {attempt} out of range");
    let base = splitmix64(splitmix64(seed) ^ tier_code(tier)) % EVAL_SEED_START;
    (base + 64 * job as u64 + attempt as u64) % EVAL_SEED_START
}

/// The controller's seed for an episode with env seed `env_seed`.
fn controller_seed(env_seed: u64) -> u64 {
    splitmix64(env_seed ^ 0xC0A7_7E11_E5EE_D001)
}

/// Per-key observations over an episode: key → (dim, row-major `[T, dim]` values).
pub type ObsSeries = BTreeMap<String, (usize, Vec<f64>)>;

/// One recorded episode, in robomimic's per-demo layout.
#[derive(Debug, Clone)]
pub struct Episode {
    pub seed: u64,
    pub model_xml: String,
    pub len: usize,
    pub state_dim: usize,
    /// `[T, state_dim]`: the state before each action.
    pub states: Vec<f64>,
    /// `[T, 7]`.
    pub actions: Vec<f64>,
    /// Sparse task reward of the state after each action.
    pub rewards: Vec<f64>,
    /// done_mode 2: 1 at success steps and at the last step.
    pub dones: Vec<i64>,
    pub obs: ObsSeries,
    pub next_obs: ObsSeries,
    /// First step (0-based) whose resulting state is a success.
    pub first_success: Option<usize>,
    /// Failed attempts discarded before this one (ph/mh).
    pub discarded: usize,
}

impl Episode {
    pub fn success(&self) -> bool {
        self.first_success.is_some()
    }
}

fn push_obs(series: &mut ObsSeries, obs: &Obs) {
    for (key, values) in obs {
        let entry = series
            .entry(key.clone())
            .or_insert_with(|| (values.len(), Vec::new()));
        entry.1.extend_from_slice(values);
    }
}

/// One rollout from env seed `seed`.
pub fn rollout(worker: &mut Worker, spec: &EpisodeSpec, seed: u64) -> Result<Episode> {
    // In the sim the stored model XML compiles to, as every replay builds it (see the
    // protocol's `rebuild`): a recorded step then replays bit for bit.
    let reset = worker.reset_rebuilt(seed)?;
    let info = worker.info()?;
    let mut controller = controllers::make_controller(
        spec.task,
        spec.skill,
        &reset.obs,
        &info,
        controller_seed(seed),
    )?;
    let state_dim = reset.state.len();
    let mut ep = Episode {
        seed,
        model_xml: reset.model_xml,
        len: 0,
        state_dim,
        states: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        dones: Vec::new(),
        obs: BTreeMap::new(),
        next_obs: BTreeMap::new(),
        first_success: None,
        discarded: 0,
    };
    let mut obs = reset.obs;
    let mut state = reset.state;
    for t in 0..spec.horizon {
        let action = controller.act(&obs)?;
        let step = worker.step(&action)?;
        if step.state.len() != state_dim {
            bail!(
                "the worker's state changed size ({} → {})",
                state_dim,
                step.state.len()
            );
        }
        push_obs(&mut ep.obs, &obs);
        ep.states.extend_from_slice(&state);
        ep.actions.extend_from_slice(&action);
        ep.rewards.push(step.reward);
        ep.dones.push(i64::from(step.success));
        push_obs(&mut ep.next_obs, &step.obs);
        ep.len += 1;
        if step.success && ep.first_success.is_none() {
            ep.first_success = Some(t);
        }
        obs = step.obs;
        state = step.state;
        if spec.until_success && ep.first_success.is_some_and(|s| t >= s + SUCCESS_TAIL) {
            break;
        }
    }
    if let Some(last) = ep.dones.last_mut() {
        *last = 1;
    }
    Ok(ep)
}

/// Episode `job` of a collection: for ph/mh, attempts until one succeeds (counting the
/// discarded ones); for mg, the single fixed-length rollout.
pub fn run_episode(
    worker: &mut Worker,
    spec: &EpisodeSpec,
    seed: u64,
    job: usize,
) -> Result<Episode> {
    for attempt in 0..MAX_ATTEMPTS {
        let mut ep = rollout(worker, spec, episode_seed(seed, spec.tier, job, attempt))?;
        if !spec.until_success || ep.success() {
            ep.discarded = attempt;
            return Ok(ep);
        }
    }
    bail!(
        "episode {job} ({} on {}): no success in {MAX_ATTEMPTS} attempts of {} steps; \
         a larger --horizon may help",
        spec.skill_name,
        spec.task.name(),
        spec.horizon
    )
}

/// robomimic's filter keys for a collection with demos `demo_0..`: `train`/`valid` (a seeded
/// 90/10 split, at least one valid demo when there are two or more) for every tier; for mh
/// also `better`, `okay`, `worse`, `okay_better`, `worse_okay`, `worse_better` and
/// `<level>_operator_<i>` (i = 1, 2). Every mask lists demos in numeric order.
pub fn masks(specs: &[EpisodeSpec], seed: u64) -> BTreeMap<String, Vec<String>> {
    let name = |i: usize| format!("demo_{i}");
    let mut masks: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for (i, spec) in specs.iter().enumerate() {
        if let Some((level, index)) = spec.operator {
            masks.entry(level.to_owned()).or_default().push(name(i));
            masks
                .entry(format!("{level}_operator_{index}"))
                .or_default()
                .push(name(i));
        }
    }
    if specs.iter().any(|s| s.operator.is_some()) {
        for (combined, parts) in [
            ("okay_better", ["okay", "better"]),
            ("worse_okay", ["worse", "okay"]),
            ("worse_better", ["worse", "better"]),
        ] {
            let mut idx: Vec<usize> = specs
                .iter()
                .enumerate()
                .filter(|(_, s)| s.operator.is_some_and(|(l, _)| parts.contains(&l)))
                .map(|(i, _)| i)
                .collect();
            idx.sort_unstable();
            masks.insert(combined.to_owned(), idx.into_iter().map(name).collect());
        }
    }
    let n = specs.len();
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(splitmix64(seed ^ 0x7EA1_1D00));
    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
    let n_valid = (n / 10).max(usize::from(n >= 2));
    let (valid, train) = order.split_at(n_valid);
    for (key, part) in [("train", train), ("valid", valid)] {
        let mut part = part.to_vec();
        part.sort_unstable();
        masks.insert(key.to_owned(), part.into_iter().map(name).collect());
    }
    masks
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn seeds_are_distinct_and_below_the_evaluation_range() {
        let mut seen = BTreeSet::new();
        for tier in [Tier::Ph, Tier::Mh, Tier::Mg] {
            for job in 0..500 {
                for attempt in [0, 1, MAX_ATTEMPTS - 1] {
                    let s = episode_seed(42, tier, job, attempt);
                    assert!(s < EVAL_SEED_START);
                    if tier == Tier::Ph {
                        assert!(seen.insert(s), "seed {s} repeats");
                    }
                }
            }
        }
        assert_eq!(
            episode_seed(1, Tier::Mg, 3, 0),
            episode_seed(1, Tier::Mg, 3, 0)
        );
        assert_ne!(
            episode_seed(1, Tier::Mg, 3, 0),
            episode_seed(2, Tier::Mg, 3, 0)
        );
    }

    fn set(m: &BTreeMap<String, Vec<String>>, k: &str) -> BTreeSet<String> {
        m[k].iter().cloned().collect()
    }

    #[test]
    fn mh_masks_partition_the_demos() {
        for n in [6, 7, 300] {
            let specs = plan(Task::Lift, Tier::Mh, n, None).unwrap();
            let m = masks(&specs, 3);
            let all: BTreeSet<String> = (0..n).map(|i| format!("demo_{i}")).collect();
            // Levels partition; each level is its two operators; combos are unions.
            let (b, o, w) = (set(&m, "better"), set(&m, "okay"), set(&m, "worse"));
            assert!(b.is_disjoint(&o) && o.is_disjoint(&w) && b.is_disjoint(&w));
            assert_eq!(&(&b | &o) | &w, all);
            for level in MH_LEVELS {
                let ops = &set(&m, &format!("{level}_operator_1"))
                    | &set(&m, &format!("{level}_operator_2"));
                assert_eq!(ops, set(&m, level));
                assert!(
                    set(&m, &format!("{level}_operator_1"))
                        .is_disjoint(&set(&m, &format!("{level}_operator_2")))
                );
                assert!(!set(&m, &format!("{level}_operator_1")).is_empty());
            }
            assert_eq!(set(&m, "okay_better"), &o | &b);
            assert_eq!(set(&m, "worse_okay"), &w | &o);
            assert_eq!(set(&m, "worse_better"), &w | &b);
            // train/valid partition, 90/10.
            let (tr, va) = (set(&m, "train"), set(&m, "valid"));
            assert!(tr.is_disjoint(&va));
            assert_eq!(&tr | &va, all);
            assert_eq!(va.len(), (n / 10).max(1));
            assert_eq!(m.len(), 3 + 6 + 3 + 2);
        }
        // 300 demos: 50 per operator, in blocks.
        let m = masks(&plan(Task::Can, Tier::Mh, 300, None).unwrap(), 0);
        assert_eq!(m["better_operator_1"].len(), 50);
        assert_eq!(m["better_operator_1"][0], "demo_0");
        assert_eq!(m["worse_operator_2"].last().unwrap(), "demo_299");
    }

    #[test]
    fn ph_and_mg_have_only_the_split() {
        let m = masks(&plan(Task::Lift, Tier::Mg, 20, None).unwrap(), 1);
        assert_eq!(m.keys().collect::<Vec<_>>(), ["train", "valid"]);
        assert_eq!(m["valid"].len(), 2);
        let mg = plan(Task::Can, Tier::Mg, 8, None).unwrap();
        assert!(
            mg.iter()
                .all(|s| s.horizon == MG_HORIZON && !s.until_success)
        );
        assert_eq!(mg[5].skill_name, "mg-2");
        assert_eq!(
            masks(&plan(Task::Lift, Tier::Ph, 1, None).unwrap(), 0)["valid"].len(),
            0
        );
    }
}
