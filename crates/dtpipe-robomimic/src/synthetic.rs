//! Small robomimic-layout datasets from a toy kinematic world, for tests and the embedded demo.
//!
//! This is **not** a simulator and not a substitute for robosuite data: a point "gripper" moves by
//! its delta actions, a cube sticks to it when the gripper closes next to it, and success is the
//! cube raised 6 cm above the table. It exists so every stage can be exercised quickly, on data
//! shaped like robomimic's Lift (same obs key names and dims for the default keys, 7-dim actions,
//! sparse rewards, done_mode 2, masks), with three quality tiers shaped like PH / MH / MG.
//! Its `env_args` name the env `SyntheticLift`, so nothing mistakes it for a robosuite env.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ndarray::{Array1, Array2};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{DataError, DemoRecord, RobomimicWriter};

pub use dtpipe_core::Tier;

/// What to generate.
#[derive(Debug, Clone, Copy)]
pub struct SyntheticConfig {
    pub tier: Tier,
    pub demos: usize,
    pub seed: u64,
}

/// The generated file's contents, before writing.
pub struct SyntheticDataset {
    pub demos: Vec<DemoRecord>,
    pub masks: BTreeMap<String, Vec<String>>,
    pub env_args: String,
    /// Attempts thrown away because a tier that keeps only successes failed them.
    pub discarded_attempts: usize,
}

const TABLE_Z: f64 = 0.8;
const CUBE_HALF: f64 = 0.02;
const SUCCESS_Z: f64 = TABLE_Z + CUBE_HALF + 0.06;
const STEP_SCALE: f64 = 0.012;
const MG_STEPS: usize = 150;
const HUMAN_HORIZON: usize = 400;
const MODEL_XML: &str =
    "<mujoco model=\"synthetic-lift\"><!-- no physics: dtpipe's toy world --></mujoco>";

/// How a scripted operator behaves.
#[derive(Debug, Clone, Copy)]
struct Skill {
    gain: f64,
    noise: f64,
    /// Chance per step of starting a pause of a few steps.
    hesitate: f64,
    /// Chance of opening the gripper once after grasping and having to grasp again.
    regrasp: f64,
    /// Std of a fixed error in where the operator believes the cube is (m).
    target_error: f64,
}

const PH: Skill = Skill {
    gain: 1.0,
    noise: 0.05,
    hesitate: 0.0,
    regrasp: 0.0,
    target_error: 0.0,
};
const MH: [(&str, Skill); 3] = [
    (
        "better",
        Skill {
            gain: 0.8,
            noise: 0.1,
            hesitate: 0.02,
            regrasp: 0.05,
            target_error: 0.002,
        },
    ),
    (
        "okay",
        Skill {
            gain: 0.6,
            noise: 0.2,
            hesitate: 0.05,
            regrasp: 0.2,
            target_error: 0.004,
        },
    ),
    (
        "worse",
        Skill {
            gain: 0.4,
            noise: 0.35,
            hesitate: 0.1,
            regrasp: 0.4,
            target_error: 0.006,
        },
    ),
];
const MG: [Skill; 3] = [
    Skill {
        gain: 0.7,
        noise: 0.5,
        hesitate: 0.05,
        regrasp: 0.3,
        target_error: 0.015,
    },
    Skill {
        gain: 0.5,
        noise: 0.8,
        hesitate: 0.1,
        regrasp: 0.5,
        target_error: 0.03,
    },
    Skill {
        gain: 0.3,
        noise: 1.0,
        hesitate: 0.2,
        regrasp: 0.5,
        target_error: 0.05,
    },
];

/// The toy world's state.
#[derive(Debug, Clone)]
struct World {
    eef: [f64; 3],
    yaw: f64,
    /// 0 = open, 1 = closed.
    grip: f64,
    cube: [f64; 3],
    cube_yaw: f64,
    attached: bool,
}

impl World {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        Self {
            eef: [
                rng.random_range(-0.02..0.02),
                rng.random_range(-0.02..0.02),
                1.0 + rng.random_range(-0.01..0.01),
            ],
            yaw: 0.0,
            grip: 0.0,
            cube: [
                rng.random_range(-0.1..0.1),
                rng.random_range(-0.1..0.1),
                TABLE_Z + CUBE_HALF,
            ],
            cube_yaw: rng.random_range(-0.8..0.8),
            attached: false,
        }
    }

    fn step(&mut self, action: &[f64; 7]) {
        for (p, a) in self.eef.iter_mut().zip(&action[..3]) {
            *p += STEP_SCALE * a;
        }
        self.eef[2] = self.eef[2].max(TABLE_Z + 0.005);
        self.yaw += 0.1 * action[5];
        let target = (action[6] + 1.0) / 2.0;
        self.grip += (target - self.grip).clamp(-0.25, 0.25);
        let near = dist(&self.eef, &self.cube) < 0.025;
        if self.grip > 0.8 && near {
            self.attached = true;
        }
        if self.grip < 0.5 {
            self.attached = false;
        }
        if self.attached {
            self.cube = self.eef;
        } else {
            self.cube[2] = TABLE_Z + CUBE_HALF;
        }
    }

    fn success(&self) -> bool {
        self.cube[2] > SUCCESS_Z
    }

    fn quat(yaw: f64) -> [f64; 4] {
        [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
    }

    /// Observations with robomimic's Lift key names and dims.
    fn obs(&self) -> Vec<(&'static str, Vec<f64>)> {
        let q = 0.04 * (1.0 - self.grip);
        let rel: Vec<f64> = (0..3).map(|i| self.cube[i] - self.eef[i]).collect();
        let mut object = self.cube.to_vec();
        object.extend(Self::quat(self.cube_yaw));
        object.extend(&rel);
        // A made-up but smooth "joint" reading, so files carry keys the default selection skips.
        let joints: Vec<f64> = (0..7)
            .map(|j| (self.eef[j % 3] * (j + 1) as f64).sin())
            .collect();
        vec![
            ("object", object),
            ("robot0_eef_pos", self.eef.to_vec()),
            (
                "robot0_eef_quat",
                Self::quat(self.yaw + std::f64::consts::PI).to_vec(),
            ),
            ("robot0_gripper_qpos", vec![q, -q]),
            ("robot0_joint_pos", joints),
        ]
    }

    fn state(&self, t: usize) -> Vec<f64> {
        let mut s = vec![t as f64];
        s.extend(self.eef);
        s.push(self.yaw);
        s.push(self.grip);
        s.extend(self.cube);
        s.push(self.cube_yaw);
        s.push(f64::from(u8::from(self.attached)));
        s
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; 1 - u keeps the log finite.
    let u: f64 = rng.random();
    let v: f64 = rng.random();
    (-2.0 * (1.0 - u).ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
}

/// The staged waypoint operator: above the cube, descend, close, lift.
struct Operator {
    skill: Skill,
    offset: [f64; 3],
    pause: usize,
    closed_for: usize,
    regrasped: bool,
}

impl Operator {
    fn new(skill: Skill, rng: &mut ChaCha8Rng) -> Self {
        let offset = [
            normal(rng) * skill.target_error,
            normal(rng) * skill.target_error,
            0.0,
        ];
        Self {
            skill,
            offset,
            pause: 0,
            closed_for: 0,
            regrasped: false,
        }
    }

    fn act(&mut self, w: &World, rng: &mut ChaCha8Rng) -> [f64; 7] {
        let mut a = [0.0; 7];
        if self.pause > 0 {
            self.pause -= 1;
            a[6] = if w.grip > 0.5 { 1.0 } else { -1.0 };
            return a;
        }
        if rng.random_bool(self.skill.hesitate) {
            self.pause = rng.random_range(2..6);
        }
        let believed: Vec<f64> = (0..3).map(|i| w.cube[i] + self.offset[i]).collect();
        let horizontal =
            ((w.eef[0] - believed[0]).powi(2) + (w.eef[1] - believed[1]).powi(2)).sqrt();
        let (target, close) = if w.attached {
            if !self.regrasped && rng.random_bool(self.skill.regrasp / 10.0) {
                self.regrasped = true;
                self.closed_for = 0;
                ([w.eef[0], w.eef[1], w.eef[2]], false)
            } else {
                ([w.eef[0], w.eef[1], SUCCESS_Z + 0.05], true)
            }
        } else if horizontal > 0.012 {
            self.closed_for = 0;
            ([believed[0], believed[1], believed[2] + 0.06], false)
        } else if (w.eef[2] - believed[2]).abs() > 0.01 && self.closed_for == 0 {
            ([believed[0], believed[1], believed[2]], false)
        } else {
            self.closed_for += 1;
            if self.closed_for > 8 {
                // Closed on nothing: open and try again from above.
                self.closed_for = 0;
                self.offset = [self.offset[0] * 0.5, self.offset[1] * 0.5, 0.0];
            }
            ([w.eef[0], w.eef[1], w.eef[2]], true)
        };
        for i in 0..3 {
            // The gain caps speed too: less skilled operators move slower.
            a[i] = (self.skill.gain * (target[i] - w.eef[i]) / STEP_SCALE)
                .clamp(-self.skill.gain, self.skill.gain);
        }
        a[5] = -0.3 * (w.yaw - w.cube_yaw);
        a[6] = if close { 1.0 } else { -1.0 };
        for (i, x) in a.iter_mut().enumerate() {
            let noise = if i == 6 {
                0.0
            } else {
                normal(rng) * self.skill.noise
            };
            *x = (*x + noise).clamp(-1.0, 1.0);
        }
        a
    }
}

/// Runs one episode. Human tiers stop a few steps after success (or at their horizon); MG runs
/// exactly 150 steps.
fn rollout(
    name: String,
    skill: Skill,
    fixed_length: bool,
    rng: &mut ChaCha8Rng,
) -> (DemoRecord, bool) {
    let mut world = World::new(rng);
    let mut op = Operator::new(skill, rng);
    let horizon = if fixed_length {
        MG_STEPS
    } else {
        HUMAN_HORIZON
    };
    let linger = rng.random_range(3..10);
    let (mut obs, mut next_obs, mut states, mut actions, mut rewards) =
        (vec![], vec![], vec![], vec![], vec![]);
    let mut first_success = None;
    for t in 0..horizon {
        obs.push(world.obs());
        states.push(world.state(t));
        let a = op.act(&world, rng);
        world.step(&a);
        next_obs.push(world.obs());
        actions.push(a.to_vec());
        let success = world.success();
        rewards.push(f64::from(u8::from(success)));
        if success && first_success.is_none() {
            first_success = Some(t);
        }
        if !fixed_length && first_success.is_some_and(|s| t >= s + linger) {
            break;
        }
    }
    let len = actions.len();
    // robomimic's done_mode 2: done at success steps and at the last step.
    let dones: Vec<i64> = rewards
        .iter()
        .enumerate()
        .map(|(t, &r)| i64::from(r >= 1.0 || t + 1 == len))
        .collect();
    let keys: Vec<&str> = obs[0].iter().map(|(k, _)| *k).collect();
    let stack = |rows: &[Vec<(&str, Vec<f64>)>]| -> Vec<(String, Array2<f64>)> {
        keys.iter()
            .enumerate()
            .map(|(i, k)| {
                (
                    k.to_string(),
                    to_array(rows.iter().map(|r| r[i].1.clone()).collect()),
                )
            })
            .collect()
    };
    let record = DemoRecord {
        name,
        model_file: MODEL_XML.to_owned(),
        actions: to_array(actions),
        rewards: Array1::from(rewards),
        dones: Array1::from(dones),
        states: to_array(states),
        obs: stack(&obs),
        next_obs: stack(&next_obs),
    };
    (record, first_success.is_some())
}

fn to_array(rows: Vec<Vec<f64>>) -> Array2<f64> {
    let cols = rows.first().map_or(0, Vec::len);
    let n = rows.len();
    Array2::from_shape_vec((n, cols), rows.into_iter().flatten().collect())
        .expect("rectangular rows")
}

fn env_args() -> String {
    serde_json::json!({
        "env_name": "SyntheticLift",
        "env_version": concat!("dtpipe-synthetic-", env!("CARGO_PKG_VERSION")),
        "type": 1,
        "env_kwargs": { "note": "dtpipe's toy kinematic world, not a robosuite env", "control_freq": 20 }
    })
    .to_string()
}

/// Generates a dataset of the given tier.
pub fn generate(config: SyntheticConfig) -> SyntheticDataset {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut demos = Vec::with_capacity(config.demos);
    let mut masks: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut discarded = 0;
    for i in 0..config.demos {
        let name = format!("demo_{i}");
        let (skill, operator) = match config.tier {
            Tier::Ph => (PH, None),
            // Operators in blocks, as robomimic's MH files are: 2 per level.
            Tier::Mh => {
                let op = i * 6 / config.demos.max(1);
                let (level, skill) = MH[op / 2];
                (skill, Some((level, op % 2 + 1)))
            }
            Tier::Mg => (MG[i % MG.len()], None),
        };
        let keep_only_successes = config.tier != Tier::Mg;
        let record = loop {
            let (record, success) = rollout(name.clone(), skill, config.tier == Tier::Mg, &mut rng);
            if success || !keep_only_successes {
                break record;
            }
            discarded += 1;
        };
        if let Some((level, index)) = operator {
            masks
                .entry(level.to_owned())
                .or_default()
                .push(name.clone());
            masks
                .entry(format!("{level}_operator_{index}"))
                .or_default()
                .push(name.clone());
        }
        demos.push(record);
    }
    if config.tier == Tier::Mh {
        for (combined, parts) in [
            ("okay_better", ["okay", "better"]),
            ("worse_okay", ["worse", "okay"]),
            ("worse_better", ["worse", "better"]),
        ] {
            let mut names: Vec<String> = parts
                .iter()
                .flat_map(|p| masks.get(*p).cloned().unwrap_or_default())
                .collect();
            crate::sort_demo_names(&mut names);
            masks.insert(combined.to_owned(), names);
        }
    }
    // A seeded 90/10 train/valid split, as robomimic's files carry.
    let mut names: Vec<String> = demos.iter().map(|d| d.name.clone()).collect();
    rand::seq::SliceRandom::shuffle(names.as_mut_slice(), &mut rng);
    let n_valid = (names.len() / 10).max(usize::from(names.len() >= 2));
    let (valid, train) = names.split_at(n_valid);
    for (key, part) in [("train", train), ("valid", valid)] {
        let mut part = part.to_vec();
        crate::sort_demo_names(&mut part);
        masks.insert(key.to_owned(), part);
    }
    SyntheticDataset {
        demos,
        masks,
        env_args: env_args(),
        discarded_attempts: discarded,
    }
}

/// Generates and writes a file; returns the path and the count of discarded attempts.
pub fn write(
    path: impl AsRef<Path>,
    config: SyntheticConfig,
    overwrite: bool,
) -> Result<(PathBuf, usize), DataError> {
    let dataset = generate(config);
    let mut writer = RobomimicWriter::create(path, overwrite)?;
    for demo in &dataset.demos {
        writer.write_demo(demo)?;
    }
    Ok((
        writer.finish(&dataset.env_args, &dataset.masks)?,
        dataset.discarded_attempts,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn success_rate(d: &SyntheticDataset) -> f64 {
        let ok = d
            .demos
            .iter()
            .filter(|r| r.rewards.iter().any(|&x| x >= 1.0))
            .count();
        ok as f64 / d.demos.len() as f64
    }

    #[test]
    fn tiers_have_the_shape_of_robomimics() {
        let ph = generate(SyntheticConfig {
            tier: Tier::Ph,
            demos: 20,
            seed: 1,
        });
        assert_eq!(success_rate(&ph), 1.0);
        let mg = generate(SyntheticConfig {
            tier: Tier::Mg,
            demos: 60,
            seed: 1,
        });
        assert!(mg.demos.iter().all(|d| d.actions.nrows() == MG_STEPS));
        let rate = success_rate(&mg);
        assert!(rate > 0.0 && rate < 0.7, "mg success rate {rate}");
        let mh = generate(SyntheticConfig {
            tier: Tier::Mh,
            demos: 30,
            seed: 1,
        });
        assert_eq!(success_rate(&mh), 1.0);
        for key in [
            "better",
            "okay",
            "worse",
            "okay_better",
            "worse_okay",
            "worse_better",
            "better_operator_1",
            "worse_operator_2",
            "train",
            "valid",
        ] {
            assert!(mh.masks.contains_key(key), "missing mask {key}");
        }
        // Worse operators are slower on average.
        let mean_len = |key: &str| {
            let names = &mh.masks[key];
            names
                .iter()
                .map(|n| {
                    mh.demos
                        .iter()
                        .find(|d| &d.name == n)
                        .unwrap()
                        .actions
                        .nrows()
                })
                .sum::<usize>() as f64
                / names.len() as f64
        };
        assert!(mean_len("worse") > mean_len("better"));
        assert!(
            ph.demos
                .iter()
                .all(|d| d.actions.iter().all(|a| a.abs() <= 1.0))
        );
    }

    #[test]
    fn same_seed_same_data() {
        let a = generate(SyntheticConfig {
            tier: Tier::Mh,
            demos: 6,
            seed: 7,
        });
        let b = generate(SyntheticConfig {
            tier: Tier::Mh,
            demos: 6,
            seed: 7,
        });
        assert_eq!(
            a.demos
                .iter()
                .map(|d| d.actions.clone())
                .collect::<Vec<_>>(),
            b.demos
                .iter()
                .map(|d| d.actions.clone())
                .collect::<Vec<_>>()
        );
        assert_eq!(a.masks, b.masks);
    }
}
