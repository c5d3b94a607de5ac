//! The whole network, top to bottom as in the paper.

use anyhow::Result;
use tch::nn::Module;
use tch::{Tensor, nn};

use super::{Block, HeadOutput, PolicyHead, TokenEmbedding, TokenNormalizer, attention_bias};
use dtpipe_core::config::{ModelConfig, Normalization};

#[derive(Debug)]
pub struct DecisionTransformer {
    pub config: ModelConfig,
    normalizer: TokenNormalizer,
    embedding: TokenEmbedding,
    blocks: Vec<Block>,
    ln_final: nn::LayerNorm,
    head: PolicyHead,
}

impl DecisionTransformer {
    /// Creates the parameters under `vs` (names: `normalizer.*`, `embedding.*`, `blocks.N.*`,
    /// `ln_final.*`, `head.*`).
    pub fn new(vs: &nn::Path, config: &ModelConfig, norm: &Normalization) -> Result<Self> {
        config.validate()?;
        anyhow::ensure!(
            norm.mean.len() == config.token_dim
                && norm.std.len() == config.token_dim
                && norm.input_mask.len() == config.token_dim,
            "normalization has {} dims, the model's tokens {}",
            norm.mean.len(),
            config.token_dim
        );
        let blocks = (0..config.layers)
            .map(|i| Block::new(vs / "blocks" / i, config))
            .collect();
        Ok(Self {
            config: config.clone(),
            normalizer: TokenNormalizer::new(vs / "normalizer", norm),
            embedding: TokenEmbedding::new(
                vs / "embedding",
                config.token_dim,
                config.d_model,
                config.context,
                config.dropout_embedding,
            ),
            blocks,
            ln_final: nn::layer_norm(
                vs / "ln_final",
                vec![config.d_model as i64],
                Default::default(),
            ),
            head: PolicyHead::new(vs / "head", config),
        })
    }

    /// Raw tokens `[B, L, D]` (L ≤ K) and `pad_mask` `[B, L]` (true = padded, on the right) →
    /// the head's parameters at every position.
    pub fn forward(&self, tokens: &Tensor, pad_mask: &Tensor, train: bool) -> HeadOutput {
        let bias = attention_bias(pad_mask);
        let mut h = self
            .embedding
            .forward(&self.normalizer.forward(tokens), train);
        for block in &self.blocks {
            h = block.forward(&h, &bias, train);
        }
        self.head.forward(&self.ln_final.forward(&h))
    }
}
