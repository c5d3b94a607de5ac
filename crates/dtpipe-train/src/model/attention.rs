//! Causal multi-head self-attention over the window, with padded keys masked out.

use tch::nn::Module;
use tch::{Device, Kind, Tensor, nn};

use super::MASK_VALUE;

/// The additive attention bias `[B, 1, L, L]`: 0 where query `i` may look at key `j` (`j ≤ i`
/// and `j` not padded), [`MASK_VALUE`] elsewhere. Built once per forward, shared by all layers.
pub fn attention_bias(pad_mask: &Tensor) -> Tensor {
    let (b, l) = pad_mask.size2().expect("pad_mask is [B, L]");
    let device: Device = pad_mask.device();
    let causal = Tensor::ones([l, l], (Kind::Bool, device))
        .tril(0)
        .view([1, 1, l, l]);
    let key_valid = pad_mask.logical_not().view([b, 1, 1, l]);
    let allowed = causal.logical_and(&key_valid);
    allowed.logical_not().to_kind(Kind::Float) * MASK_VALUE
}

#[derive(Debug)]
pub struct CausalSelfAttention {
    qkv: nn::Linear,
    proj: nn::Linear,
    heads: i64,
    dropout_qkv: f64,
    dropout_attention: f64,
}

impl CausalSelfAttention {
    pub fn new(
        vs: nn::Path,
        d_model: usize,
        heads: usize,
        dropout_qkv: f64,
        dropout_attention: f64,
    ) -> Self {
        let d = d_model as i64;
        Self {
            qkv: nn::linear(&vs / "qkv", d, 3 * d, Default::default()),
            proj: nn::linear(&vs / "proj", d, d, Default::default()),
            heads: heads as i64,
            dropout_qkv,
            dropout_attention,
        }
    }

    /// `[B, L, d]` → `[B, L, d]`; `bias` from [`attention_bias`].
    pub fn forward(&self, x: &Tensor, bias: &Tensor, train: bool) -> Tensor {
        let (b, l, d) = x.size3().expect("x is [B, L, d]");
        let hd = d / self.heads;
        let qkv = self
            .qkv
            .forward(x)
            .dropout(self.dropout_qkv, train)
            .view([b, l, 3, self.heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let scores = q.matmul(&k.transpose(-2, -1)) * (1.0 / (hd as f64).sqrt()) + bias;
        let weights = scores
            .softmax(-1, Kind::Float)
            .dropout(self.dropout_attention, train);
        let y = weights
            .matmul(&v)
            .transpose(1, 2)
            .contiguous()
            .view([b, l, d]);
        self.proj.forward(&y)
    }
}
