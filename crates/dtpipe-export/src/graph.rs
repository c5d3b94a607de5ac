//! The Decision Transformer as an ONNX graph, node for node the trainer's eval-mode forward pass
//! (`crates/dtpipe-train/src/model/`): normalization → embedding (+ position) → causal pre-norm
//! blocks → final LayerNorm → head. Dropout is the identity at inference and does not appear.
//!
//! Choices made for the runtimes that load it: linear layers are `MatMul` by a pre-transposed
//! weight plus `Add` (no `Gemm`, which wants rank 2); attention is written out (q·kᵀ, scale,
//! additive mask, `Softmax`, ·v) with masked scores at −1e9, never −∞; shapes change with
//! `Reshape` (0 copies a dim), never `Flatten` (which tract cannot type with two symbolic dims);
//! the positional embedding's first `seq` rows and the causal mask's top-left `seq × seq` corner
//! are `Slice`s of K-sized constants, with `seq` read by `Shape`; GELU is the erf
//! form below opset 20 and the `Gelu` op from 20 on.

use anyhow::{Result, bail, ensure};
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

use crate::onnx::{Builder, Dim, attr_float, attr_int, attr_ints, attr_string, value_info};
use crate::run::{Checkpoint, Head, RunConfig};

/// Added to masked attention scores (the trainer's `MASK_VALUE`).
pub const MASK_VALUE: f32 = -1e9;
/// LayerNorm epsilon of the trainer (libtorch's default).
pub const LAYER_NORM_EPS: f32 = 1e-5;
/// The opsets the graph can be written for.
pub const OPSETS: std::ops::RangeInclusive<i64> = 17..=21;

pub const INPUTS: [&str; 4] = ["obs", "prev_action", "rtg", "pad_mask"];

/// The graph's output names for a head, in order.
pub fn output_names(head: Head) -> &'static [&'static str] {
    match head {
        Head::Gmm => &["means", "log_stds", "logits"],
        Head::Gaussian => &["mean", "log_std"],
        Head::Deterministic => &["action"],
    }
}

/// The IR version that goes with an opset (onnx's release table: opset 17–18 came with IR 8,
/// 19–20 with IR 9, 21 with IR 10).
pub fn ir_version(opset: i64) -> i64 {
    match opset {
        ..=18 => 8,
        19 | 20 => 9,
        _ => 10,
    }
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
        let w = self
            .ckpt
            .get(&format!("{module}.weight"), &[d_out_full, d_in])?;
        let bias = self.ckpt.get(&format!("{module}.bias"), &[d_out_full])?;
        let out = rows.len();
        let mut wt = vec![0.0f32; d_in * out];
        for (o, r) in rows.clone().enumerate() {
            for i in 0..d_in {
                wt[i * out + o] = w.data[r * d_in + i];
            }
        }
        let wt = self.b.f32(&format!("{name}.weight_t"), &[d_in, out], &wt);
        let bt = self
            .b
            .f32(&format!("{name}.bias"), &[out], &bias.data[rows]);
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

    fn layer_norm(&mut self, x: &str, module: &str, d: usize) -> Result<String> {
        let w = self.ckpt.get(&format!("{module}.weight"), &[d])?;
        let bias = self.ckpt.get(&format!("{module}.bias"), &[d])?;
        let w = self.b.f32(&format!("{module}.weight"), &[d], &w.data);
        let bias = self.b.f32(&format!("{module}.bias"), &[d], &bias.data);
        Ok(self.b.op(
            "LayerNormalization",
            module,
            &[x, &w, &bias],
            vec![attr_int("axis", -1), attr_float("epsilon", LAYER_NORM_EPS)],
        ))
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

    fn block(&mut self, h: &str, bias: &str, i: usize, c: &RunConfig) -> Result<String> {
        let m = &c.model;
        let (d, heads) = (m.d_model, m.heads);
        let hd = d / heads;
        let p = format!("blocks.{i}");
        let a = self.layer_norm(h, &format!("{p}.ln_attention"), d)?;
        let qkv = format!("{p}.attention.qkv");
        let q = self.linear_rows(&a, &qkv, &format!("{p}.attention.q"), d, 3 * d, 0..d)?;
        let k = self.linear_rows(&a, &qkv, &format!("{p}.attention.k"), d, 3 * d, d..2 * d)?;
        let v = self.linear_rows(
            &a,
            &qkv,
            &format!("{p}.attention.v"),
            d,
            3 * d,
            2 * d..3 * d,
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
        let scale = self.b.scalar(
            &format!("{p}.attention.scale"),
            (1.0 / (hd as f64).sqrt()) as f32,
        );
        let scaled = self.b.op(
            "Mul",
            &format!("{p}.attention.scaled"),
            &[&scores, &scale],
            vec![],
        );
        let masked = self.b.op(
            "Add",
            &format!("{p}.attention.masked"),
            &[&scaled, bias],
            vec![],
        );
        let weights = self.b.op(
            "Softmax",
            &format!("{p}.attention.weights"),
            &[&masked],
            vec![attr_int("axis", -1)],
        );
        let y = self.b.op(
            "MatMul",
            &format!("{p}.attention.mix"),
            &[&weights, &v],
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

        let f = self.layer_norm(&h, &format!("{p}.ln_ff"), d)?;
        let f = self.linear(&f, &format!("{p}.ff_in"), d, m.d_ff)?;
        let f = self.gelu(&f, &format!("{p}.ff_gelu"));
        let f = self.linear(&f, &format!("{p}.ff_out"), m.d_ff, d)?;
        Ok(self
            .b
            .op("Add", &format!("{p}.ff_residual"), &[&h, &f], vec![]))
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
    let head = c.head()?;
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

    for i in 0..m.layers {
        h = net.block(&h, &bias, i, c)?;
    }
    let h = net.layer_norm(&h, "ln_final", d)?;

    // The head's parameters, each from its rows of the head's linear layer.
    let (mm, outputs) = (m.modes, output_names(head));
    let head_out = match head {
        Head::Gmm => mm * (2 * a + 1),
        Head::Gaussian => 2 * a,
        Head::Deterministic => a,
    };
    let (lo, hi) = (m.log_std_min, m.log_std_max);
    let out_info = match head {
        Head::Gmm => {
            let ma = mm * a;
            let means =
                net.linear_rows(&h, "head.linear", "head.means_flat", d, head_out, 0..ma)?;
            net.reshape(&means, "means", &[0, 0, mm as i64, a as i64]);
            let raw = net.linear_rows(
                &h,
                "head.linear",
                "head.log_stds_raw",
                d,
                head_out,
                ma..2 * ma,
            )?;
            let bounded = net.bound_log_std(&raw, "head.log_stds_flat", lo, hi);
            net.reshape(&bounded, "log_stds", &[0, 0, mm as i64, a as i64]);
            net.linear_rows(
                &h,
                "head.linear",
                "logits",
                d,
                head_out,
                2 * ma..2 * ma + mm,
            )?;
            vec![
                vec![Dim::Fixed(mm), Dim::Fixed(a)],
                vec![Dim::Fixed(mm), Dim::Fixed(a)],
                vec![Dim::Fixed(mm)],
            ]
        }
        Head::Gaussian => {
            net.linear_rows(&h, "head.linear", "mean", d, head_out, 0..a)?;
            let raw =
                net.linear_rows(&h, "head.linear", "head.log_std_raw", d, head_out, a..2 * a)?;
            net.bound_log_std(&raw, "log_std", lo, hi);
            vec![vec![Dim::Fixed(a)], vec![Dim::Fixed(a)]]
        }
        Head::Deterministic => {
            let pre = net.linear_rows(&h, "head.linear", "head.action_pre", d, head_out, 0..a)?;
            net.b.op("Tanh", "action", &[&pre], vec![]);
            vec![vec![Dim::Fixed(a)]]
        }
    };
    ensure!(out_info.len() == outputs.len(), "head outputs out of sync");

    let bs = || vec![Dim::Symbol("batch"), Dim::Symbol("seq")];
    let with = |tail: Vec<Dim>| {
        let mut v = bs();
        v.extend(tail);
        v
    };
    let input = vec![
        value_info("obs", DataType::Float, &with(vec![Dim::Fixed(s)])),
        value_info("prev_action", DataType::Float, &with(vec![Dim::Fixed(a)])),
        value_info("rtg", DataType::Float, &with(vec![Dim::Fixed(1)])),
        value_info("pad_mask", DataType::Bool, &bs()),
    ];
    let output = outputs
        .iter()
        .zip(out_info)
        .map(|(name, tail)| value_info(name, DataType::Float, &with(tail)))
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
