//! The Decision Transformer as an ONNX graph, computing the trainer's eval-mode forward pass
//! (`crates/dtpipe-train/src/model/`): normalization → embedding (+ position) → causal pre-norm
//! blocks → final LayerNorm → head. Dropout is the identity at inference and does not appear.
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
        let wt = self.b.f32(&format!("{name}.weight_t"), &[d_in, out], &wt);
        let bt = self.b.f32(&format!("{name}.bias"), &[out], &bt);
        let mm = self
            .b
            .op("MatMul", &format!("{name}.matmul"), &[x, &wt], vec![]);
        Ok(self.b.op("Add", name, &[&mm, &bt], vec![]))
    }

    /// Rows `rows` of the head's linear layer on the final LayerNorm's normalized output.
    fn head_rows(
        &mut self,
        h: &str,
        ln: &Affine,
        name: &str,
        d: usize,
        head_out: usize,
        rows: std::ops::Range<usize>,
    ) -> Result<String> {
        self.linear_folded(h, "head.linear", name, d, head_out, rows, Some(ln), 1.0)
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
        let gamma = self
            .ckpt
            .get(&format!("{module}.weight"), &[d])?
            .data
            .clone();
        let beta = self.ckpt.get(&format!("{module}.bias"), &[d])?.data.clone();
        let ones = self
            .b
            .f32(&format!("{module}.unit_scale"), &[d], &vec![1.0; d]);
        let y = self.b.op(
            "LayerNormalization",
            module,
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

    fn reshape(&mut self, x: &str, name: &str, shape: &[i64]) -> String {
        let s = self.b.i64(&format!("{name}.shape"), &[shape.len()], shape);
        self.b.op("Reshape", name, &[x, &s], vec![])
    }

    /// One pre-norm block. `mask` holds the attention bias (`[B, 1, L, L]`) and, once block 0
    /// has expanded it, the same bias at the scores' full shape `[B, H, L, L]`.
    fn block(&mut self, h: &str, mask: &mut Mask, i: usize, c: &RunConfig) -> Result<String> {
        let m = &c.model;
        let (d, heads) = (m.d_model, m.heads);
        let hd = d / heads;
        let p = format!("blocks.{i}");
        let (a, ln) = self.layer_norm(h, &format!("{p}.ln_attention"), d)?;
        let qkv = format!("{p}.attention.qkv");
        // q carries the 1/√hd of the scores.
        let scale = 1.0 / (hd as f64).sqrt();
        let q = self.linear_folded(
            &a,
            &qkv,
            &format!("{p}.attention.q"),
            d,
            3 * d,
            0..d,
            Some(&ln),
            scale,
        )?;
        let k = self.linear_folded(
            &a,
            &qkv,
            &format!("{p}.attention.k"),
            d,
            3 * d,
            d..2 * d,
            Some(&ln),
            1.0,
        )?;
        let v = self.linear_folded(
            &a,
            &qkv,
            &format!("{p}.attention.v"),
            d,
            3 * d,
            2 * d..3 * d,
            Some(&ln),
            1.0,
        )?;
        let split = [0, 0, heads as i64, hd as i64];
        let q = self.reshape(&q, &format!("{p}.attention.q_heads"), &split);
        let k = self.reshape(&k, &format!("{p}.attention.k_heads"), &split);
        let v = self.reshape(&v, &format!("{p}.attention.v_heads"), &split);
        // q, v: [B, H, L, hd]; kᵀ: [B, H, hd, L].
        let q = self.b.op(
            "Transpose",
            &format!("{p}.attention.q_t"),
            &[&q],
            vec![attr_ints("perm", &[0, 2, 1, 3])],
        );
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
        let scores = self.b.op(
            "MatMul",
            &format!("{p}.attention.scores"),
            &[&q, &kt],
            vec![],
        );
        let bias = match &mask.full {
            Some(full) => full.clone(),
            None => {
                let shape = self
                    .b
                    .op("Shape", "attention_bias.shape", &[&scores], vec![]);
                let full = self.b.op(
                    "Expand",
                    "attention_bias.full",
                    &[&mask.bias, &shape],
                    vec![],
                );
                mask.full = Some(full.clone());
                full
            }
        };
        let masked = self.b.op(
            "Add",
            &format!("{p}.attention.masked"),
            &[&scores, &bias],
            vec![],
        );
        // softmax(masked) · v, written out: the row max by a MaxPool whose one window covers the
        // whole key axis (kernel K, stride K, K − 1 of padding on the right, so any L ≤ K gives
        // one output), exp(masked − max), and the row sum by a MatMul with a column of ones;
        // the division comes after the mix, on [B, H, L, hd].
        let k_len = m.context as i64;
        let row_max = self.b.op(
            "MaxPool",
            &format!("{p}.attention.row_max"),
            &[&masked],
            vec![
                attr_ints("kernel_shape", &[1, k_len]),
                attr_ints("strides", &[1, k_len]),
                attr_ints("pads", &[0, 0, 0, k_len - 1]),
            ],
        );
        let centered = self.b.op(
            "Sub",
            &format!("{p}.attention.centered"),
            &[&masked, &row_max],
            vec![],
        );
        // Clamped so that masked entries come out as exp(−80) ≈ 1.8e-35 instead of a subnormal
        // (CPUs compute those slowly): against the row's largest weight, 1, it changes nothing.
        let floor = self.b.scalar(&format!("{p}.attention.floor"), EXP_FLOOR);
        let centered = self.b.op(
            "Max",
            &format!("{p}.attention.clamped"),
            &[&centered, &floor],
            vec![],
        );
        let weights = self.b.op(
            "Exp",
            &format!("{p}.attention.weights"),
            &[&centered],
            vec![],
        );
        let row_sum = self.b.op(
            "MatMul",
            &format!("{p}.attention.row_sum"),
            &[&weights, &mask.ones],
            vec![],
        );
        let y = self.b.op(
            "MatMul",
            &format!("{p}.attention.mix_unnormalized"),
            &[&weights, &v],
            vec![],
        );
        let y = self.b.op(
            "Div",
            &format!("{p}.attention.mix"),
            &[&y, &row_sum],
            vec![],
        );
        let y = self.b.op(
            "Transpose",
            &format!("{p}.attention.mix_t"),
            &[&y],
            vec![attr_ints("perm", &[0, 2, 1, 3])],
        );
        let y = self.reshape(&y, &format!("{p}.attention.merged"), &[0, 0, d as i64]);
        let y = self.linear(&y, &format!("{p}.attention.proj"), d, d)?;
        let h = self
            .b
            .op("Add", &format!("{p}.attention_residual"), &[h, &y], vec![]);

        let (f, ln) = self.layer_norm(&h, &format!("{p}.ln_ff"), d)?;
        let ff_in = format!("{p}.ff_in");
        let f = self.linear_folded(&f, &ff_in, &ff_in, d, m.d_ff, 0..m.d_ff, Some(&ln), 1.0)?;
        let f = self.gelu(&f, &format!("{p}.ff_gelu"));
        let f = self.linear(&f, &format!("{p}.ff_out"), m.d_ff, d)?;
        Ok(self
            .b
            .op("Add", &format!("{p}.ff_residual"), &[&h, &f], vec![]))
    }
}

/// What every block's attention shares: the additive bias `[B, 1, L, L]`, the bias expanded to
/// `[B, H, L, L]` (made by the first block, so no block adds with broadcasting), and a `[L, 1]`
/// column of ones for the softmax's row sums.
struct Mask {
    bias: String,
    full: Option<String>,
    ones: String,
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

    let ones = net.b.f32("mask.ones_k", &[k, 1], &vec![1.0; k]);
    let ones = net
        .b
        .op("Slice", "mask.ones", &[&ones, &zero, &seq, &axis0], vec![]);
    let mut mask = Mask {
        bias,
        full: None,
        ones,
    };
    for i in 0..m.layers {
        h = net.block(&h, &mut mask, i, c)?;
    }
    let (h, ln) = net.layer_norm(&h, "ln_final", d)?;

    // The head's parameters, each from its rows of the head's linear layer.
    let (mm, outputs) = (m.modes, head.outputs(m.modes, a));
    let head_out = match head {
        Head::Gmm => mm * (2 * a + 1),
        Head::Gaussian => 2 * a,
        Head::Deterministic => a,
    };
    let (lo, hi) = (m.log_std_min, m.log_std_max);
    match head {
        Head::Gmm => {
            let ma = mm * a;
            let means = net.head_rows(&h, &ln, "head.means_flat", d, head_out, 0..ma)?;
            net.reshape(&means, "means", &[0, 0, mm as i64, a as i64]);
            let raw = net.head_rows(&h, &ln, "head.log_stds_raw", d, head_out, ma..2 * ma)?;
            let bounded = net.bound_log_std(&raw, "head.log_stds_flat", lo, hi);
            net.reshape(&bounded, "log_stds", &[0, 0, mm as i64, a as i64]);
            net.head_rows(&h, &ln, "logits", d, head_out, 2 * ma..2 * ma + mm)?;
        }
        Head::Gaussian => {
            net.head_rows(&h, &ln, "mean", d, head_out, 0..a)?;
            let raw = net.head_rows(&h, &ln, "head.log_std_raw", d, head_out, a..2 * a)?;
            net.bound_log_std(&raw, "log_std", lo, hi);
        }
        Head::Deterministic => {
            let pre = net.head_rows(&h, &ln, "head.action_pre", d, head_out, 0..a)?;
            net.b.op("Tanh", "action", &[&pre], vec![]);
        }
    }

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
    let output = outputs
        .iter()
        .map(|(name, dims)| value_info(name, DataType::Float, &with(fixed(dims))))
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
