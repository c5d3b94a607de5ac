//! The Decision Transformer as an ONNX graph, computing the trainer's eval-mode forward pass
//! (`crates/dtpipe-train/src/model/`): normalization → embedding (+ position) → causal pre-norm
//! blocks → final LayerNorm → head. Dropout is the identity at inference and does not appear.
//! The head's parameters come out at every position and, as the act outputs, at each window's
//! last valid position only: the last block runs once more with that position's query alone,
//! on the same keys and values, so a runtime asking for the act outputs alone skips the rest of
//! the last block's and the head's work.
//!
//! Choices made for the runtimes that load it: linear layers are `MatMul` by a pre-transposed
//! weight plus `Add` (no `Gemm`, which wants rank 2); attention is written out with masked
//! scores at −1e9, never −∞; shapes change with `Reshape` (0 copies a dim), never `Flatten`
//! (which tract cannot type with two symbolic dims); the positional embedding's first `seq` rows
//! and the causal mask's top-left `seq × seq` corner are `Slice`s of K-sized constants, with
//! `seq` read by `Shape`; GELU is the erf form below opset 20 and the `Gelu` op from 20 on.
//!
//! Some equivalent rewrites make tract (the runtime) fast; each was measured on tract 0.23,
//! where per-row reductions over short rows and broadcasting binary ops cost far more than
//! whole-tensor elementwise ops and matrix products:
//! - each LayerNorm's γ and β are folded into the linear layer that reads it (every LayerNorm
//!   feeds one), and the scores' 1/√hd into the q projection, so no broadcast multiply or add
//!   runs on activations;
//! - the softmax over L ≤ K keys is `exp(s − rowmax(s))` with the row max from a `MaxPool`
//!   whose single window spans the key axis, its argument clamped at −80 (masked entries come
//!   out as ≈ 1.8e-35 rather than a subnormal, which CPUs compute slowly), the row sums from a
//!   `MatMul` by a column of ones, and the division after the mix with v (tract's `Softmax`
//!   spent ~35 ns per score on 20-long rows);
//! - the attention bias and the position rows are expanded once to the full shape they are
//!   added at, so every add is same-shape.
//!
//! Folding and the rewritten softmax round differently from the trainer; the export's own check
//! (`verify::TOLERANCE`) holds the outputs to 1e-3 · max(1, |tch|), and the parity tests hold
//! their fixed models to 1e-4 (widened to tch's own sensitivity where attention is sharp).

use anyhow::{Result, bail};
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

use dtpipe_core::policy::{ElementType, graph_inputs};
use dtpipe_core::{HeadKind as Head, RunConfig};

use crate::checkpoint::Checkpoint;
use crate::onnx::{Builder, Dim, attr_float, attr_int, attr_ints, attr_string, value_info};

/// Added to masked attention scores (the trainer's `MASK_VALUE`).
pub const MASK_VALUE: f32 = -1e9;
/// Lower bound of `score − row max` before the softmax's `exp`.
pub const EXP_FLOOR: f32 = -80.0;
/// LayerNorm epsilon of the trainer (libtorch's default).
pub const LAYER_NORM_EPS: f32 = 1e-5;
/// The opsets the graph can be written for.
pub const OPSETS: std::ops::RangeInclusive<i64> = 17..=21;

/// The IR version that goes with an opset (onnx's release table: opset 17–18 came with IR 8,
/// 19–20 with IR 9, 21 with IR 10).
pub fn ir_version(opset: i64) -> i64 {
    match opset {
        ..=18 => 8,
        19 | 20 => 9,
        _ => 10,
    }
}

/// A LayerNorm's elementwise affine part, folded into the linear layer that follows it.
struct Affine {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

struct Net<'a> {
    b: Builder,
    ckpt: &'a Checkpoint,
    opset: i64,
}

impl Net<'_> {
    /// `x · Wᵀ + b` for a checkpoint linear `[out, in]`, keeping only weight rows `rows`.
    fn linear_rows(
        &mut self,
        x: &str,
        module: &str,
        name: &str,
        d_in: usize,
        d_out_full: usize,
        rows: std::ops::Range<usize>,
    ) -> Result<String> {
        self.linear_folded(x, module, name, d_in, d_out_full, rows, None, 1.0)
    }

    /// `(x ⊙ γ + β) · Wᵀ + b`, all times `scale`, as one `MatMul` + `Add`: the LayerNorm's
    /// affine part (`pre` = (γ, β)) and a constant factor are folded into the weight and bias,
    /// so `x` is the LayerNorm's plain normalized output. Folded in f64, then rounded to f32.
    #[allow(clippy::too_many_arguments)]
    fn linear_folded(
        &mut self,
        x: &str,
        module: &str,
        name: &str,
        d_in: usize,
        d_out_full: usize,
        rows: std::ops::Range<usize>,
        pre: Option<&Affine>,
        scale: f64,
    ) -> Result<String> {
        self.linear_folded_as(x, module, name, name, d_in, d_out_full, rows, pre, scale)
    }

    /// [`Self::linear_folded`] with the weights stored as `weights` (and reused when a pass
    /// over the same layer already stored them) and the nodes named `name`.
    #[allow(clippy::too_many_arguments)]
    fn linear_folded_as(
        &mut self,
        x: &str,
        module: &str,
        weights: &str,
        name: &str,
        d_in: usize,
        d_out_full: usize,
        rows: std::ops::Range<usize>,
        pre: Option<&Affine>,
        scale: f64,
    ) -> Result<String> {
        let (wt_name, bt_name) = (format!("{weights}.weight_t"), format!("{weights}.bias"));
        if self.b.has_initializer(&wt_name) {
            let mm = self
                .b
                .op("MatMul", &format!("{name}.matmul"), &[x, &wt_name], vec![]);
            return Ok(self.b.op("Add", name, &[&mm, &bt_name], vec![]));
        }
        let w = self
            .ckpt
            .get(&format!("{module}.weight"), &[d_out_full, d_in])?;
        let bias = self.ckpt.get(&format!("{module}.bias"), &[d_out_full])?;
        let out = rows.len();
        let mut wt = vec![0.0f32; d_in * out];
        let mut bt = vec![0.0f32; out];
        for (o, r) in rows.clone().enumerate() {
            let row = &w.data[r * d_in..(r + 1) * d_in];
            let mut b = f64::from(bias.data[r]);
            for i in 0..d_in {
                let mut wi = f64::from(row[i]);
                if let Some(a) = pre {
                    b += f64::from(a.beta[i]) * wi;
                    wi *= f64::from(a.gamma[i]);
                }
                wt[i * out + o] = (wi * scale) as f32;
            }
            bt[o] = (b * scale) as f32;
        }
        let wt = self.b.f32(&wt_name, &[d_in, out], &wt);
        let bt = self.b.f32(&bt_name, &[out], &bt);
        let mm = self
            .b
            .op("MatMul", &format!("{name}.matmul"), &[x, &wt], vec![]);
        Ok(self.b.op("Add", name, &[&mm, &bt], vec![]))
    }

    fn linear(&mut self, x: &str, module: &str, d_in: usize, d_out: usize) -> Result<String> {
        self.linear_rows(x, module, module, d_in, d_out, 0..d_out)
    }

    fn gelu(&mut self, x: &str, name: &str) -> String {
        if self.opset >= 20 {
            return self
                .b
                .op("Gelu", name, &[x], vec![attr_string("approximate", "none")]);
        }
        // 0.5 · x · (1 + erf(x / √2)), as libtorch computes gelu("none").
        let c = self.b.scalar(
            &format!("{name}.inv_sqrt2"),
            std::f32::consts::FRAC_1_SQRT_2,
        );
        let half = self.b.scalar(&format!("{name}.half"), 0.5);
        let one = self.b.scalar(&format!("{name}.one"), 1.0);
        let scaled = self
            .b
            .op("Mul", &format!("{name}.scaled"), &[x, &c], vec![]);
        let erf = self.b.op("Erf", &format!("{name}.erf"), &[&scaled], vec![]);
        let plus = self
            .b
            .op("Add", &format!("{name}.plus_one"), &[&erf, &one], vec![]);
        let xh = self
            .b
            .op("Mul", &format!("{name}.half_x"), &[x, &half], vec![]);
        self.b.op("Mul", name, &[&xh, &plus], vec![])
    }

    /// LayerNorm's normalization `(x − mean) / √(var + ε)` with unit scale and no bias; the
    /// module's γ and β are returned, for the linear layer that reads it to fold in.
    fn layer_norm(&mut self, x: &str, module: &str, d: usize) -> Result<(String, Affine)> {
        self.layer_norm_as(x, module, module, d)
    }

    /// [`Self::layer_norm`] with its node named `node` (a second pass over the same module).
    fn layer_norm_as(
        &mut self,
        x: &str,
        module: &str,
        node: &str,
        d: usize,
    ) -> Result<(String, Affine)> {
        let gamma = self
            .ckpt
            .get(&format!("{module}.weight"), &[d])?
            .data
            .clone();
        let beta = self.ckpt.get(&format!("{module}.bias"), &[d])?.data.clone();
        let unit = format!("{module}.unit_scale");
        let ones = if self.b.has_initializer(&unit) {
            unit
        } else {
            self.b.f32(&unit, &[d], &vec![1.0; d])
        };
        let y = self.b.op(
            "LayerNormalization",
            node,
            &[x, &ones],
            vec![attr_int("axis", -1), attr_float("epsilon", LAYER_NORM_EPS)],
        );
        Ok((y, Affine { gamma, beta }))
    }

    /// `min + (max − min) · (tanh(raw) + 1) / 2`.
    fn bound_log_std(&mut self, raw: &str, name: &str, min: f64, max: f64) -> String {
        let one = self.b.scalar(&format!("{name}.one"), 1.0);
        let scale = self
            .b
            .scalar(&format!("{name}.scale"), (0.5 * (max - min)) as f32);
        let lo = self.b.scalar(&format!("{name}.min"), min as f32);
        let t = self.b.op("Tanh", &format!("{name}.tanh"), &[raw], vec![]);
        let p = self
            .b
            .op("Add", &format!("{name}.plus_one"), &[&t, &one], vec![]);
        let s = self
            .b
            .op("Mul", &format!("{name}.scaled"), &[&p, &scale], vec![]);
        self.b.op("Add", name, &[&s, &lo], vec![])
    }

    /// The head's parameters from the final LayerNorm's plain output `h` (its γ, β in `ln`),
    /// each from its rows of the head's linear layer. Per position, `h` is `[B, L, d]` and the
    /// outputs `[B, L, …]` are named as [`Head::outputs`]; with `last`, `h` is `[B, 1, d]` (each
    /// window's last valid position) and the outputs `[B, …]` are named as
    /// [`Head::last_outputs`], from the same weights.
    fn head(&mut self, h: &str, ln: &Affine, c: &RunConfig, last: bool) -> Result<()> {
        let m = &c.model;
        let (d, a, mm) = (m.d_model, m.action_dim, m.modes);
        let head = c.head();
        let head_out = match head {
            Head::Gmm => mm * (2 * a + 1),
            Head::Gaussian => 2 * a,
            Head::Deterministic => a,
        };
        let (lo, hi) = (m.log_std_min, m.log_std_max);
        // Per position an output keeps [B, L]; at the last position [B, 1] becomes [B].
        let lead: &[i64] = if last { &[0] } else { &[0, 0] };
        let shape = |tail: &[usize]| -> Vec<i64> {
            lead.iter()
                .copied()
                .chain(tail.iter().map(|&n| n as i64))
                .collect()
        };
        let node = |name: &str| {
            if last {
                format!("{name}_last")
            } else {
                name.to_owned()
            }
        };
        // Rows `rows` of the head's linear layer, stored as `weights`.
        let rows = |net: &mut Self, weights: &str, rows: std::ops::Range<usize>| {
            net.linear_folded_as(
                h,
                "head.linear",
                weights,
                &node(weights),
                d,
                head_out,
                rows,
                Some(ln),
                1.0,
            )
        };
        match head {
            Head::Gmm => {
                let ma = mm * a;
                let means = rows(self, "head.means_flat", 0..ma)?;
                self.reshape(&means, &node("means"), &shape(&[mm, a]));
                let raw = rows(self, "head.log_stds_raw", ma..2 * ma)?;
                let bounded = self.bound_log_std(&raw, &node("head.log_stds_flat"), lo, hi);
                self.reshape(&bounded, &node("log_stds"), &shape(&[mm, a]));
                let logits = rows(self, "head.logits", 2 * ma..2 * ma + mm)?;
                self.reshape(&logits, &node("logits"), &shape(&[mm]));
            }
            Head::Gaussian => {
                let mean = rows(self, "head.mean", 0..a)?;
                let raw = rows(self, "head.log_std_raw", a..2 * a)?;
                let bounded = self.bound_log_std(&raw, &node("head.log_std"), lo, hi);
                self.reshape(&mean, &node("mean"), &shape(&[a]));
                self.reshape(&bounded, &node("log_std"), &shape(&[a]));
            }
            Head::Deterministic => {
                let pre = rows(self, "head.action_pre", 0..a)?;
                let action = self.b.op("Tanh", &node("head.action"), &[&pre], vec![]);
                self.reshape(&action, &node("action"), &shape(&[a]));
            }
        }
        Ok(())
    }

    fn reshape(&mut self, x: &str, name: &str, shape: &[i64]) -> String {
        let s = self.b.i64(&format!("{name}.shape"), &[shape.len()], shape);
        self.b.op("Reshape", name, &[x, &s], vec![])
    }

    /// One pre-norm block over every position: `h + Attn(LN(h))`, then `h + FF(LN(h))`. Also
    /// returns the block's keys and values, which a last-position pass of the same block
    /// ([`Self::block_last`]) reads rather than computing again.
    fn block(
        &mut self,
        h: &str,
        mask: &mut Mask,
        i: usize,
        c: &RunConfig,
    ) -> Result<(String, KeysValues)> {
        let p = format!("blocks.{i}");
        let kv = self.keys_values(h, &p, c)?;
        let y = self.attention(&kv.normed, &kv, mask, Queries::All, &p, &p, c)?;
        let out = self.residual_and_feed_forward(h, &y, &p, &p, c)?;
        Ok((out, kv))
    }

    /// The same block at each window's last valid position only (`[B, 1, d]`): its query, the
    /// attention over the per-position pass's keys and values, the feed-forward. `select` is
    /// the one-hot `[B, 1, L]` of that position, so `select · x` picks its row exactly.
    fn block_last(
        &mut self,
        h: &str,
        kv: &KeysValues,
        select: &str,
        mask: &mut Mask,
        i: usize,
        c: &RunConfig,
    ) -> Result<String> {
        let p = format!("blocks.{i}");
        let node = format!("{p}.last");
        let normed = self.b.op(
            "MatMul",
            &format!("{node}.ln_attention"),
            &[select, &kv.normed],
            vec![],
        );
        let h = self
            .b
            .op("MatMul", &format!("{node}.input"), &[select, h], vec![]);
        let y = self.attention(&normed, kv, mask, Queries::Last, &p, &node, c)?;
        self.residual_and_feed_forward(&h, &y, &p, &node, c)
    }

    /// The block's attention LayerNorm and its keys and values, split into heads: kᵀ
    /// `[B, H, hd, L]`, v `[B, H, L, hd]`.
    fn keys_values(&mut self, h: &str, p: &str, c: &RunConfig) -> Result<KeysValues> {
        let (d, heads) = (c.model.d_model, c.model.heads);
        let hd = d / heads;
        let (normed, ln) = self.layer_norm(h, &format!("{p}.ln_attention"), d)?;
        let qkv = format!("{p}.attention.qkv");
        let k = self.linear_folded(
            &normed,
            &qkv,
            &format!("{p}.attention.k"),
            d,
            3 * d,
            d..2 * d,
            Some(&ln),
            1.0,
        )?;
        let v = self.linear_folded(
            &normed,
            &qkv,
            &format!("{p}.attention.v"),
            d,
            3 * d,
            2 * d..3 * d,
            Some(&ln),
            1.0,
        )?;
        let split = [0, 0, heads as i64, hd as i64];
        let k = self.reshape(&k, &format!("{p}.attention.k_heads"), &split);
        let v = self.reshape(&v, &format!("{p}.attention.v_heads"), &split);
        let kt = self.b.op(
            "Transpose",
            &format!("{p}.attention.k_t"),
            &[&k],
            vec![attr_ints("perm", &[0, 2, 3, 1])],
        );
        let v = self.b.op(
            "Transpose",
            &format!("{p}.attention.v_t"),
            &[&v],
            vec![attr_ints("perm", &[0, 2, 1, 3])],
        );
        Ok(KeysValues { normed, ln, kt, v })
    }

    /// Multi-head attention of the queries from `normed` (`[B, Lq, d]`, the LayerNorm's output
    /// at the query positions) over `kv`, merged back to `[B, Lq, d]` (before the projection).
    /// Weights are block `p`'s; nodes are named under `node`.
    #[allow(clippy::too_many_arguments)]
    fn attention(
        &mut self,
        normed: &str,
        kv: &KeysValues,
        mask: &mut Mask,
        queries: Queries,
        p: &str,
        node: &str,
        c: &RunConfig,
    ) -> Result<String> {
        let m = &c.model;
        let (d, heads) = (m.d_model, m.heads);
        let hd = d / heads;
        // q carries the 1/√hd of the scores.
        let scale = 1.0 / (hd as f64).sqrt();
        let q = self.linear_folded_as(
            normed,
            &format!("{p}.attention.qkv"),
            &format!("{p}.attention.q"),
            &format!("{node}.attention.q"),
            d,
            3 * d,
            0..d,
            Some(&kv.ln),
            scale,
        )?;
        let q = self.reshape(
            &q,
            &format!("{node}.attention.q_heads"),
            &[0, 0, heads as i64, hd as i64],
        );
        // q: [B, H, Lq, hd]; scores [B, H, Lq, L].
        let q = self.b.op(
            "Transpose",
            &format!("{node}.attention.q_t"),
            &[&q],
            vec![attr_ints("perm", &[0, 2, 1, 3])],
        );
        let scores = self.b.op(
            "MatMul",
            &format!("{node}.attention.scores"),
            &[&q, &kv.kt],
            vec![],
        );
        let bias = mask.expanded(&mut self.b, queries, &scores);
        let masked = self.b.op(
            "Add",
            &format!("{node}.attention.masked"),
            &[&scores, &bias],
            vec![],
        );
        // softmax(masked) · v, written out: the row max by a MaxPool whose one window covers the
        // whole key axis (kernel K, stride K, K − 1 of padding on the right, so any L ≤ K gives
        // one output), exp(masked − max), and the row sum by a MatMul with a column of ones;
        // the division comes after the mix, on [B, H, Lq, hd].
        let k_len = m.context as i64;
        let row_max = self.b.op(
            "MaxPool",
            &format!("{node}.attention.row_max"),
            &[&masked],
            vec![
                attr_ints("kernel_shape", &[1, k_len]),
                attr_ints("strides", &[1, k_len]),
                attr_ints("pads", &[0, 0, 0, k_len - 1]),
            ],
        );
        let centered = self.b.op(
            "Sub",
            &format!("{node}.attention.centered"),
            &[&masked, &row_max],
            vec![],
        );
        // Clamped so that masked entries come out as exp(−80) ≈ 1.8e-35 instead of a subnormal
        // (CPUs compute those slowly): against the row's largest weight, 1, it changes nothing.
        let floor = self.b.scalar(&format!("{node}.attention.floor"), EXP_FLOOR);
        let centered = self.b.op(
            "Max",
            &format!("{node}.attention.clamped"),
            &[&centered, &floor],
            vec![],
        );
        let weights = self.b.op(
            "Exp",
            &format!("{node}.attention.weights"),
            &[&centered],
            vec![],
        );
        let row_sum = self.b.op(
            "MatMul",
            &format!("{node}.attention.row_sum"),
            &[&weights, &mask.ones],
            vec![],
        );
        let y = self.b.op(
            "MatMul",
            &format!("{node}.attention.mix_unnormalized"),
            &[&weights, &kv.v],
            vec![],
        );
        let y = self.b.op(
            "Div",
            &format!("{node}.attention.mix"),
            &[&y, &row_sum],
            vec![],
        );
        let y = self.b.op(
            "Transpose",
            &format!("{node}.attention.mix_t"),
            &[&y],
            vec![attr_ints("perm", &[0, 2, 1, 3])],
        );
        Ok(self.reshape(&y, &format!("{node}.attention.merged"), &[0, 0, d as i64]))
    }

    /// `h + proj(y)`, then `+ FF(LN(·))`: the rest of block `p`, nodes named under `node`.
    fn residual_and_feed_forward(
        &mut self,
        h: &str,
        y: &str,
        p: &str,
        node: &str,
        c: &RunConfig,
    ) -> Result<String> {
        let m = &c.model;
        let d = m.d_model;
        let proj = format!("{p}.attention.proj");
        let y = self.linear_folded_as(
            y,
            &proj,
            &proj,
            &format!("{node}.attention.proj"),
            d,
            d,
            0..d,
            None,
            1.0,
        )?;
        let h = self.b.op(
            "Add",
            &format!("{node}.attention_residual"),
            &[h, &y],
            vec![],
        );
        let (f, ln) = self.layer_norm_as(&h, &format!("{p}.ln_ff"), &format!("{node}.ln_ff"), d)?;
        let (ff_in, ff_out) = (format!("{p}.ff_in"), format!("{p}.ff_out"));
        let f = self.linear_folded_as(
            &f,
            &ff_in,
            &ff_in,
            &format!("{node}.ff_in"),
            d,
            m.d_ff,
            0..m.d_ff,
            Some(&ln),
            1.0,
        )?;
        let f = self.gelu(&f, &format!("{node}.ff_gelu"));
        let f = self.linear_folded_as(
            &f,
            &ff_out,
            &ff_out,
            &format!("{node}.ff_out"),
            m.d_ff,
            d,
            0..d,
            None,
            1.0,
        )?;
        Ok(self
            .b
            .op("Add", &format!("{node}.ff_residual"), &[&h, &f], vec![]))
    }
}

/// Which queries an attention computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Queries {
    /// Every position (the trainer's forward pass).
    All,
    /// Each window's last valid position only.
    Last,
}

/// A block's attention LayerNorm output (its γ, β still to fold) and its keys and values.
struct KeysValues {
    normed: String,
    ln: Affine,
    kt: String,
    v: String,
}

/// What every block's attention shares: the additive bias `[B, 1, L, L]` and, for queries at
/// the last valid position only, `[B, 1, 1, L]` (0 at keys that are not padded: under right
/// padding those are the keys that position may see); each bias expanded to the scores' full
/// shape by the first block that adds it, so no block adds with broadcasting; and a `[L, 1]`
/// column of ones for the softmax's row sums.
struct Mask {
    bias: String,
    bias_last: String,
    full: Option<String>,
    full_last: Option<String>,
    ones: String,
}

impl Mask {
    /// The bias for `queries`, at the shape of `scores`.
    fn expanded(&mut self, b: &mut Builder, queries: Queries, scores: &str) -> String {
        let (bias, full, name) = match queries {
            Queries::All => (&self.bias, &mut self.full, "attention_bias"),
            Queries::Last => (&self.bias_last, &mut self.full_last, "attention_bias_last"),
        };
        if let Some(full) = full {
            return full.clone();
        }
        let shape = b.op("Shape", &format!("{name}.shape"), &[scores], vec![]);
        let expanded = b.op("Expand", &format!("{name}.full"), &[bias, &shape], vec![]);
        *full = Some(expanded.clone());
        expanded
    }
}

/// Builds the graph (nodes, initializers, typed inputs and outputs) of the run's network with
/// the checkpoint's weights.
pub fn build_graph(c: &RunConfig, ckpt: &Checkpoint, opset: i64) -> Result<pb::GraphProto> {
    if !OPSETS.contains(&opset) {
        bail!(
            "opset {opset} is not supported (LayerNormalization needs 17; {}..={} can be written)",
            OPSETS.start(),
            OPSETS.end()
        );
    }
    let m = &c.model;
    let head = c.head();
    let (s, a, dt, d, k) = (m.obs_dim, m.action_dim, m.token_dim, m.d_model, m.context);
    let mut net = Net {
        b: Builder::default(),
        ckpt,
        opset,
    };

    // Raw token → normalized: (obs ‖ prev_action ‖ rtg − mean) · inv_std_masked.
    let tokens = net.b.op(
        "Concat",
        "tokens",
        &["obs", "prev_action", "rtg"],
        vec![attr_int("axis", 2)],
    );
    let mean = ckpt.get("normalizer.mean", &[dt])?.data.clone();
    let inv = ckpt.get("normalizer.inv_std_masked", &[dt])?.data.clone();
    let mean = net.b.f32("normalizer.mean", &[dt], &mean);
    let inv = net.b.f32("normalizer.inv_std_masked", &[dt], &inv);
    let centered = net
        .b
        .op("Sub", "normalizer.centered", &[&tokens, &mean], vec![]);
    let x = net.b.op("Mul", "normalizer", &[&centered, &inv], vec![]);

    // The window length, read from `obs` as a 1-d tensor, for slicing the K-sized constants.
    let seq = net.b.op(
        "Shape",
        "seq_len",
        &["obs"],
        vec![attr_int("start", 1), attr_int("end", 2)],
    );
    let zero = net.b.i64("slice.start", &[1], &[0]);
    let axis0 = net.b.i64("slice.axis0", &[1], &[0]);
    let axis1 = net.b.i64("slice.axis1", &[1], &[1]);

    // Embedding: Linear → GELU → Linear, plus the position table's first `seq` rows.
    let h = net.linear(&x, "embedding.input", dt, d)?;
    let h = net.gelu(&h, "embedding.gelu");
    let h = net.linear(&h, "embedding.output", d, d)?;
    let table = ckpt.get("embedding.position", &[k, d])?.data.clone();
    let table = net.b.f32("embedding.position", &[k, d], &table);
    let pos = net.b.op(
        "Slice",
        "embedding.position_rows",
        &[&table, &zero, &seq, &axis0],
        vec![],
    );
    // Expanded to [B, L, d] first: tract adds same-shape tensors much faster than it broadcasts.
    let h_shape = net.b.op("Shape", "embedding.shape", &[&h], vec![]);
    let pos = net.b.op(
        "Expand",
        "embedding.position_full",
        &[&pos, &h_shape],
        vec![],
    );
    let mut h = net.b.op("Add", "embedding", &[&h, &pos], vec![]);

    // The additive attention bias [B, 1, L, L]: 0 where key j ≤ query i and j is not padded,
    // −1e9 elsewhere. The causal part is the top-left L × L corner of a constant K × K mask.
    let tril: Vec<bool> = (0..k * k).map(|n| n % k <= n / k).collect();
    let tril = net.b.bool("mask.causal_k", &[k, k], &tril);
    let rows = net.b.op(
        "Slice",
        "mask.causal_rows",
        &[&tril, &zero, &seq, &axis0],
        vec![],
    );
    let causal = net.b.op(
        "Slice",
        "mask.causal",
        &[&rows, &zero, &seq, &axis1],
        vec![],
    );
    let axes12 = net.b.i64("mask.axes12", &[2], &[1, 2]);
    let valid = net.b.op("Not", "mask.key_valid", &["pad_mask"], vec![]);
    let valid = net
        .b
        .op("Unsqueeze", "mask.key_valid_4d", &[&valid, &axes12], vec![]);
    let allowed = net.b.op("And", "mask.allowed", &[&causal, &valid], vec![]);
    let zero_f = net.b.scalar("mask.open", 0.0);
    let masked_f = net.b.scalar("mask.closed", MASK_VALUE);
    let bias = net.b.op(
        "Where",
        "attention_bias",
        &[&allowed, &zero_f, &masked_f],
        vec![],
    );

    // For the last-position pass: keys that are not padded ([B, 1, 1, L]), and the one-hot
    // `[B, 1, L]` of each window's last valid position, n − 1 for n valid tokens (right
    // padding), as `position == n − 1` over the first `seq` of 0..K.
    let bias_last = net.b.op(
        "Where",
        "attention_bias_last",
        &[&valid, &zero_f, &masked_f],
        vec![],
    );
    let select = {
        let b = &mut net.b;
        let valid = b.op("Not", "select.valid", &["pad_mask"], vec![]);
        let valid = b.op(
            "Cast",
            "select.valid_f",
            &[&valid],
            vec![attr_int("to", DataType::Float as i64)],
        );
        let axis = b.i64("select.axis", &[1], &[1]);
        let count = b.op(
            "ReduceSum",
            "select.count",
            &[&valid, &axis],
            vec![attr_int("keepdims", 1)],
        );
        let one = b.scalar("select.one", 1.0);
        let last = b.op("Sub", "select.last_index", &[&count, &one], vec![]);
        let positions: Vec<f32> = (0..k).map(|t| t as f32).collect();
        let positions = b.f32("select.positions_k", &[k], &positions);
        let positions = b.op(
            "Slice",
            "select.positions",
            &[&positions, &zero, &seq, &axis0],
            vec![],
        );
        let hit = b.op("Equal", "select.is_last", &[&positions, &last], vec![]);
        let hit = b.op(
            "Cast",
            "select.one_hot",
            &[&hit],
            vec![attr_int("to", DataType::Float as i64)],
        );
        b.op("Unsqueeze", "select", &[&hit, &axis], vec![])
    };

    let ones = net.b.f32("mask.ones_k", &[k, 1], &vec![1.0; k]);
    let ones = net
        .b
        .op("Slice", "mask.ones", &[&ones, &zero, &seq, &axis0], vec![]);
    let mut mask = Mask {
        bias,
        bias_last,
        full: None,
        full_last: None,
        ones,
    };
    // Every block over every position; the last block also once more at the last valid
    // position only, on the same keys and values, for the act outputs.
    let mut h_last = None;
    for i in 0..m.layers {
        let (out, kv) = net.block(&h, &mut mask, i, c)?;
        if i + 1 == m.layers {
            h_last = Some(net.block_last(&h, &kv, &select, &mut mask, i, c)?);
        }
        h = out;
    }
    let h_last = h_last.expect("a model has at least one block");
    let (h, ln) = net.layer_norm(&h, "ln_final", d)?;
    net.head(&h, &ln, c, false)?;
    let (h_last, ln) = net.layer_norm_as(&h_last, "ln_final", "ln_final_last", d)?;
    net.head(&h_last, &ln, c, true)?;

    let bs = || vec![Dim::Symbol("batch"), Dim::Symbol("seq")];
    let with = |tail: Vec<Dim>| {
        let mut v = bs();
        v.extend(tail);
        v
    };
    let fixed = |dims: &[usize]| dims.iter().map(|&n| Dim::Fixed(n)).collect::<Vec<_>>();
    let input = graph_inputs(s, a)
        .iter()
        .map(|i| {
            let dt = match i.element {
                ElementType::Float => DataType::Float,
                ElementType::Bool => DataType::Bool,
            };
            value_info(i.name, dt, &with(fixed(&i.dims)))
        })
        .collect();
    let per_batch = |dims: &[usize]| {
        let mut v = vec![Dim::Symbol("batch")];
        v.extend(fixed(dims));
        v
    };
    let output = head
        .outputs(m.modes, a)
        .iter()
        .map(|(name, dims)| value_info(name, DataType::Float, &with(fixed(dims))))
        .chain(
            head.last_outputs(m.modes, a)
                .iter()
                .map(|(name, dims)| value_info(name, DataType::Float, &per_batch(dims))),
        )
        .collect();
    let Net { b, .. } = net;
    Ok(pb::GraphProto {
        node: b.nodes,
        name: "dtpipe_policy".into(),
        initializer: b.initializers,
        input,
        output,
        doc_string: format!(
            "Decision Transformer policy ({} head, K = {k}, d = {d}, {} layers)",
            head.name(),
            m.layers
        ),
        ..Default::default()
    })
}
