//! Context windows: the training samples of a Decision Transformer with context length K.
//!
//! A window starts at every timestep `t` of an episode and covers steps `t .. t+K` (robomimic's
//! `SequenceDataset` with `seq_length=K`, `pad_seq_length=True`, `frame_stack=1`). Token `j` is
//! `obs[t+j] ‖ action[t+j-1] ‖ rtg[t+j]`, built by `dtpipe_core::token` (the runtime's episode
//! contexts use the same functions); which previous actions are zero is the dataset's
//! [`PrevActionRule`]. Past the episode's end the window is padded on the right: padded
//! positions repeat the last valid token and target and are flagged in `pad_mask`, so a model
//! can ignore them.

use dtpipe_core::{Episode, PrevActionRule, write_concatenated_token};

/// Fills windows of `k` tokens from episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ContextWindow {
    pub k: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub prev_action: PrevActionRule,
}

impl ContextWindow {
    pub fn new(k: usize, obs_dim: usize, action_dim: usize, prev_action: PrevActionRule) -> Self {
        assert!(k > 0, "context length must be at least 1");
        Self {
            k,
            obs_dim,
            action_dim,
            prev_action,
        }
    }

    /// D = obs ‖ previous action ‖ rtg.
    pub fn token_dim(&self) -> usize {
        self.obs_dim + self.action_dim + 1
    }

    /// Writes the window starting at `start` into `tokens` (`[k, D]`), `targets` (`[k, A]`) and
    /// `pad_mask` (`[k]`, true = padded). `rtg` is the episode's return-to-go.
    pub fn fill(
        &self,
        episode: &Episode,
        rtg: &[f32],
        start: usize,
        tokens: &mut [f32],
        targets: &mut [f32],
        pad_mask: &mut [bool],
    ) {
        let (d, a) = (self.token_dim(), self.action_dim);
        debug_assert_eq!(tokens.len(), self.k * d);
        debug_assert_eq!(targets.len(), self.k * a);
        debug_assert!(start < episode.len());
        let valid = self.k.min(episode.len() - start);
        for j in 0..valid {
            let t = start + j;
            let before = t.checked_sub(1).map(|p| episode.action_at(p));
            write_concatenated_token(
                &mut tokens[j * d..(j + 1) * d],
                episode.obs_at(t),
                self.prev_action.previous_action(j, before),
                rtg[t],
            );
            targets[j * a..(j + 1) * a].copy_from_slice(episode.action_at(t));
            pad_mask[j] = false;
        }
        for (j, pad) in pad_mask.iter_mut().enumerate().skip(valid) {
            tokens.copy_within((valid - 1) * d..valid * d, j * d);
            targets.copy_within((valid - 1) * a..valid * a, j * a);
            *pad = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// obs_t = (t, 100 + t), a_t = 0.1 · (t + 1).
    fn episode(len: usize) -> Episode {
        Episode {
            source: "ph".into(),
            name: "demo_0".into(),
            filter_keys: vec![],
            obs_dim: 2,
            action_dim: 1,
            obs: (0..len)
                .flat_map(|t| [t as f32, 100.0 + t as f32])
                .collect(),
            actions: (0..len).map(|t| 0.1 * (t + 1) as f32).collect(),
            env_rewards: vec![0.0; len],
            dones: vec![false; len],
        }
    }

    #[test]
    fn tokens_are_obs_previous_action_rtg() {
        let ep = episode(5);
        let rtg: Vec<f32> = (0..5).map(|t| 10.0 - t as f32).collect();
        for (rule, first_prev_action) in [
            (PrevActionRule::Episode, 0.1), // a_0: the window starts at step 1
            (PrevActionRule::Window, 0.0),  // zeroed at every window's first token
        ] {
            let w = ContextWindow::new(3, 2, 1, rule);
            let (mut tok, mut tgt, mut pad) = (vec![0.0; 12], vec![0.0; 3], vec![false; 3]);
            w.fill(&ep, &rtg, 1, &mut tok, &mut tgt, &mut pad);
            #[rustfmt::skip]
            let expected = [
                1.0, 101.0, first_prev_action, 9.0,
                2.0, 102.0, 0.2, 8.0,
                3.0, 103.0, 0.3, 7.0,
            ];
            assert_eq!(tok, expected, "{rule}");
            assert_eq!(tgt, [0.2, 0.3, 0.4]);
            assert_eq!(pad, [false; 3]);
        }
    }

    #[test]
    fn an_episodes_first_token_has_no_previous_action_under_either_rule() {
        let ep = episode(3);
        for rule in [PrevActionRule::Episode, PrevActionRule::Window] {
            let w = ContextWindow::new(2, 2, 1, rule);
            let (mut tok, mut tgt, mut pad) = (vec![9.0; 8], vec![0.0; 2], vec![false; 2]);
            w.fill(&ep, &[0.0; 3], 0, &mut tok, &mut tgt, &mut pad);
            assert_eq!(tok[2], 0.0, "{rule}");
            assert_eq!(tok[6], 0.1, "{rule}");
        }
    }

    #[test]
    fn windows_past_the_end_repeat_the_last_step() {
        let ep = episode(5);
        let rtg = vec![1.0; 5];
        let w = ContextWindow::new(4, 2, 1, PrevActionRule::Window);
        let (mut tok, mut tgt, mut pad) = (vec![0.0; 16], vec![0.0; 4], vec![false; 4]);
        w.fill(&ep, &rtg, 3, &mut tok, &mut tgt, &mut pad);
        assert_eq!(pad, [false, false, true, true]);
        assert_eq!(&tok[8..12], &tok[4..8]);
        assert_eq!(&tok[12..16], &tok[4..8]);
        assert_eq!(&tok[4..8], &[4.0, 104.0, 0.4, 1.0]);
        assert_eq!(tgt, [0.4, 0.5, 0.5, 0.5]);
    }
}
