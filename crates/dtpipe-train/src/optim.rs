//! AdamW on tch tensors, with its state in the open so a checkpoint can hold it.
//!
//! tch's optimizer wrapper keeps Adam's moments inside libtorch where they cannot be saved, so a
//! resumed run would restart them from zero. This is PyTorch's `AdamW` (decoupled weight decay,
//! bias-corrected moments) written out; weight decay applies to the linear layers' weight
//! matrices only, not to biases, LayerNorm or the positional embedding.

use std::collections::HashMap;

use anyhow::{Context, Result, bail};
use tch::{Tensor, nn};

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
        let params = crate::run::trainable_tensors(vs)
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

    /// The parameters, in the order [`AdamW::gradients`] returns their gradients.
    pub fn params(&self) -> Vec<&Tensor> {
        self.params.iter().map(|p| &p.value).collect()
    }

    /// d loss / d parameter for every parameter, as fresh tensors. Unlike `backward()`, nothing
    /// accumulates into `.grad`, so there is nothing to zero (PyTorch's `set_to_none`) and no
    /// extra pass over the gradients.
    pub fn gradients(&self, loss: &Tensor) -> Vec<Tensor> {
        Tensor::run_backward(&[loss], &self.params(), false, false)
    }

    /// The global L2 norm of `grads`; if above `max_norm`, scales them in place so it equals
    /// `max_norm` (PyTorch's `clip_grad_norm_`). Returns the norm before clipping.
    pub fn clip_grad_norm(grads: &mut [Tensor], max_norm: f64) -> f64 {
        tch::no_grad(|| {
            if grads.is_empty() {
                return 0.0;
            }
            let norms: Vec<Tensor> = grads.iter().map(Tensor::norm).collect();
            let norm = Tensor::stack(&norms, 0).norm().double_value(&[]);
            let coef = max_norm / (norm + 1e-6);
            if coef < 1.0 {
                for g in grads.iter_mut() {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
            norm
        })
    }

    /// One update with learning rate `lr`; `grads` in [`AdamW::params`] order (overwritten).
    pub fn step(&mut self, grads: &mut [Tensor], lr: f64) {
        assert_eq!(grads.len(), self.params.len(), "one gradient per parameter");
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = lr / bias1;
        let grad_scale = (1.0 - self.beta2).sqrt();
        tch::no_grad(|| {
            for (p, grad) in self.params.iter_mut().zip(grads.iter_mut()) {
                if p.decay && self.weight_decay != 0.0 {
                    let _ = p.value.g_mul_scalar_(1.0 - lr * self.weight_decay);
                }
                // m ← β₁m + (1 − β₁)g
                let _ = p.exp_avg.lerp_(&*grad, 1.0 - self.beta1);
                // v ← β₂v + (1 − β₂)g², as v·β₂ + (g·√(1 − β₂))² in place
                let _ = p.exp_avg_sq.g_mul_scalar_(self.beta2);
                let _ = grad.g_mul_scalar_(grad_scale);
                let _ = p.exp_avg_sq.addcmul_(&*grad, &*grad);
                // θ ← θ − step · m / (√v / √(1 − β₂ᵗ) + ε), reusing the gradient's buffer:
                // denominator·(−1/step) = (√v + ε√(1 − β₂ᵗ)) · (−1 / (step·√(1 − β₂ᵗ)))
                let denom = p.exp_avg_sq.sqrt_out(grad);
                let mut denom = denom;
                let _ = denom.g_add_scalar_(self.eps * bias2_sqrt);
                let _ = denom.g_mul_scalar_(-1.0 / (step_size * bias2_sqrt));
                let _ = p.value.addcdiv_(&p.exp_avg, &denom);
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
