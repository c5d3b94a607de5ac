//! One pre-norm transformer block: x + Attn(LN(x)), then x + FF(LN(x)).

use tch::nn::Module;
use tch::{Tensor, nn};

use super::CausalSelfAttention;
use dtpipe_core::config::ModelConfig;

#[derive(Debug)]
pub struct Block {
    ln_attention: nn::LayerNorm,
    attention: CausalSelfAttention,
    ln_ff: nn::LayerNorm,
    ff_in: nn::Linear,
    ff_out: nn::Linear,
    dropout_ff: f64,
}

impl Block {
    pub fn new(vs: nn::Path, c: &ModelConfig) -> Self {
        let (d, ff) = (c.d_model as i64, c.d_ff as i64);
        Self {
            ln_attention: nn::layer_norm(&vs / "ln_attention", vec![d], Default::default()),
            attention: CausalSelfAttention::new(
                &vs / "attention",
                c.d_model,
                c.heads,
                c.dropout_qkv,
                c.dropout_attention,
            ),
            ln_ff: nn::layer_norm(&vs / "ln_ff", vec![d], Default::default()),
            ff_in: nn::linear(&vs / "ff_in", d, ff, Default::default()),
            ff_out: nn::linear(&vs / "ff_out", ff, d, Default::default()),
            dropout_ff: c.dropout_ff,
        }
    }

    pub fn forward(&self, x: &Tensor, bias: &Tensor, train: bool) -> Tensor {
        let x = x + self
            .attention
            .forward(&self.ln_attention.forward(x), bias, train);
        let ff = self
            .ff_out
            .forward(&self.ff_in.forward(&self.ln_ff.forward(&x)).gelu("none"))
            .dropout(self.dropout_ff, train);
        x + ff
    }
}
