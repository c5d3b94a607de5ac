//! Policy heads: the distribution over the 7-dim action at every position.
//!
//! The stochastic heads are tanh-squashed: the network parameterizes a distribution over
//! `u ∈ ℝᴬ` and the action is `a = tanh(u)`, so `log p(a) = log p(u) − Σᵢ log(1 − aᵢ²)`. Targets are
//! clamped to ±0.999 before `atanh`, as robomimic does, since demos hit ±1 exactly.

use tch::nn::Module;
use tch::{Kind, Tensor, nn};

use dtpipe_core::config::{HeadKind, ModelConfig};

/// Targets are clamped to this before atanh.
pub const ACTION_CLAMP: f64 = 0.999;
const LOG_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// The head's parameters per position, `[B, L, …]`.
#[derive(Debug)]
pub enum HeadOutput {
    /// `means`/`log_stds` `[B, L, M, A]` (pre-tanh), `logits` `[B, L, M]`.
    Gmm {
        means: Tensor,
        log_stds: Tensor,
        logits: Tensor,
    },
    /// `[B, L, A]` each (pre-tanh).
    Gaussian { mean: Tensor, log_std: Tensor },
    /// `[B, L, A]`, already in (−1, 1).
    Deterministic { action: Tensor },
}

#[derive(Debug)]
pub struct PolicyHead {
    linear: nn::Linear,
    kind: HeadKind,
    modes: i64,
    action_dim: i64,
    log_std_min: f64,
    log_std_max: f64,
}

impl PolicyHead {
    pub fn new(vs: nn::Path, c: &ModelConfig) -> Self {
        let (m, a) = (c.modes as i64, c.action_dim as i64);
        let out = match c.head {
            HeadKind::Gmm => m * (2 * a + 1),
            HeadKind::Gaussian => 2 * a,
            HeadKind::Deterministic => a,
        };
        Self {
            linear: nn::linear(&vs / "linear", c.d_model as i64, out, Default::default()),
            kind: c.head,
            modes: m,
            action_dim: a,
            log_std_min: c.log_std_min,
            log_std_max: c.log_std_max,
        }
    }

    /// `raw` → log-std smoothly inside [min, max]: min + (max − min)·(tanh(raw) + 1)/2.
    fn bound_log_std(&self, raw: &Tensor) -> Tensor {
        (raw.tanh() + 1.0) * (0.5 * (self.log_std_max - self.log_std_min)) + self.log_std_min
    }

    /// `[B, L, d]` → the head's parameters.
    pub fn forward(&self, h: &Tensor) -> HeadOutput {
        let (b, l, _) = h.size3().expect("h is [B, L, d]");
        let out = self.linear.forward(h);
        let (m, a) = (self.modes, self.action_dim);
        match self.kind {
            HeadKind::Gmm => HeadOutput::Gmm {
                means: out.narrow(-1, 0, m * a).reshape([b, l, m, a]),
                log_stds: self.bound_log_std(&out.narrow(-1, m * a, m * a).reshape([b, l, m, a])),
                logits: out.narrow(-1, 2 * m * a, m),
            },
            HeadKind::Gaussian => HeadOutput::Gaussian {
                mean: out.narrow(-1, 0, a),
                log_std: self.bound_log_std(&out.narrow(-1, a, a)),
            },
            HeadKind::Deterministic => HeadOutput::Deterministic { action: out.tanh() },
        }
    }
}

/// Σᵢ log N(uᵢ; mean, exp(log_std)) over the last dim.
fn diag_normal_log_prob(u: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let z = (u - mean) * (-log_std).exp();
    ((z.square() * -0.5) - log_std - LOG_SQRT_2PI).sum_dim_intlist(-1, false, Kind::Float)
}

impl HeadOutput {
    /// log p(action) per position, `[B, L]`; `actions` `[B, L, A]`. Not defined for the
    /// deterministic head.
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        let a = actions.clamp(-ACTION_CLAMP, ACTION_CLAMP);
        let u = a.atanh();
        let log_det = (a.square().neg() + 1.0)
            .log()
            .sum_dim_intlist(-1, false, Kind::Float);
        let log_p_u = match self {
            HeadOutput::Gmm {
                means,
                log_stds,
                logits,
            } => {
                let per_mode = diag_normal_log_prob(&u.unsqueeze(-2), means, log_stds);
                (logits.log_softmax(-1, Kind::Float) + per_mode).logsumexp(-1, false)
            }
            HeadOutput::Gaussian { mean, log_std } => diag_normal_log_prob(&u, mean, log_std),
            HeadOutput::Deterministic { .. } => {
                panic!("the deterministic head has no likelihood")
            }
        };
        log_p_u - log_det
    }

    /// The per-position loss `[B, L]`: −log p for the stochastic heads, the mean squared error
    /// over action dims for the deterministic one.
    pub fn per_position_loss(&self, actions: &Tensor) -> Tensor {
        match self {
            HeadOutput::Deterministic { action } => {
                (action - actions).square().mean_dim(-1, false, Kind::Float)
            }
            _ => -self.log_prob(actions),
        }
    }

    /// Mean loss over the positions that are not padded (`pad_mask` `[B, L]`, true = padded).
    pub fn loss(&self, actions: &Tensor, pad_mask: &Tensor) -> Tensor {
        let valid = pad_mask.logical_not().to_kind(Kind::Float);
        (self.per_position_loss(actions) * &valid).sum(Kind::Float) / valid.sum(Kind::Float)
    }

    /// The most likely action per position `[B, L, A]`: tanh of the mean of the most likely
    /// mode (GMM), tanh of the mean (Gaussian), the output (deterministic).
    pub fn mode(&self) -> Tensor {
        match self {
            HeadOutput::Gmm { means, logits, .. } => {
                let best = logits.argmax(-1, true); // [B, L, 1]
                let a = means.size()[3];
                let index = best.unsqueeze(-1).expand([-1, -1, 1, a], false);
                means.gather(2, &index, false).squeeze_dim(2).tanh()
            }
            HeadOutput::Gaussian { mean, .. } => mean.tanh(),
            HeadOutput::Deterministic { action } => action.shallow_clone(),
        }
    }

    /// Named output tensors, as the exported graph names them.
    pub fn named(&self) -> Vec<(&'static str, &Tensor)> {
        match self {
            HeadOutput::Gmm {
                means,
                log_stds,
                logits,
            } => vec![("means", means), ("log_stds", log_stds), ("logits", logits)],
            HeadOutput::Gaussian { mean, log_std } => vec![("mean", mean), ("log_std", log_std)],
            HeadOutput::Deterministic { action } => vec![("action", action)],
        }
    }
}
