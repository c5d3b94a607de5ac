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

    /// `[B, L, d]` → `[B, L, d]`; `bias` from [`attention_bias`]. libtorch's fused
    /// scaled-dot-product attention computes softmax(q·kᵀ/√hd + bias)·v; it was faster than the
    /// same formula written out (see [`CausalSelfAttention::forward_reference`]) on CPU.
    pub fn forward(&self, x: &Tensor, bias: &Tensor, train: bool) -> Tensor {
        let (b, l, d) = x.size3().expect("x is [B, L, d]");
        let (q, k, v) = self.project(x, train);
        let dropout = if train { self.dropout_attention } else { 0.0 };
        let y = Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            Some(bias),
            dropout,
            false,
            None,
            false,
        );
        self.proj
            .forward(&y.transpose(1, 2).contiguous().view([b, l, d]))
    }

    /// The same attention written out step by step, as the exported graph computes it.
    pub fn forward_reference(&self, x: &Tensor, bias: &Tensor, train: bool) -> Tensor {
        let (b, l, d) = x.size3().expect("x is [B, L, d]");
        let hd = d / self.heads;
        let (q, k, v) = self.project(x, train);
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

    /// q, k, v as `[B, H, L, hd]` each.
    fn project(&self, x: &Tensor, train: bool) -> (Tensor, Tensor, Tensor) {
        let (b, l, d) = x.size3().expect("x is [B, L, d]");
        let hd = d / self.heads;
        // split (not a [3, …] view indexed three times): its backward is one concatenation
        // rather than three zero-filled full-size gradients.
        let qkv = self.qkv.forward(x).dropout(self.dropout_qkv, train);
        let heads = |t: &Tensor| t.view([b, l, self.heads, hd]).transpose(1, 2);
        let parts = qkv.split(d, -1);
        (heads(&parts[0]), heads(&parts[1]), heads(&parts[2]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fused_attention_equals_the_written_out_formula() {
        let vs = nn::VarStore::new(Device::Cpu);
        let (attention, x) = crate::random::with_seed(11, || {
            let attention = CausalSelfAttention::new(vs.root(), 16, 4, 0.0, 0.0);
            (
                attention,
                Tensor::randn([3, 5, 16], (Kind::Float, Device::Cpu)),
            )
        });
        let pad = Tensor::from_slice(&[
            false, false, false, false, false, false, false, false, true, true, false, true, true,
            true, true,
        ])
        .view([3, 5]);
        let bias = attention_bias(&pad);
        let fused = attention.forward(&x, &bias, false);
        let reference = attention.forward_reference(&x, &bias, false);
        let diff = (fused - reference).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "max |fused - reference| = {diff}");
    }
}
