//! AdamW on tch tensors, with its state in the open so a checkpoint can hold it.
//!
//! tch's optimizer wrapper keeps Adam's moments inside libtorch where they cannot be saved, so a
//! resumed run would restart them from zero. This is PyTorch's `AdamW` (decoupled weight decay,
//! bias-corrected moments) written out; weight decay applies to the linear layers' weight
//! matrices only, not to biases, LayerNorm or the positional embedding.

use std::collections::HashMap;

use anyhow::{Context, Result, bail};
use tch::{Kind, Tensor, nn};

#[derive(Debug)]
struct Param {
    name: String,
    value: Tensor,
    decay: bool,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

#[derive(Debug)]
pub struct AdamW {
    params: Vec<Param>,
    /// Updates taken so far (the bias correction's t).
    step: u64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

/// Whether a parameter gets weight decay: the weight matrices of linear layers.
pub fn decays(name: &str, value: &Tensor) -> bool {
    value.dim() == 2 && name.ends_with(".weight")
}

impl AdamW {
    /// Every trainable variable of `vs`, in name order (the order never depends on hashing).
    pub fn new(vs: &nn::VarStore, beta1: f64, beta2: f64, eps: f64, weight_decay: f64) -> Self {
        let mut named: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let params = named
            .into_iter()
            .map(|(name, value)| Param {
                decay: decays(&name, &value),
                exp_avg: value.zeros_like(),
                exp_avg_sq: value.zeros_like(),
                name,
                value,
            })
            .collect();
        Self {
            params,
            step: 0,
            beta1,
            beta2,
            eps,
            weight_decay,
        }
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn zero_grad(&self) {
        for p in &self.params {
            let mut grad = p.value.grad();
            if grad.defined() {
                let _ = grad.detach_().zero_();
            }
        }
    }

    /// The global L2 norm of all gradients; if above `max_norm`, scales every gradient down so
    /// it equals `max_norm` (PyTorch's `clip_grad_norm_`). Returns the norm before clipping.
    pub fn clip_grad_norm(&self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let squares: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| p.value.grad())
                .filter(|g| g.defined())
                .map(|g| g.square().sum(Kind::Float))
                .collect();
            if squares.is_empty() {
                return 0.0;
            }
            let total = Tensor::stack(&squares, 0).sum(Kind::Float).sqrt();
            let norm = total.double_value(&[]);
            let coef = max_norm / (norm + 1e-6);
            if coef < 1.0 {
                for p in &self.params {
                    let mut g = p.value.grad();
                    if g.defined() {
                        let _ = g.g_mul_scalar_(coef);
                    }
                }
            }
            norm
        })
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = lr / bias1;
        tch::no_grad(|| {
            for p in &mut self.params {
                let grad = p.value.grad();
                if !grad.defined() {
                    continue;
                }
                if p.decay && self.weight_decay != 0.0 {
                    let _ = p.value.g_mul_scalar_(1.0 - lr * self.weight_decay);
                }
                let _ = p.exp_avg.lerp_(&grad, 1.0 - self.beta1);
                let _ = p.exp_avg_sq.g_mul_scalar_(self.beta2);
                let _ = p.exp_avg_sq.g_add_(&(grad.square() * (1.0 - self.beta2)));
                let denom = (p.exp_avg_sq.sqrt() / bias2_sqrt) + self.eps;
                let _ = p.value.g_add_(&(&p.exp_avg / denom * (-step_size)));
            }
        });
    }

    /// The moments and the step count as named tensors for a checkpoint
    /// (`adamw.exp_avg.<param>`, `adamw.exp_avg_sq.<param>`, `adamw.step`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for p in &self.params {
            out.push((
                format!("adamw.exp_avg.{}", p.name),
                p.exp_avg.shallow_clone(),
            ));
            out.push((
                format!("adamw.exp_avg_sq.{}", p.name),
                p.exp_avg_sq.shallow_clone(),
            ));
        }
        out.push((
            "adamw.step".to_owned(),
            Tensor::from_slice(&[self.step as i64]),
        ));
        out
    }

    /// Restores what [`AdamW::state`] saved.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let step = tensors
            .get("adamw.step")
            .context("checkpoint has no optimizer state (adamw.step)")?;
        self.step = u64::try_from(step.int64_value(&[0])).context("negative adamw.step")?;
        tch::no_grad(|| -> Result<()> {
            for p in &mut self.params {
                for (slot, target) in [
                    ("exp_avg", &mut p.exp_avg),
                    ("exp_avg_sq", &mut p.exp_avg_sq),
                ] {
                    let key = format!("adamw.{slot}.{}", p.name);
                    let saved = tensors
                        .get(&key)
                        .with_context(|| format!("checkpoint has no `{key}`"))?;
                    if saved.size() != target.size() {
                        bail!(
                            "`{key}` is {:?} in the checkpoint, {:?} in the model",
                            saved.size(),
                            target.size()
                        );
                    }
                    target.copy_(saved);
                }
            }
            Ok(())
        })
    }
}
