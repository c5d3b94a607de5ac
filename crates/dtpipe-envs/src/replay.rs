//! One-step replay: the check that a recorded demo is physically consistent.
//!
//! For every step t of a demo: `reset_to(s_t)` (the demo's `model_file` at its first step,
//! `initial_state = s_0` so the OSC nullspace target is the episode's, and the gripper's ramp
//! value before step t), `step(a_t)`, then compare the resulting state with `s_{t+1}` (qpos and
//! qvel; the last step has no successor) and the resulting obs with `next_obs[t]`.
//!
//! The gripper ramp is computed from the recorded actions as robosuite's Panda gripper does:
//! `g_0 = 0`, `g_{t+1} = clip(g_t + speed · sign(a_t[6]), -1, 1)` with `speed` from the
//! worker's `info` (0.2), sent as `[-g, g]` (`[0.0]` at a fresh reset).
//!
//! Files `dtpipe collect` writes replay exactly: every state and obs value equal. Collection
//! steps in the sim the stored `model_file` compiles to (the protocol's `reset` with
//! `rebuild`), and the replay goes through a demo's steps in order, rebuilding the model at the
//! first only, so MuJoCo's solver warm start (held by no flattened state) carries over as it
//! did while recording.
//!
//! Files recorded in the sim a reset built (robomimic's way) differ from their own
//! `model_file` in its rounded digits. For them the tolerances: [`STATE_TOLERANCE`] on the max
//! abs error of qpos and of the robot's qvel, [`OBJECT_VELOCITY_TOLERANCE`] on the velocities
//! of free joints (loose objects), and [`OBS_TOLERANCE`] on the max abs obs error. Most such
//! steps replay to ~1e-7–1e-6 (`robot0_joint_acc` to ~4e-5, as accelerations amplify small
//! state differences), contact-rich ones to ~1e-4 in qpos and up to ~1 in a free object's
//! velocity. The state tolerance, 1e-3, sits above that and below the replay faults it must
//! catch: a wrong nullspace target (no `initial_state`, ~5e-3 per the worker protocol), a
//! wrong gripper ramp (~0.1), a changed action.

use anyhow::{Context, Result, bail};

use crate::collect::ObsSeries;
use crate::worker::{ResetTo, Worker};

/// Largest allowed max-abs error between the replayed and the recorded next state: every qpos
/// and the qvel of every joint that is not a free joint.
pub const STATE_TOLERANCE: f64 = 1e-3;
/// Largest allowed max-abs error of a free joint's velocities (a loose object's). In a file
/// recorded outside its own `model_file`'s sim these move most at contacts (measured up to
/// 0.17 on noisy Can mg rollouts, while every qpos of the same steps replayed within 1.4e-4);
/// the positions they integrate to are held to [`STATE_TOLERANCE`] at the same step.
pub const OBJECT_VELOCITY_TOLERANCE: f64 = 1.0;
/// Largest allowed max-abs error between the replayed and the recorded next obs, any key.
pub const OBS_TOLERANCE: f64 = 1e-2;

/// A recorded demo, as much as the replay needs.
pub struct ReplayDemo<'a> {
    pub name: &'a str,
    pub model_xml: &'a str,
    pub len: usize,
    pub state_dim: usize,
    /// `[T, state_dim]`.
    pub states: &'a [f64],
    /// `[T, action_dim]`.
    pub actions: &'a [f64],
    pub action_dim: usize,
    pub next_obs: &'a ObsSeries,
}

/// Errors of one replayed step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepError {
    pub step: usize,
    /// Max abs difference from `s_{t+1}` over qpos and non-free-joint qvel; `None` at the last
    /// step.
    pub state: Option<f64>,
    /// Max abs difference over the free joints' qvel; `None` at the last step.
    pub object_velocity: Option<f64>,
    /// Max abs difference from `next_obs[t]`, over all keys.
    pub obs: f64,
    /// The obs key with the largest difference.
    pub obs_key: String,
}

impl StepError {
    /// Every value equal: the state, the free objects' velocities and the obs.
    pub fn is_exact(&self) -> bool {
        self.state.is_none_or(|s| s == 0.0)
            && self.object_velocity.is_none_or(|v| v == 0.0)
            && self.obs == 0.0
    }

    /// Within [`STATE_TOLERANCE`], [`OBJECT_VELOCITY_TOLERANCE`] and [`OBS_TOLERANCE`].
    pub fn is_within_tolerance(&self) -> bool {
        self.state.is_none_or(|s| s <= STATE_TOLERANCE)
            && self
                .object_velocity
                .is_none_or(|v| v <= OBJECT_VELOCITY_TOLERANCE)
            && self.obs <= OBS_TOLERANCE
    }
}

/// A whole file's replay: every step's errors, tagged with the index of its demo.
#[derive(Debug, Clone, Default)]
pub struct ReplaySummary {
    pub steps: Vec<(usize, StepError)>,
}

impl ReplaySummary {
    pub fn exact_steps(&self) -> usize {
        self.steps.iter().filter(|(_, e)| e.is_exact()).count()
    }

    /// The steps over tolerance, in replay order.
    pub fn over_tolerance(&self) -> Vec<&(usize, StepError)> {
        self.steps
            .iter()
            .filter(|(_, e)| !e.is_within_tolerance())
            .collect()
    }

    pub fn state_errors(&self) -> Vec<f64> {
        self.steps.iter().filter_map(|(_, e)| e.state).collect()
    }

    pub fn object_velocity_errors(&self) -> Vec<f64> {
        self.steps
            .iter()
            .filter_map(|(_, e)| e.object_velocity)
            .collect()
    }

    pub fn obs_errors(&self) -> Vec<f64> {
        self.steps.iter().map(|(_, e)| e.obs).collect()
    }
}

/// `p50 … p90 … p99 … max …` of `values` (nearest rank), or `-` when there are none.
pub fn percentiles(mut values: Vec<f64>) -> String {
    if values.is_empty() {
        return "-".into();
    }
    values.sort_by(f64::total_cmp);
    let at = |p: f64| values[((values.len() - 1) as f64 * p).round() as usize];
    format!(
        "p50 {:.2e}  p90 {:.2e}  p99 {:.2e}  max {:.2e}",
        at(0.5),
        at(0.9),
        at(0.99),
        at(1.0)
    )
}

/// The gripper ramp before each step, from the recorded gripper actions.
pub fn gripper_ramp(actions: &[f64], action_dim: usize, speed: f64) -> Vec<f64> {
    let mut g = 0.0f64;
    let mut out = Vec::with_capacity(actions.len() / action_dim.max(1));
    for a in actions.chunks_exact(action_dim) {
        out.push(g);
        let grip = a[action_dim - 1];
        let sign = if grip > 0.0 {
            1.0
        } else if grip < 0.0 {
            -1.0
        } else {
            0.0
        };
        g = (g + speed * sign).clamp(-1.0, 1.0);
    }
    out
}

/// Replays `demo` one step at a time on a worker whose env was built from the file's env_args.
pub fn replay_demo(worker: &mut Worker, demo: &ReplayDemo) -> Result<Vec<StepError>> {
    if demo.len == 0 {
        return Ok(Vec::new());
    }
    let s0 = &demo.states[..demo.state_dim];
    // The speed is a property of the gripper model; ask the env, after building the demo's model.
    let mut errors = Vec::with_capacity(demo.len);
    let mut ramp: Vec<f64> = Vec::new();
    let mut layout = StateLayout::default();
    for t in 0..demo.len {
        let state = &demo.states[t * demo.state_dim..(t + 1) * demo.state_dim];
        let g = ramp.get(t).copied().unwrap_or(0.0);
        let gripper: Vec<f64> = if t == 0 { vec![0.0] } else { vec![-g, g] };
        worker
            .reset_to(&ResetTo {
                state,
                model_xml: (t == 0).then_some(demo.model_xml),
                initial_state: Some(s0),
                gripper_action: Some(&gripper),
            })
            .with_context(|| format!("{}: reset_to step {t}", demo.name))?;
        if t == 0 {
            let info = worker.info()?;
            ramp = gripper_ramp(demo.actions, demo.action_dim, info.gripper_speed);
            layout = StateLayout {
                nq: info.nq,
                free_joint_qvel: info.free_joint_qvel,
            };
        }
        let action = &demo.actions[t * demo.action_dim..(t + 1) * demo.action_dim];
        let step = worker
            .step(action)
            .with_context(|| format!("{}: step {t}", demo.name))?;
        let (state_err, object_velocity) = if t + 1 < demo.len {
            let next = &demo.states[(t + 1) * demo.state_dim..(t + 2) * demo.state_dim];
            if step.state.len() != next.len() {
                bail!(
                    "{}: the env's state has {} values, the file's {}",
                    demo.name,
                    step.state.len(),
                    next.len()
                );
            }
            let (state, objects) = layout.errors(&step.state, next);
            (Some(state), Some(objects))
        } else {
            (None, None)
        };
        let mut obs_err = 0.0f64;
        let mut obs_key = String::new();
        for (key, (dim, values)) in demo.next_obs {
            let recorded = &values[t * dim..(t + 1) * dim];
            let got = step
                .obs
                .get(key)
                .with_context(|| format!("{}: the env has no obs key `{key}`", demo.name))?;
            if got.len() != *dim {
                bail!(
                    "{}: obs `{key}` has {} values in the env, {dim} in the file",
                    demo.name,
                    got.len()
                );
            }
            let e = max_abs(got, recorded);
            if e > obs_err || obs_key.is_empty() {
                obs_err = obs_err.max(e);
                obs_key = key.clone();
            }
        }
        errors.push(StepError {
            step: t,
            state: state_err,
            object_velocity,
            obs: obs_err,
            obs_key,
        });
    }
    Ok(errors)
}

/// Where the free joints' velocities sit in a flattened state `[time, qpos (nq), qvel]`.
#[derive(Debug, Clone, Default)]
struct StateLayout {
    nq: usize,
    free_joint_qvel: Vec<[usize; 2]>,
}

impl StateLayout {
    /// (max abs error over qpos and non-free qvel, max abs error over free-joint qvel).
    fn errors(&self, got: &[f64], want: &[f64]) -> (f64, f64) {
        let qvel_start = 1 + self.nq;
        let free = |i: usize| {
            i >= qvel_start
                && self
                    .free_joint_qvel
                    .iter()
                    .any(|r| (r[0]..r[1]).contains(&(i - qvel_start)))
        };
        let (mut state, mut objects) = (0.0f64, 0.0f64);
        // Index 0 is the sim time.
        for (i, (x, y)) in got.iter().zip(want).enumerate().skip(1) {
            let e = (x - y).abs();
            if free(i) {
                objects = objects.max(e);
            } else {
                state = state.max(e);
            }
        }
        (state, objects)
    }
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_joint_velocities_are_measured_apart() {
        // time, qpos (nq = 3), qvel (nv = 8): a 2-dof robot and one free joint at qvel 2..8.
        let layout = StateLayout {
            nq: 3,
            free_joint_qvel: vec![[2, 8]],
        };
        let want = vec![0.0; 12];
        let mut got = want.clone();
        got[0] = 9.0; // time is ignored
        got[2] = 1e-4; // qpos
        got[5] = 2e-4; // robot qvel
        got[9] = 0.3; // the object's angular velocity
        assert_eq!(layout.errors(&got, &want), (2e-4, 0.3));
        got[1] = 5e-3;
        assert_eq!(layout.errors(&got, &want).0, 5e-3);
    }

    #[test]
    fn gripper_ramp_follows_the_sign_of_the_command() {
        let actions = [
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        ]
        .concat();
        let r = gripper_ramp(&actions, 7, 0.2);
        assert_eq!(r.len(), 4);
        assert_eq!(r[0], 0.0);
        assert!((r[1] + 0.2).abs() < 1e-15);
        assert!(r[2].abs() < 1e-15 && r[3].abs() < 1e-15);
        let closing = [[0.0; 6].as_slice(), &[1.0]].concat().repeat(8);
        assert_eq!(*gripper_ramp(&closing, 7, 0.3).last().unwrap(), 1.0);
    }
}
