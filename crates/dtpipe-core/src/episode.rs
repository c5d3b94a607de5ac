//! One demonstration, flattened to the arrays every later stage uses.

/// A demonstration as dtpipe uses it: observations already concatenated in the selected key order.
///
/// Arrays are row-major: `obs` is `[len, obs_dim]`, `actions` is `[len, action_dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Which input the episode came from (`ph`, `mh`, ...). With `name`, identifies the episode.
    pub source: String,
    /// The demo's name in its file (`demo_12`).
    pub name: String,
    /// The filter keys (robomimic masks) that list this demo, sorted.
    pub filter_keys: Vec<String>,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    /// The reward stored in the file for each step (robomimic: the sparse task reward).
    pub env_rewards: Vec<f32>,
    /// The done flags stored in the file.
    pub dones: Vec<bool>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.env_rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.env_rewards.is_empty()
    }

    pub fn obs_at(&self, t: usize) -> &[f32] {
        &self.obs[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    pub fn action_at(&self, t: usize) -> &[f32] {
        &self.actions[t * self.action_dim..(t + 1) * self.action_dim]
    }

    pub fn has_filter_key(&self, key: &str) -> bool {
        self.filter_keys.iter().any(|k| k == key)
    }
}
