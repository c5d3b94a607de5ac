//! Token embedding: Linear(D → d) → GELU → Linear(d → d), plus a learned positional embedding
//! indexed by position in the window (0..K−1), then dropout.

use tch::nn::Module;
use tch::{Tensor, nn};

#[derive(Debug)]
pub struct TokenEmbedding {
    input: nn::Linear,
    output: nn::Linear,
    /// `[K, d]`.
    position: Tensor,
    dropout: f64,
}

impl TokenEmbedding {
    pub fn new(
        vs: nn::Path,
        token_dim: usize,
        d_model: usize,
        context: usize,
        dropout: f64,
    ) -> Self {
        let (dt, d) = (token_dim as i64, d_model as i64);
        Self {
            input: nn::linear(&vs / "input", dt, d, Default::default()),
            output: nn::linear(&vs / "output", d, d, Default::default()),
            position: vs.var(
                "position",
                &[context as i64, d],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            dropout,
        }
    }

    /// `[B, L, D]` normalized tokens → `[B, L, d]`, with L ≤ K.
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let len = x.size()[1];
        let h = self.output.forward(&self.input.forward(x).gelu("none"));
        (h + self.position.narrow(0, 0, len)).dropout(self.dropout, train)
    }
}
