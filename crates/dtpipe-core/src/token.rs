//! The token: what one timestep of a Decision Transformer's input holds, written in one place.
//!
//! Token `t` is `s_t ‖ a_{t−1} ‖ R̂_t`. The datasets' training windows (`dtpipe-dataset`) and the
//! runtime's episode contexts (`dtpipe-runtime`) both build their tokens with [`write_token`]
//! and [`PrevActionRule::previous_action`], so a policy sees at inference exactly what it was
//! trained on. The rule is chosen at preprocess and recorded in the manifest, the run config and
//! the policy's metadata.

use serde::{Deserialize, Serialize};

/// When a token's previous action is zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PrevActionRule {
    /// Zero only at an episode's first step: the paper's token `s_t ‖ a_{t−1} ‖ R̂_t`, so the
    /// oldest token of a sliding context carries the real `a_{t−K}`.
    #[default]
    Episode,
    /// Zero at every window's first token, wherever the window starts (the seed authors' code).
    /// A runtime following this rule zeroes the oldest token's previous action at every step.
    Window,
}

impl PrevActionRule {
    pub fn name(self) -> &'static str {
        match self {
            PrevActionRule::Episode => "episode",
            PrevActionRule::Window => "window",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "episode" => Some(PrevActionRule::Episode),
            "window" => Some(PrevActionRule::Window),
            _ => None,
        }
    }

    /// The previous action the token at `position` of a window (0 = oldest) carries, given the
    /// action taken at the step before it (`None` at an episode's first step). `None` = zeros.
    pub fn previous_action(self, position: usize, before: Option<&[f32]>) -> Option<&[f32]> {
        match self {
            PrevActionRule::Episode => before,
            PrevActionRule::Window if position == 0 => None,
            PrevActionRule::Window => before,
        }
    }
}

impl std::fmt::Display for PrevActionRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A token's parts, in their order: `obs ‖ prev_action ‖ rtg`.
pub const TOKEN_LAYOUT: [&str; 3] = ["obs", "prev_action", "rtg"];

/// Writes one token's parts into their slots: `obs` and `prev_action` (zeros when `None`) are
/// copied, `rtg` is stored. The runtime's graph takes the parts as three inputs, the training
/// windows store them concatenated; both go through this function.
pub fn write_token(
    obs_out: &mut [f32],
    prev_action_out: &mut [f32],
    rtg_out: &mut f32,
    obs: &[f32],
    prev_action: Option<&[f32]>,
    rtg: f32,
) {
    obs_out.copy_from_slice(obs);
    match prev_action {
        Some(a) => prev_action_out.copy_from_slice(a),
        None => prev_action_out.fill(0.0),
    }
    *rtg_out = rtg;
}

/// [`write_token`] into one concatenated token `[obs_dim + action_dim + 1]`.
pub fn write_concatenated_token(
    token: &mut [f32],
    obs: &[f32],
    prev_action: Option<&[f32]>,
    rtg: f32,
) {
    let s = obs.len();
    let (obs_out, rest) = token.split_at_mut(s);
    let (action_out, rtg_out) = rest.split_at_mut(rest.len() - 1);
    write_token(obs_out, action_out, &mut rtg_out[0], obs, prev_action, rtg);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rules_differ_only_at_a_later_windows_first_token() {
        let a = [0.5f32, -0.5];
        for rule in [PrevActionRule::Episode, PrevActionRule::Window] {
            assert_eq!(rule.previous_action(0, None), None);
            assert_eq!(rule.previous_action(2, Some(&a)), Some(&a[..]));
        }
        assert_eq!(
            PrevActionRule::Episode.previous_action(0, Some(&a)),
            Some(&a[..])
        );
        assert_eq!(PrevActionRule::Window.previous_action(0, Some(&a)), None);
    }

    #[test]
    fn a_concatenated_token_is_obs_then_action_then_rtg() {
        let mut token = [9.0f32; 6];
        write_concatenated_token(&mut token, &[1.0, 2.0, 3.0], Some(&[4.0, 5.0]), 6.0);
        assert_eq!(token, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        write_concatenated_token(&mut token, &[1.0, 2.0, 3.0], None, 7.0);
        assert_eq!(token, [1.0, 2.0, 3.0, 0.0, 0.0, 7.0]);
    }

    #[test]
    fn names_round_trip() {
        for rule in [PrevActionRule::Episode, PrevActionRule::Window] {
            assert_eq!(PrevActionRule::parse(rule.name()), Some(rule));
            let json = serde_json::to_string(&rule).unwrap();
            assert_eq!(json, format!("\"{}\"", rule.name()));
        }
        assert_eq!(PrevActionRule::parse("step"), None);
    }
}
