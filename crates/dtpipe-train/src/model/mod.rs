//! The Decision Transformer, one module per concept, in the order a token flows through it:
//! normalization → embedding (+ position) → causal pre-norm blocks → final LayerNorm → head.

mod attention;
mod block;
mod embedding;
mod head;
mod normalize;
mod transformer;

pub use attention::{CausalSelfAttention, attention_bias};
pub use block::Block;
pub use embedding::TokenEmbedding;
pub use head::{HeadOutput, PolicyHead};
pub use normalize::TokenNormalizer;
pub use transformer::DecisionTransformer;

/// Added to the scores of masked attention entries. Large and finite rather than −∞, so that an
/// exported graph can never produce NaN from a fully masked row.
pub const MASK_VALUE: f64 = -1e9;
