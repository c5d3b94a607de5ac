//! Raw token → network input: `(x − mean) / std`, hidden parts zeroed. Stored with the weights
//! (as non-trainable tensors), so the model takes the raw values the dataset and runtime carry.

use tch::{Tensor, nn};

use dtpipe_core::config::Normalization;

#[derive(Debug)]
pub struct TokenNormalizer {
    mean: Tensor,
    /// 1 / std: a multiply is what the exported graph does too.
    inv_std_masked: Tensor,
}

impl TokenNormalizer {
    pub fn new(vs: nn::Path, norm: &Normalization) -> Self {
        let d = norm.mean.len() as i64;
        let mean = vs.zeros_no_train("mean", &[d]);
        let inv_std_masked = vs.zeros_no_train("inv_std_masked", &[d]);
        let scale: Vec<f32> = norm
            .std
            .iter()
            .zip(&norm.input_mask)
            .map(|(s, m)| m / s)
            .collect();
        tch::no_grad(|| {
            mean.shallow_clone()
                .copy_(&Tensor::from_slice(&norm.mean).to_device(vs.device()));
            inv_std_masked
                .shallow_clone()
                .copy_(&Tensor::from_slice(&scale).to_device(vs.device()));
        });
        Self {
            mean,
            inv_std_masked,
        }
    }

    /// `[B, L, D]` raw → `[B, L, D]` normalized.
    pub fn forward(&self, tokens: &Tensor) -> Tensor {
        (tokens - &self.mean) * &self.inv_std_masked
    }
}
