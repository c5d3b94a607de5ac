//! Plain configuration structs: what a model is and how it is trained. Everything here is serde,
//! so a run's `config.json` (see [`crate::run`]) rebuilds the model without the data; the
//! trainer, the export and the runtime read these same types.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{ContractError, bail};

type Result<T> = std::result::Result<T, ContractError>;

/// The policy's output distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadKind {
    /// Mixture of `modes` tanh-squashed diagonal Gaussians (the seed's head).
    Gmm,
    /// One tanh-squashed diagonal Gaussian.
    Gaussian,
    /// tanh(linear), trained with MSE.
    Deterministic,
}

impl HeadKind {
    pub const ALL: [HeadKind; 3] = [HeadKind::Gmm, HeadKind::Gaussian, HeadKind::Deterministic];

    pub fn name(self) -> &'static str {
        match self {
            HeadKind::Gmm => "gmm",
            HeadKind::Gaussian => "gaussian",
            HeadKind::Deterministic => "deterministic",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|h| h.name() == name)
    }

    /// The exported graph's outputs, in order: each name and its dims after `[batch, seq]`, for
    /// a policy with `modes` components M and `action_dim` A.
    pub fn outputs(self, modes: usize, action_dim: usize) -> Vec<(&'static str, Vec<usize>)> {
        let (m, a) = (modes, action_dim);
        match self {
            HeadKind::Gmm => vec![
                ("means", vec![m, a]),
                ("log_stds", vec![m, a]),
                ("logits", vec![m]),
            ],
            HeadKind::Gaussian => vec![("mean", vec![a]), ("log_std", vec![a])],
            HeadKind::Deterministic => vec![("action", vec![a])],
        }
    }

    /// The output names only.
    pub fn output_names(self) -> Vec<&'static str> {
        self.outputs(1, 1).into_iter().map(|(n, _)| n).collect()
    }

    /// The graph's act outputs (policy format 3 on), in order: the same parameters at each
    /// window's last valid position only, each name (`<output>_last`) and its dims after
    /// `[batch]`. A runtime that needs only the next action runs these, which spares the last
    /// block's queries, feed-forward and the head at every other position.
    pub fn last_outputs(self, modes: usize, action_dim: usize) -> Vec<(&'static str, Vec<usize>)> {
        let (m, a) = (modes, action_dim);
        match self {
            HeadKind::Gmm => vec![
                ("means_last", vec![m, a]),
                ("log_stds_last", vec![m, a]),
                ("logits_last", vec![m]),
            ],
            HeadKind::Gaussian => vec![("mean_last", vec![a]), ("log_std_last", vec![a])],
            HeadKind::Deterministic => vec![("action_last", vec![a])],
        }
    }

    /// The act output names only, in the order of [`Self::output_names`] (each is its
    /// per-position output's name with `_last`).
    pub fn last_output_names(self) -> Vec<&'static str> {
        self.last_outputs(1, 1)
            .into_iter()
            .map(|(n, _)| n)
            .collect()
    }
}

/// Which policy family is trained; the baselines share the DT's code path and differ only in
/// context length, which token parts the model sees, and which episodes it trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Decision Transformer: K tokens of obs ‖ previous action ‖ RTG.
    Dt,
    /// The paper's "Naive BC": K = 1, RTG and previous action hidden.
    Bc,
    /// BC with the previous action as input (RTG hidden).
    BcAction,
    /// BC on the top fraction of training episodes by return.
    FilteredBc,
    /// Return-conditioned BC: K = 1, obs and RTG, the previous action hidden (with it, K = 1
    /// is DT-1).
    Rcbc,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::Dt,
        Method::Bc,
        Method::BcAction,
        Method::FilteredBc,
        Method::Rcbc,
    ];

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    pub fn name(self) -> &'static str {
        match self {
            Method::Dt => "dt",
            Method::Bc => "bc",
            Method::BcAction => "bc-action",
            Method::FilteredBc => "filtered-bc",
            Method::Rcbc => "rcbc",
        }
    }

    /// Context lengths other than the DT's are fixed to one token.
    pub fn fixed_context(self) -> Option<usize> {
        match self {
            Method::Dt => None,
            _ => Some(1),
        }
    }

    pub fn sees_prev_action(self) -> bool {
        matches!(self, Method::Dt | Method::BcAction)
    }

    pub fn sees_rtg(self) -> bool {
        matches!(self, Method::Dt | Method::Rcbc)
    }

    /// Raised when a method's definition changes what its runs learn; above 0 it goes into
    /// the key of every run of the method (`dtpipe experiment`), so that a run trained under
    /// the old definition is never taken for one of the new. Revision 1 of `rcbc` hides the
    /// previous action (revision 0 saw it, and so was DT-1 under another name).
    pub fn revision(self) -> u32 {
        match self {
            Method::Rcbc => 1,
            _ => 0,
        }
    }

    /// The head each method uses unless told otherwise (the paper's BC is Gaussian).
    pub fn default_head(self) -> HeadKind {
        match self {
            Method::Dt | Method::Rcbc => HeadKind::Gmm,
            Method::Bc | Method::BcAction | Method::FilteredBc => HeadKind::Gaussian,
        }
    }
}

/// Transformer sizes. `tiny` is for tests; `small` and `large` are the paper's Lift-All and
/// Can-All models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    Tiny,
    Small,
    Large,
}

impl Preset {
    /// (d_model, d_ff, layers, heads).
    pub fn sizes(self) -> (usize, usize, usize, usize) {
        match self {
            Preset::Tiny => (32, 64, 2, 2),
            Preset::Small => (200, 800, 3, 8),
            Preset::Large => (512, 2048, 4, 8),
        }
    }
}

/// Everything that fixes the network's shape and behaviour. Normalization constants live in
/// [`Normalization`] beside it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub obs_dim: usize,
    pub action_dim: usize,
    /// obs ‖ previous action ‖ rtg.
    pub token_dim: usize,
    /// Context length K: the positional embedding has K rows.
    pub context: usize,
    pub d_model: usize,
    pub d_ff: usize,
    pub layers: usize,
    pub heads: usize,
    pub head: HeadKind,
    /// GMM modes (ignored by the other heads).
    pub modes: usize,
    /// Bounds of the log standard deviation, reached smoothly through tanh.
    pub log_std_min: f64,
    pub log_std_max: f64,
    pub dropout_embedding: f64,
    pub dropout_ff: f64,
    pub dropout_qkv: f64,
    pub dropout_attention: f64,
    /// Whether the previous-action and RTG parts of a token reach the network (zeroed otherwise).
    pub use_prev_action: bool,
    pub use_rtg: bool,
}

impl ModelConfig {
    pub fn new(
        preset: Preset,
        obs_dim: usize,
        action_dim: usize,
        context: usize,
        head: HeadKind,
    ) -> Self {
        let (d_model, d_ff, layers, heads) = preset.sizes();
        Self {
            obs_dim,
            action_dim,
            token_dim: obs_dim + action_dim + 1,
            context,
            d_model,
            d_ff,
            layers,
            heads,
            head,
            modes: 5,
            log_std_min: -5.0,
            log_std_max: 2.0,
            dropout_embedding: 0.05,
            dropout_ff: 0.05,
            dropout_qkv: 0.05,
            dropout_attention: 0.0,
            use_prev_action: true,
            use_rtg: true,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.token_dim != self.obs_dim + self.action_dim + 1 {
            bail!(
                "token_dim {} is not obs_dim {} + action_dim {} + 1",
                self.token_dim,
                self.obs_dim,
                self.action_dim
            );
        }
        if self.context == 0 || self.d_model == 0 || self.layers == 0 || self.heads == 0 {
            bail!("context, d_model, layers and heads must all be positive");
        }
        if !self.d_model.is_multiple_of(self.heads) {
            bail!(
                "d_model {} is not divisible by heads {}",
                self.d_model,
                self.heads
            );
        }
        if self.head == HeadKind::Gmm && self.modes == 0 {
            bail!("a GMM head needs at least one mode");
        }
        if self.log_std_min >= self.log_std_max {
            bail!("log_std_min must be below log_std_max");
        }
        for (name, p) in [
            ("dropout_embedding", self.dropout_embedding),
            ("dropout_ff", self.dropout_ff),
            ("dropout_qkv", self.dropout_qkv),
            ("dropout_attention", self.dropout_attention),
        ] {
            if !(0.0..1.0).contains(&p) {
                bail!("{name} = {p} is not in [0, 1)");
            }
        }
        Ok(())
    }
}

/// Per-dimension affine normalization of a raw token, fixed from the dataset's statistics:
/// `(x - mean) / std`, then the hidden parts multiplied by zero. RTG is z-scored with the
/// training split's RTG mean and std like every other dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub mean: Vec<f32>,
    /// Already floored at `std_floor`.
    pub std: Vec<f32>,
    pub std_floor: f32,
    /// 1 where the token dimension reaches the network, 0 where the method hides it.
    pub input_mask: Vec<f32>,
}

impl Normalization {
    /// No-op normalization (for tests and benchmarks on synthetic tensors).
    pub fn identity(config: &ModelConfig) -> Self {
        let d = config.token_dim;
        Self {
            mean: vec![0.0; d],
            std: vec![1.0; d],
            std_floor: 0.0,
            input_mask: input_mask(config),
        }
    }
}

/// The mask of token dimensions that a model with `config` sees.
pub fn input_mask(config: &ModelConfig) -> Vec<f32> {
    let (s, a) = (config.obs_dim, config.action_dim);
    let mut mask = vec![1.0; config.token_dim];
    if !config.use_prev_action {
        mask[s..s + a].fill(0.0);
    }
    if !config.use_rtg {
        mask[s + a] = 0.0;
    }
    mask
}

/// Learning-rate shape after warmup.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    Constant,
    /// Cosine decay to zero at the last step.
    Cosine,
}

/// The DT's context length K when none is given (the seed's Lift model).
pub const DEFAULT_CONTEXT: usize = 20;

/// How the model is trained. Defaults are the seed's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub warmup_steps: u64,
    pub schedule: Schedule,
    pub grad_clip: f64,
    pub seed: u64,
    pub log_every: u64,
    /// Validation loss every this many steps (and at the end).
    pub eval_every: u64,
    /// Checkpoint `last` every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Also keep a checkpoint `step-N` at every multiple N of this (0: none), for learning
    /// curves from rollouts (`dtpipe experiment`).
    #[serde(default)]
    pub keep_every: u64,
    /// Rows held in the shuffle buffer (rounded up to whole Parquet row groups).
    pub shuffle_buffer: usize,
    /// Batches prepared ahead by the loader thread.
    pub prefetch: usize,
    /// At most this many held-out windows are scored for the validation loss.
    pub max_valid_windows: usize,
    /// filtered-bc: the fraction of training episodes kept, best returns first.
    pub filter_top: f64,
    /// Per-source repeats: every training window of source `tag` is in each epoch this many
    /// times (sources not named: once). Shifts the mixture towards the named sources without
    /// dropping any window of the others; empty for the data as it is.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub oversample: BTreeMap<String, u32>,
    /// Decay of an exponential moving average of the weights (0: none). With it, the policy a
    /// checkpoint holds (`model.*`: what validation scores, `best` picks and the export reads)
    /// is the average, not the last iterate; see [`TrainConfig::ema_decay_at`].
    #[serde(default)]
    pub ema_decay: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch: 256,
            lr: 5e-4,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 2000,
            schedule: Schedule::Constant,
            grad_clip: 5.0,
            seed: 0,
            log_every: 10,
            eval_every: 500,
            checkpoint_every: 1000,
            keep_every: 0,
            shuffle_buffer: 32_768,
            prefetch: 4,
            max_valid_windows: 8192,
            filter_top: 0.1,
            oversample: BTreeMap::new(),
            ema_decay: 0.0,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 {
            bail!("steps and batch must be positive");
        }
        if self.lr.is_nan() || self.lr <= 0.0 {
            bail!("lr must be positive");
        }
        if self.log_every == 0 || self.eval_every == 0 || self.checkpoint_every == 0 {
            bail!("log_every, eval_every and checkpoint_every must be positive");
        }
        if !(self.filter_top > 0.0 && self.filter_top <= 1.0) {
            bail!("filter_top = {} is not in (0, 1]", self.filter_top);
        }
        if self.prefetch == 0 {
            bail!("prefetch must be at least 1");
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            bail!(
                "ema_decay = {} is not in [0, 1) (0 turns the weight average off)",
                self.ema_decay
            );
        }
        check_oversample(&self.oversample)
    }

    /// Learning rate at optimizer step `step` (0-based): linear warmup from lr/warmup, then
    /// constant or cosine.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            Schedule::Constant => self.lr,
            Schedule::Cosine => {
                let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
                self.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }

    /// The weight average's decay after `updates` optimizer steps: `ema_decay`, ramped in as
    /// min(ema_decay, (1 + t) / (10 + t)) so that the first steps' weights (the random
    /// initialization) do not linger in the average (TensorFlow's `num_updates` rule).
    pub fn ema_decay_at(&self, updates: u64) -> f64 {
        let t = updates as f64;
        self.ema_decay.min((1.0 + t) / (10.0 + t))
    }
}

/// `ph=10,mh=5` → {mh: 5, ph: 10}: the text form of [`TrainConfig::oversample`] (the
/// `--oversample` flag and the config files).
pub fn parse_oversample(text: &str) -> Result<BTreeMap<String, u32>> {
    let mut out = BTreeMap::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let Some((tag, n)) = part.split_once('=') else {
            bail!("oversample `{part}`: expected TAG=N (e.g. ph=10,mh=5)");
        };
        let tag = tag.trim();
        let Ok(repeats) = n.trim().parse::<u32>() else {
            bail!("oversample `{part}`: N must be a whole number of repeats");
        };
        if tag.is_empty() || out.insert(tag.to_owned(), repeats).is_some() {
            bail!("oversample `{text}`: every source tag once, none empty");
        }
    }
    if out.is_empty() {
        bail!("oversample `{text}`: name at least one TAG=N (e.g. ph=10,mh=5)");
    }
    check_oversample(&out)?;
    Ok(out)
}

/// Repeats within 1..=[`MAX_OVERSAMPLE`], however the map was written (flag or config file).
fn check_oversample(oversample: &BTreeMap<String, u32>) -> Result<()> {
    match oversample
        .iter()
        .find(|(_, n)| !(1..=MAX_OVERSAMPLE).contains(*n))
    {
        Some((tag, n)) => bail!(
            "oversample {tag}={n}: repeats go from 1 to {MAX_OVERSAMPLE} (train on fewer \
             sources by leaving them out of the dataset)"
        ),
        None => Ok(()),
    }
}

/// The most repeats one source may get: more would let a single row group outgrow the shuffle
/// buffer many times over (the buffer holds whole row groups, repeats included).
pub const MAX_OVERSAMPLE: u32 = 1000;

/// The inverse of [`parse_oversample`], tags in order (`mh=5,ph=10`); empty for none.
pub fn oversample_text(oversample: &BTreeMap<String, u32>) -> String {
    oversample
        .iter()
        .map(|(tag, n)| format!("{tag}={n}"))
        .collect::<Vec<_>>()
        .join(",")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each baseline must be a different policy from DT-1 (K = 1, obs ‖ previous action ‖ RTG,
    /// GMM head, every episode) and from every other baseline, or a grid's two rows would
    /// train the same model under two names.
    #[test]
    fn no_two_methods_train_the_same_policy_at_k_1() {
        let what = |m: Method| {
            (
                m.sees_prev_action(),
                m.sees_rtg(),
                m.default_head(),
                m == Method::FilteredBc,
            )
        };
        for (i, a) in Method::ALL.into_iter().enumerate() {
            for b in Method::ALL.into_iter().skip(i + 1) {
                assert_ne!(what(a), what(b), "{a:?} and {b:?} at K = 1");
            }
        }
        assert!(Method::Rcbc.sees_rtg() && !Method::Rcbc.sees_prev_action());
    }

    #[test]
    fn oversample_text_round_trips_and_bad_text_is_refused() {
        let parsed = parse_oversample("ph=10, mh=5").unwrap();
        assert_eq!(
            parsed,
            BTreeMap::from([("mh".into(), 5), ("ph".into(), 10)])
        );
        assert_eq!(oversample_text(&parsed), "mh=5,ph=10");
        assert_eq!(parse_oversample(&oversample_text(&parsed)).unwrap(), parsed);
        for bad in [
            "",
            ",",
            "ph",
            "ph=0",
            "ph=1001",
            "ph=1.5",
            "ph=2,ph=3",
            "=2",
        ] {
            let e = parse_oversample(bad).unwrap_err().to_string();
            assert!(e.contains("oversample"), "{bad}: {e}");
        }
        let config = TrainConfig {
            oversample: BTreeMap::from([("mg".into(), 0)]),
            ..TrainConfig::default()
        };
        assert!(config.validate().unwrap_err().to_string().contains("mg=0"));
    }

    #[test]
    fn warmup_rises_linearly_then_holds() {
        let c = TrainConfig {
            warmup_steps: 4,
            lr: 1.0,
            ..TrainConfig::default()
        };
        let lrs: Vec<f64> = (0..6).map(|s| c.lr_at(s)).collect();
        assert_eq!(lrs, vec![0.25, 0.5, 0.75, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn cosine_ends_at_zero() {
        let c = TrainConfig {
            warmup_steps: 0,
            steps: 10,
            lr: 1.0,
            schedule: Schedule::Cosine,
            ..TrainConfig::default()
        };
        assert!((c.lr_at(0) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(5) - 0.5).abs() < 1e-12);
        assert!(c.lr_at(10).abs() < 1e-12);
    }

    #[test]
    fn the_weight_average_ramps_in_and_is_checked() {
        let c = TrainConfig {
            ema_decay: 0.999,
            ..TrainConfig::default()
        };
        assert!((c.ema_decay_at(0) - 0.1).abs() < 1e-12);
        assert!((c.ema_decay_at(90) - 0.91).abs() < 1e-12);
        assert_eq!(c.ema_decay_at(1_000_000), 0.999);
        c.validate().unwrap();
        for bad in [1.0, -0.1, f64::NAN] {
            let c = TrainConfig {
                ema_decay: bad,
                ..TrainConfig::default()
            };
            assert!(c.validate().is_err(), "{bad}");
        }
        // Runs written before the average existed have none.
        let mut old = serde_json::to_value(TrainConfig::default()).unwrap();
        old.as_object_mut().unwrap().remove("ema_decay");
        let old: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(old.ema_decay, 0.0);
    }

    #[test]
    fn methods_hide_what_they_should() {
        let mut c = ModelConfig::new(Preset::Tiny, 3, 2, 1, HeadKind::Gaussian);
        c.use_prev_action = Method::Bc.sees_prev_action();
        c.use_rtg = Method::Bc.sees_rtg();
        assert_eq!(input_mask(&c), vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        c.use_prev_action = Method::BcAction.sees_prev_action();
        c.use_rtg = Method::BcAction.sees_rtg();
        assert_eq!(input_mask(&c), vec![1.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn heads_must_divide_width() {
        let mut c = ModelConfig::new(Preset::Small, 19, 7, 20, HeadKind::Gmm);
        assert!(c.validate().is_ok());
        c.heads = 7;
        assert!(c.validate().is_err());
    }
}
