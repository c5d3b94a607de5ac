//! Scripted staged-waypoint controllers for Lift and PickPlaceCan, parameterised by skill: the
//! stand-ins for human operators (ph, mh) and machine policies (mg) when dtpipe makes its own
//! robomimic-style datasets. `CONTROLLERS.md` beside this crate has their stages, the skill
//! presets and their success rates measured in robosuite.
//!
//! They read only observations (`robot0_eef_pos`, `robot0_eef_quat`, the object position
//! inside `object`, located through the worker's `info.object_layout`) and, for Can, the
//! target bin from `info`. Actions are OSC_POSE deltas in [-1, 1]: 3 position (1.0 = 5 cm),
//! 3 axis-angle rotation (1.0 = 0.5 rad), 1 gripper (-1 open, +1 close). Randomness comes from a
//! ChaCha8 generator seeded by [`make_controller`] (collection derives that seed from the
//! episode's env seed), so an episode is reproducible from its seed.

use std::ops::Range;

use anyhow::{Context, Result, anyhow, bail};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::worker::{Info, Obs};

/// Metres commanded by a position action of 1.0 (OSC_POSE output_max).
pub const POS_SCALE: f64 = 0.05;
/// Radians commanded by a rotation action of 1.0.
pub const ROT_SCALE: f64 = 0.5;
const GRIP_OPEN: f64 = -1.0;
const GRIP_CLOSE: f64 = 1.0;
/// Steps of every mg rollout.
pub const MG_HORIZON: usize = 150;

/// How well an operator (or machine policy) executes the same waypoint plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skill {
    /// Fraction of the position error commanded each step.
    pub gain: f64,
    /// Cap on the position action's largest component.
    pub max_speed: f64,
    /// Gaussian noise added to every action dimension.
    pub noise_std: f64,
    /// Per-step chance of starting a pause (zero motion).
    pub hesitation_prob: f64,
    /// Longest pause, in steps (drawn uniformly from 1..=this).
    pub hesitation_steps: u32,
    /// Chance, once lifting starts, to let go and grasp again (once per episode).
    pub regrasp_prob: f64,
    /// Std (m) of a per-attempt xy error in where the object is thought to be.
    pub target_error: f64,
    /// Steps spent closing the gripper before lifting.
    pub close_steps: u32,
}

impl Default for Skill {
    fn default() -> Self {
        Self {
            gain: 1.0,
            max_speed: 1.0,
            noise_std: 0.0,
            hesitation_prob: 0.0,
            hesitation_steps: 6,
            regrasp_prob: 0.0,
            target_error: 0.0,
            close_steps: 6,
        }
    }
}

/// The tasks with a scripted controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Lift,
    Can,
}

impl Task {
    /// The CLI / worker name (`lift`, `can`).
    pub fn name(self) -> &'static str {
        match self {
            Task::Lift => "lift",
            Task::Can => "can",
        }
    }

    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "lift" => Ok(Task::Lift),
            "can" => Ok(Task::Can),
            other => bail!("no scripted controller for task '{other}'; expected lift or can"),
        }
    }
}

/// The mh skill levels, best first.
pub const MH_LEVELS: [&str; 3] = ["better", "okay", "worse"];

/// A named preset: `ph`, `mh-better`, `mh-okay`, `mh-worse`, `mg-1`..`mg-4` (per task).
pub fn preset(task: Task, name: &str) -> Result<Skill> {
    let d = Skill::default();
    Ok(match name {
        "ph" => Skill {
            noise_std: 0.02,
            ..d
        },
        "mh-better" => Skill {
            gain: 0.8,
            noise_std: 0.05,
            hesitation_prob: 0.02,
            regrasp_prob: 0.05,
            ..d
        },
        "mh-okay" => Skill {
            gain: 0.6,
            noise_std: 0.1,
            hesitation_prob: 0.04,
            regrasp_prob: 0.15,
            target_error: 0.004,
            ..d
        },
        "mh-worse" => Skill {
            gain: 0.45,
            max_speed: 0.8,
            noise_std: 0.2,
            hesitation_prob: 0.06,
            hesitation_steps: 10,
            regrasp_prob: 0.3,
            target_error: 0.008,
            ..d
        },
        _ => {
            let (gain, noise_std, target_error) = match (task, name) {
                (Task::Lift, "mg-1") => (0.7, 0.45, 0.012),
                (Task::Lift, "mg-2") => (0.7, 0.55, 0.014),
                (Task::Lift, "mg-3") => (0.6, 0.65, 0.016),
                (Task::Lift, "mg-4") => (0.6, 0.8, 0.02),
                (Task::Can, "mg-1") => (1.0, 0.2, 0.008),
                (Task::Can, "mg-2") => (1.0, 0.35, 0.012),
                (Task::Can, "mg-3") => (1.0, 0.4, 0.012),
                (Task::Can, "mg-4") => (1.0, 0.45, 0.015),
                _ => bail!("no skill preset '{name}' for task '{}'", task.name()),
            };
            Skill {
                gain,
                noise_std,
                target_error,
                ..d
            }
        }
    })
}

/// The mg preset names, used in equal shares.
pub const MG_LEVELS: [&str; 4] = ["mg-1", "mg-2", "mg-3", "mg-4"];

/// Skill of mh operator `index` (0-based) at `level`: the preset, 5% slower (index 0) or
/// faster (index 1) so the two operators of a level differ.
pub fn operator_skill(task: Task, level: &str, index: usize) -> Result<Skill> {
    let base = preset(task, &format!("mh-{level}"))?;
    let factor = 1.0 + 0.1 * (index as f64 - 0.5);
    Ok(Skill {
        gain: base.gain * factor,
        ..base
    })
}

// ----- geometry (quaternions xyzw, as robosuite reports them) --------------------------------

fn quat_conj(q: [f64; 4]) -> [f64; 4] {
    [-q[0], -q[1], -q[2], q[3]]
}

fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// Axis-angle vector (world frame) rotating `current` onto `target`.
pub fn rotation_error(target: [f64; 4], current: [f64; 4]) -> [f64; 3] {
    let mut q = quat_mul(target, quat_conj(current));
    if q[3] < 0.0 {
        q = q.map(|v| -v);
    }
    let s = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
    if s < 1e-9 {
        return [0.0; 3];
    }
    let angle = 2.0 * s.atan2(q[3]);
    [q[0] / s * angle, q[1] / s * angle, q[2] / s * angle]
}

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: &[f64]) -> f64 {
    a.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn vec3(values: &[f64]) -> Result<V3> {
    values
        .get(..3)
        .and_then(|s| s.try_into().ok())
        .ok_or_else(|| anyhow!("expected at least 3 values, got {}", values.len()))
}

fn obs_key<'a>(obs: &'a Obs, key: &str) -> Result<&'a [f64]> {
    obs.get(key)
        .map(Vec::as_slice)
        .with_context(|| format!("observation `{key}` missing"))
}

fn eef_pos(obs: &Obs) -> Result<V3> {
    vec3(obs_key(obs, "robot0_eef_pos")?)
}

fn eef_quat(obs: &Obs) -> Result<[f64; 4]> {
    let q = obs_key(obs, "robot0_eef_quat")?;
    q.get(..4)
        .and_then(|s| s.try_into().ok())
        .context("`robot0_eef_quat` must have 4 values")
}

/// A standard normal draw (Box–Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

// ----- the shared waypoint machinery ---------------------------------------------------------

/// Fraction of the orientation error commanded each step.
const ROT_GAIN: f64 = 0.5;

/// Turns a target (eef position, gripper command) into a skill-shaped action.
struct Staged {
    skill: Skill,
    rng: ChaCha8Rng,
    hold_quat: [f64; 4],
    pause_left: u32,
    stage_steps: u32,
    obj: Range<usize>,
}

impl Staged {
    fn new(skill: Skill, obs: &Obs, obj: Range<usize>, rng: ChaCha8Rng) -> Result<Self> {
        Ok(Self {
            skill,
            rng,
            // Keep the start orientation (gripper pointing down).
            hold_quat: eef_quat(obs)?,
            pause_left: 0,
            stage_steps: 0,
            obj,
        })
    }

    fn offset(&mut self) -> V3 {
        let e = self.skill.target_error;
        if e <= 0.0 {
            return [0.0; 3];
        }
        [e * normal(&mut self.rng), e * normal(&mut self.rng), 0.0]
    }

    fn object_pos(&self, obs: &Obs) -> Result<V3> {
        let object = obs_key(obs, "object")?;
        let slice = object
            .get(self.obj.clone())
            .context("`object` is shorter than info.object_layout says")?;
        vec3(slice)
    }

    fn action(&mut self, obs: &Obs, target: V3, grip: f64) -> Result<[f64; 7]> {
        let s = self.skill;
        let eef = eef_pos(obs)?;
        let mut pos = sub(target, eef).map(|v| s.gain * v / POS_SCALE);
        let biggest = pos.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if biggest > s.max_speed {
            pos = pos.map(|v| v * s.max_speed / biggest);
        }
        let rot = rotation_error(self.hold_quat, eef_quat(obs)?).map(|v| ROT_GAIN * v / ROT_SCALE);
        let mut action = [pos[0], pos[1], pos[2], rot[0], rot[1], rot[2], grip];
        // A hesitating operator stops moving but keeps the gripper as it was.
        if self.pause_left > 0 {
            self.pause_left -= 1;
            action[..6].fill(0.0);
        } else if s.hesitation_prob > 0.0 && self.rng.random::<f64>() < s.hesitation_prob {
            self.pause_left = self.rng.random_range(1..=s.hesitation_steps.max(1)) - 1;
            action[..6].fill(0.0);
        }
        if s.noise_std > 0.0 {
            for a in &mut action {
                *a += s.noise_std * normal(&mut self.rng);
            }
        }
        Ok(action.map(|a| a.clamp(-1.0, 1.0)))
    }
}

/// A scripted controller for one episode.
pub trait Controller: Send {
    /// The action for the current observations.
    fn act(&mut self, obs: &Obs) -> Result<[f64; 7]>;
    /// The current stage's name (for logs and tests).
    fn stage(&self) -> &'static str;
}

/// Builds the task's controller for an episode that starts at `obs`.
pub fn make_controller(
    task: Task,
    skill: Skill,
    obs: &Obs,
    info: &Info,
    seed: u64,
) -> Result<Box<dyn Controller>> {
    let rng = ChaCha8Rng::seed_from_u64(seed);
    Ok(match task {
        Task::Lift => Box::new(LiftController::new(skill, obs, info, rng)?),
        Task::Can => Box::new(CanController::new(skill, obs, info, rng)?),
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LiftStage {
    Approach,
    Descend,
    Close,
    Lift,
}

/// Lift: above the cube → descend → close → lift.
///
/// - approach: eef to 8 cm above the (believed) cube position, open; next within 1 cm in xy
///   and 2 cm in z.
/// - descend: eef to the cube centre less 5 mm; next within 1 cm, or after 40 steps.
/// - close: hold position, closing, for `close_steps` steps.
/// - lift: eef to 12 cm above the grasp point, closed. If the cube is not in the hand (more
///   than 4 cm below the eef once 5 cm up), or on a deliberate regrasp, open and go back to
///   approach with a new target error.
pub struct LiftController {
    base: Staged,
    stage: LiftStage,
    offset: V3,
    will_regrasp: bool,
    grasp_pos: V3,
}

impl LiftController {
    const APPROACH_HEIGHT: f64 = 0.08;
    const GRASP_DEPTH: f64 = -0.005;
    const LIFT_HEIGHT: f64 = 0.12;

    pub fn new(skill: Skill, obs: &Obs, info: &Info, rng: ChaCha8Rng) -> Result<Self> {
        let obj = info
            .object_slice("cube_pos")
            .context("'cube_pos' is not in the env's object observations")?;
        let base = Staged::new(skill, obs, obj, rng)?;
        let mut c = Self {
            base,
            stage: LiftStage::Approach,
            offset: [0.0; 3],
            will_regrasp: false,
            grasp_pos: [0.0; 3],
        };
        c.new_attempt();
        Ok(c)
    }

    fn new_attempt(&mut self) {
        self.offset = self.base.offset();
        self.will_regrasp = self.base.rng.random::<f64>() < self.base.skill.regrasp_prob;
        self.goto(LiftStage::Approach);
    }

    fn goto(&mut self, stage: LiftStage) {
        self.stage = stage;
        self.base.stage_steps = 0;
    }
}

impl Controller for LiftController {
    fn act(&mut self, obs: &Obs) -> Result<[f64; 7]> {
        self.base.stage_steps += 1;
        let eef = eef_pos(obs)?;
        let cube_true = self.base.object_pos(obs)?;
        let cube = add(cube_true, self.offset);
        match self.stage {
            LiftStage::Approach => {
                let target = add(cube, [0.0, 0.0, Self::APPROACH_HEIGHT]);
                let err = sub(target, eef);
                if norm(&err[..2]) < 0.01 && err[2].abs() < 0.02 {
                    self.goto(LiftStage::Descend);
                }
                self.base.action(obs, target, GRIP_OPEN)
            }
            LiftStage::Descend => {
                let target = add(cube, [0.0, 0.0, Self::GRASP_DEPTH]);
                if norm(&sub(target, eef)) < 0.01 || self.base.stage_steps > 40 {
                    self.grasp_pos = eef;
                    self.goto(LiftStage::Close);
                }
                self.base.action(obs, target, GRIP_OPEN)
            }
            LiftStage::Close => {
                if self.base.stage_steps >= self.base.skill.close_steps {
                    self.goto(LiftStage::Lift);
                }
                let target = self.grasp_pos;
                self.base.action(obs, target, GRIP_CLOSE)
            }
            LiftStage::Lift => {
                let target = add(self.grasp_pos, [0.0, 0.0, Self::LIFT_HEIGHT]);
                let risen = eef[2] - self.grasp_pos[2];
                let dropped = eef[2] - cube_true[2] > 0.04;
                if risen > 0.05 && (dropped || self.will_regrasp) {
                    self.new_attempt();
                    // A deliberate regrasp happens once per episode.
                    self.will_regrasp = false;
                    return self.base.action(obs, add(eef, [0.0, 0.0, 0.02]), GRIP_OPEN);
                }
                self.base.action(obs, target, GRIP_CLOSE)
            }
        }
    }

    fn stage(&self) -> &'static str {
        match self.stage {
            LiftStage::Approach => "approach",
            LiftStage::Descend => "descend",
            LiftStage::Close => "close",
            LiftStage::Lift => "lift",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CanStage {
    Approach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Release,
    Retreat,
}

/// PickPlaceCan: above the can → descend → close → lift → carry over the target bin → lower
/// → release → retreat (success needs the eef over ~4 cm from the can).
///
/// - approach: eef 10 cm above the can, open; next within 1 cm xy, 2 cm z.
/// - descend: eef to the can centre; next within 1 cm, or after 40 steps.
/// - close: hold, closing, for `close_steps` steps.
/// - lift: eef up to `CARRY_Z`, closed; next within 3 cm in z. Back to approach (open) if
///   the can is not in the hand or on a deliberate regrasp.
/// - carry: eef to `CARRY_Z` over the target bin centre; next within 2 cm xy. Back to
///   approach if the can falls out on the way.
/// - lower: eef down to 15 cm above the bin centre; next within 3 cm in xy and z, or after
///   30 steps.
/// - release: open for 5 steps.
/// - retreat: eef up to `CARRY_Z` over the bin, open; stays there.
pub struct CanController {
    base: Staged,
    stage: CanStage,
    bin: V3,
    offset: V3,
    will_regrasp: bool,
    grasp_pos: V3,
}

impl CanController {
    const APPROACH_HEIGHT: f64 = 0.10;
    const CARRY_Z: f64 = 1.05;
    const RELEASE_HEIGHT: f64 = 0.15;
    const RELEASE_STEPS: u32 = 5;

    pub fn new(skill: Skill, obs: &Obs, info: &Info, rng: ChaCha8Rng) -> Result<Self> {
        let bin = info
            .target_bin_pos
            .as_deref()
            .context("the Can controller needs 'target_bin_pos' from the worker's info op")?;
        let obj = info
            .object_slice("Can_pos")
            .context("'Can_pos' is not in the env's object observations")?;
        let base = Staged::new(skill, obs, obj, rng)?;
        let mut c = Self {
            base,
            stage: CanStage::Approach,
            bin: vec3(bin)?,
            offset: [0.0; 3],
            will_regrasp: false,
            grasp_pos: [0.0; 3],
        };
        c.new_attempt();
        Ok(c)
    }

    fn new_attempt(&mut self) {
        self.offset = self.base.offset();
        self.will_regrasp = self.base.rng.random::<f64>() < self.base.skill.regrasp_prob;
        self.goto(CanStage::Approach);
    }

    fn goto(&mut self, stage: CanStage) {
        self.stage = stage;
        self.base.stage_steps = 0;
    }

    fn holding(&self, obs: &Obs) -> Result<bool> {
        Ok(norm(&sub(eef_pos(obs)?, self.base.object_pos(obs)?)) < 0.05)
    }
}

impl Controller for CanController {
    fn act(&mut self, obs: &Obs) -> Result<[f64; 7]> {
        self.base.stage_steps += 1;
        let eef = eef_pos(obs)?;
        let can = add(self.base.object_pos(obs)?, self.offset);
        match self.stage {
            CanStage::Approach => {
                let target = add(can, [0.0, 0.0, Self::APPROACH_HEIGHT]);
                let err = sub(target, eef);
                if norm(&err[..2]) < 0.01 && err[2].abs() < 0.02 {
                    self.goto(CanStage::Descend);
                }
                self.base.action(obs, target, GRIP_OPEN)
            }
            CanStage::Descend => {
                let target = can;
                if norm(&sub(target, eef)) < 0.01 || self.base.stage_steps > 40 {
                    self.grasp_pos = eef;
                    self.goto(CanStage::Close);
                }
                self.base.action(obs, target, GRIP_OPEN)
            }
            CanStage::Close => {
                if self.base.stage_steps >= self.base.skill.close_steps {
                    self.goto(CanStage::Lift);
                }
                let target = self.grasp_pos;
                self.base.action(obs, target, GRIP_CLOSE)
            }
            CanStage::Lift => {
                let target = [self.grasp_pos[0], self.grasp_pos[1], Self::CARRY_Z];
                let risen = eef[2] - self.grasp_pos[2];
                if risen > 0.05 && (!self.holding(obs)? || self.will_regrasp) {
                    self.new_attempt();
                    self.will_regrasp = false;
                    return self.base.action(obs, add(eef, [0.0, 0.0, 0.02]), GRIP_OPEN);
                }
                if (target[2] - eef[2]).abs() < 0.03 {
                    self.goto(CanStage::Carry);
                }
                self.base.action(obs, target, GRIP_CLOSE)
            }
            CanStage::Carry => {
                let target = [self.bin[0], self.bin[1], Self::CARRY_Z];
                if !self.holding(obs)? {
                    self.new_attempt();
                    return self.base.action(obs, eef, GRIP_OPEN);
                }
                if norm(&sub(target, eef)[..2]) < 0.02 {
                    self.goto(CanStage::Lower);
                }
                self.base.action(obs, target, GRIP_CLOSE)
            }
            CanStage::Lower => {
                let target = add(self.bin, [0.0, 0.0, Self::RELEASE_HEIGHT]);
                let err = sub(target, eef);
                if (norm(&err[..2]) < 0.03 && err[2].abs() < 0.03) || self.base.stage_steps > 30 {
                    self.goto(CanStage::Release);
                }
                self.base.action(obs, target, GRIP_CLOSE)
            }
            CanStage::Release => {
                if self.base.stage_steps >= Self::RELEASE_STEPS {
                    self.goto(CanStage::Retreat);
                }
                self.base.action(obs, eef, GRIP_OPEN)
            }
            CanStage::Retreat => {
                let target = [self.bin[0], self.bin[1], Self::CARRY_Z];
                self.base.action(obs, target, GRIP_OPEN)
            }
        }
    }

    fn stage(&self) -> &'static str {
        match self.stage {
            CanStage::Approach => "approach",
            CanStage::Descend => "descend",
            CanStage::Close => "close",
            CanStage::Lift => "lift",
            CanStage::Carry => "carry",
            CanStage::Lower => "lower",
            CanStage::Release => "release",
            CanStage::Retreat => "retreat",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_error_is_the_axis_angle_between_quaternions() {
        let id = [0.0, 0.0, 0.0, 1.0];
        assert_eq!(rotation_error(id, id), [0.0; 3]);
        // 90 degrees about z.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = rotation_error([0.0, 0.0, h, h], id);
        assert!((r[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12 && r[0].abs() < 1e-12);
        // q and -q are the same rotation.
        let r2 = rotation_error([0.0, 0.0, -h, -h], id);
        assert!((r2[2] - r[2]).abs() < 1e-12);
    }

    #[test]
    fn presets_are_graded_and_unknown_names_are_refused() {
        let ph = preset(Task::Lift, "ph").unwrap();
        assert_eq!((ph.gain, ph.noise_std), (1.0, 0.02));
        let w = operator_skill(Task::Can, "worse", 1).unwrap();
        assert!((w.gain - 0.45 * 1.05).abs() < 1e-12 && w.hesitation_steps == 10);
        assert_ne!(
            operator_skill(Task::Lift, "okay", 0).unwrap(),
            operator_skill(Task::Lift, "okay", 1).unwrap()
        );
        for task in [Task::Lift, Task::Can] {
            // Each mg level is noisier than the one before it.
            let noise: Vec<f64> = MG_LEVELS
                .iter()
                .map(|l| preset(task, l).unwrap().noise_std)
                .collect();
            assert!(noise.windows(2).all(|w| w[0] < w[1]), "{noise:?}");
        }
        assert!(preset(Task::Lift, "mg-5").is_err());
        assert!(preset(Task::Can, "expert").is_err());
    }

    /// Offline Lift observations: eef at `eef` pointing down, the cube at `cube`.
    fn lift_obs(eef: V3, cube: V3) -> Obs {
        let mut object = cube.to_vec();
        object.extend([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        Obs::from([
            ("robot0_eef_pos".to_owned(), eef.to_vec()),
            // 180 degrees about x: the gripper points down.
            ("robot0_eef_quat".to_owned(), vec![1.0, 0.0, 0.0, 0.0]),
            ("object".to_owned(), object),
        ])
    }

    fn lift_info() -> Info {
        serde_json::from_value(serde_json::json!({
            "env_name": "Lift", "task": "lift", "timestep": 0, "control_freq": 20.0,
            "gripper_speed": 0.2, "gripper_action": [0.0], "nq": 16, "nv": 15,
            "free_joint_qvel": [[9, 15]],
            "object_layout": [
                {"name": "cube_pos", "offset": 0, "dim": 3},
                {"name": "cube_quat", "offset": 3, "dim": 4},
                {"name": "gripper_to_cube_pos", "offset": 7, "dim": 3}
            ]
        }))
        .unwrap()
    }

    #[test]
    fn noisy_actions_stay_in_range() {
        let skill = Skill {
            noise_std: 3.0,
            hesitation_prob: 0.5,
            ..Skill::default()
        };
        let obs = lift_obs([0.3, 0.3, 1.2], [0.0, 0.0, 0.82]);
        let mut c = make_controller(Task::Lift, skill, &obs, &lift_info(), 0).unwrap();
        let actions: Vec<[f64; 7]> = (0..200).map(|_| c.act(&obs).unwrap()).collect();
        let all = actions.iter().flatten();
        assert!(all.clone().all(|a| (-1.0..=1.0).contains(a)));
        // The noise is really there: many components end up at the clip bounds.
        assert!(all.filter(|a| a.abs() == 1.0).count() > 200 * 7 / 3);
    }

    #[test]
    fn lift_stages_advance_on_their_thresholds() {
        let cube = [0.0, 0.0, 0.82];
        let start = lift_obs([0.0, 0.0, 0.815], cube);
        let mut c = make_controller(Task::Lift, Skill::default(), &start, &lift_info(), 0).unwrap();
        assert_eq!(c.stage(), "approach");
        // 8 cm above the cube: on to descend, still open.
        let above = lift_obs([0.0, 0.0, 0.90], cube);
        assert_eq!(c.act(&above).unwrap()[6], GRIP_OPEN);
        assert_eq!(c.stage(), "descend");
        // At the grasp depth: close for `close_steps` steps, then lift.
        let at_cube = lift_obs([0.0, 0.0, 0.815], cube);
        c.act(&at_cube).unwrap();
        assert_eq!(c.stage(), "close");
        for _ in 0..Skill::default().close_steps {
            assert_eq!(c.act(&at_cube).unwrap()[6], GRIP_CLOSE);
        }
        assert_eq!(c.stage(), "lift");
        // Lifting moves up; 6 cm up with the cube left on the table is a drop: open, start over.
        assert!(c.act(&at_cube).unwrap()[2] > 0.0);
        let dropped = lift_obs([0.0, 0.0, 0.875], cube);
        assert_eq!(c.act(&dropped).unwrap()[6], GRIP_OPEN);
        assert_eq!(c.stage(), "approach");
    }

    #[test]
    fn an_episode_is_a_function_of_its_seed() {
        let skill = preset(Task::Lift, "mh-worse").unwrap();
        let obs = lift_obs([0.1, -0.1, 1.0], [0.0, 0.0, 0.82]);
        let run = |seed| {
            let mut c = make_controller(Task::Lift, skill, &obs, &lift_info(), seed).unwrap();
            (0..60).map(|_| c.act(&obs).unwrap()).collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn normal_draws_have_unit_variance() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let xs: Vec<f64> = (0..20000).map(|_| normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
