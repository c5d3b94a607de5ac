//! The exported graph, run by tract (`dtpipe-runtime`), against the trainer's tch model on the
//! same windows: the one comparison `dtpipe export-onnx` runs before it puts a file in place and
//! the parity tests run at their own bounds. Behind the `verify` feature, because it links
//! libtorch (through `dtpipe-train`) where the export itself does not.

use std::path::Path;

use anyhow::{Context, Result, bail};
use dtpipe_core::Normalization;
use dtpipe_runtime::{ForwardInput, Output, Outputs, Policy};
use dtpipe_train::{DecisionTransformer, HeadOutput};
use serde_json::json;
use tch::{Device, Kind, Tensor};

/// Largest |tract − tch| relative to max(1, |tch|) the export accepts. Not tighter: both are
/// float32, and libtorch's own outputs move by far more than 1e-4 when an input moves by one
/// rounding step in sharp attention or through a log-std's tanh squashing; a wrong graph (a lost
/// mask, a mis-folded LayerNorm) is off by far more.
pub const TOLERANCE: f64 = 1e-3;

/// Windows of raw tokens for both models: the tch tensor `[B, L, D]` with its pad mask, and the
/// same values as the runtime's input.
pub struct Windows {
    pub tokens: Tensor,
    pub pad: Tensor,
    pub input: ForwardInput,
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(Vec::<f32>::try_from(
        t.to_kind(Kind::Float).contiguous().flatten(0, -1),
    )?)
}

/// Random raw windows around the training statistics (each dim `mean + std · N(0, 1)`,
/// previous actions clamped to [−1, 1]) of `lens` tokens each, right-padded to `seq`. Draws
/// from tch's generator.
pub fn random_windows(
    norm: &Normalization,
    obs_dim: usize,
    action_dim: usize,
    seq: usize,
    lens: &[usize],
) -> Result<Windows> {
    let (s, a) = (obs_dim, action_dim);
    let (b, l) = (lens.len() as i64, seq as i64);
    let part = |lo: usize, hi: usize| {
        let z = Tensor::randn([b, l, (hi - lo) as i64], (Kind::Float, Device::Cpu));
        z * Tensor::from_slice(&norm.std[lo..hi]) + Tensor::from_slice(&norm.mean[lo..hi])
    };
    let obs = part(0, s);
    let prev = part(s, s + a).clamp(-1.0, 1.0);
    let rtg = part(s + a, s + a + 1);
    let pad: Vec<bool> = lens
        .iter()
        .flat_map(|&n| (0..seq).map(move |t| t >= n))
        .collect();
    Ok(Windows {
        tokens: Tensor::cat(&[&obs, &prev, &rtg], -1),
        pad: Tensor::from_slice(&pad).view([b, l]),
        input: ForwardInput {
            batch: lens.len(),
            seq,
            obs: to_vec(&obs)?,
            prev_action: to_vec(&prev)?,
            rtg: to_vec(&rtg)?,
            pad_mask: pad,
        },
    })
}

/// Where two sets of outputs differ most: |other − tch| / max(1, |tch|) and at which value.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    pub relative: f64,
    pub output: String,
    pub index: usize,
    pub tch: f32,
    pub other: f32,
}

impl std::fmt::Display for Difference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "output `{}` value {}: {} against tch's {} (|Δ| / max(1, |tch|) = {:.2e})",
            self.output, self.index, self.other, self.tch, self.relative
        )
    }
}

/// The worst |other − tch| / max(1, |tch|) over every output value of `reference`; `other` gives
/// an output's values by name. A missing output, a size mismatch or a NaN is an error.
pub fn worst_difference(
    reference: &HeadOutput,
    other: impl Fn(&str) -> Option<Vec<f32>>,
) -> Result<Difference> {
    let reference = reference
        .named()
        .into_iter()
        .map(|(name, t)| Ok((name.to_owned(), to_vec(t)?)))
        .collect::<Result<Vec<_>>>()?;
    worst_of(&reference, other)
}

/// The same over named reference values.
fn worst_of(
    reference: &[(String, Vec<f32>)],
    other: impl Fn(&str) -> Option<Vec<f32>>,
) -> Result<Difference> {
    let mut worst = Difference {
        relative: 0.0,
        output: String::new(),
        index: 0,
        tch: 0.0,
        other: 0.0,
    };
    for (name, want) in reference {
        let name = name.as_str();
        let have = other(name).with_context(|| format!("no output `{name}`"))?;
        if want.len() != have.len() {
            bail!(
                "output `{name}`: tch has {} values, the other {}",
                want.len(),
                have.len()
            );
        }
        for (i, (&w, &h)) in want.iter().zip(&have).enumerate() {
            let rel = f64::from((w - h).abs()) / f64::from(w.abs()).max(1.0);
            if rel.is_nan() {
                bail!("output `{name}` value {i}: {h} against tch's {w}");
            }
            if rel > worst.relative || worst.output.is_empty() {
                worst = Difference {
                    relative: rel,
                    output: name.to_owned(),
                    index: i,
                    tch: w,
                    other: h,
                };
            }
        }
    }
    Ok(worst)
}

/// Both models on `windows`: tch's outputs, tract's, and the worst relative difference; the
/// same for the act outputs (tch's read at each window's last valid position).
pub struct Comparison {
    pub reference: HeadOutput,
    pub outputs: Outputs,
    pub worst: Difference,
    pub reference_last: Vec<(String, Vec<f32>)>,
    pub outputs_last: Outputs,
    pub worst_last: Difference,
}

impl Comparison {
    /// The larger of the two differences.
    pub fn worst_overall(&self) -> &Difference {
        if self.worst_last.relative > self.worst.relative {
            &self.worst_last
        } else {
            &self.worst
        }
    }
}

/// Each window's values at its last valid position, from per-position values of shape
/// `[B, L, …]`, for windows of `lens` valid tokens.
fn at_last_positions(values: &[f32], shape: &[usize], lens: &[usize]) -> Vec<f32> {
    let (seq, width) = (shape[1], shape[2..].iter().product::<usize>());
    lens.iter()
        .enumerate()
        .flat_map(|(b, &n)| {
            let p = b * seq + n - 1;
            values[p * width..(p + 1) * width].iter().copied()
        })
        .collect()
}

pub fn compare(
    model: &DecisionTransformer,
    policy: &Policy,
    windows: &Windows,
) -> Result<Comparison> {
    let reference = tch::no_grad(|| model.forward(&windows.tokens, &windows.pad, false));
    let outputs = policy.forward(&windows.input)?;
    for (name, t) in reference.named() {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let got = &outputs.get(name)?.shape;
        if *got != shape {
            bail!("output `{name}`: tract's shape {got:?}, tch's {shape:?}");
        }
    }
    let worst = worst_difference(&reference, |name| {
        outputs.get(name).ok().map(|o| o.data.clone())
    })?;

    let input = &windows.input;
    let lens: Vec<usize> = input
        .pad_mask
        .chunks(input.seq)
        .map(|row| row.iter().filter(|&&p| !p).count())
        .collect();
    let last_names = policy.meta().head.last_output_names();
    let reference_last = reference
        .named()
        .into_iter()
        .zip(&last_names)
        .map(|((_, t), last)| {
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            Ok((
                (*last).to_owned(),
                at_last_positions(&to_vec(t)?, &shape, &lens),
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let outputs_last = policy.forward_last(input)?;
    let worst_last = worst_of(&reference_last, |name| {
        outputs_last.get(name).ok().map(|o| o.data.clone())
    })?;
    Ok(Comparison {
        reference,
        outputs,
        worst,
        reference_last,
        outputs_last,
        worst_last,
    })
}

/// The windows `dtpipe export-onnx` checks a policy on: rows of K, 1, ⌈K/2⌉ and K − 1 tokens
/// padded to K (the runtime's fixed-shape plan), and for K > 1 the same pattern at ⌈K/2⌉ (its
/// symbolic plan).
pub fn export_cases(k: usize) -> Vec<(usize, Vec<usize>)> {
    let mut shapes = vec![k];
    if k > 1 {
        shapes.push(k.div_ceil(2));
    }
    shapes
        .into_iter()
        .map(|seq| {
            (
                seq,
                vec![seq, 1, seq.div_ceil(2), seq.saturating_sub(1).max(1)],
            )
        })
        .collect()
}

/// Loads the exported `bytes` in tract and the run's `checkpoint` in tch and compares them on
/// [`export_cases`]; returns the worst relative difference, or an error above [`TOLERANCE`].
/// With `check_file`, also writes the inputs and both sets of outputs there as JSON (for other
/// runtimes' parity tests).
pub fn verify_export(
    run: &Path,
    checkpoint: &Path,
    bytes: &[u8],
    check_file: Option<&Path>,
) -> Result<f64> {
    let policy = Policy::from_bytes(bytes).context("the exported policy does not load in tract")?;
    let ckpt = checkpoint.to_string_lossy();
    let (config, _vs, model) = dtpipe_train::load_run_model(run, &ckpt, Device::Cpu)?;
    let m = &config.model;
    let mut worst = 0.0f64;
    let mut cases = Vec::new();
    // The random windows repeat from export to export (and into the check file).
    dtpipe_train::random::with_seed(0, || -> Result<()> {
        for (seq, lens) in export_cases(m.context) {
            let windows =
                random_windows(&config.normalization, m.obs_dim, m.action_dim, seq, &lens)?;
            let c = compare(&model, &policy, &windows)?;
            let case_worst = c.worst_overall();
            if case_worst.relative > TOLERANCE {
                bail!("verification failed (seq {seq}): tract's {case_worst} > {TOLERANCE:.0e}");
            }
            worst = worst.max(case_worst.relative);
            if check_file.is_some() {
                let mut tch_out = serde_json::Map::new();
                for (name, t) in c.reference.named() {
                    tch_out.insert(
                        name.to_owned(),
                        json!({"shape": t.size(), "data": to_vec(t)?}),
                    );
                }
                for ((name, data), o) in c.reference_last.iter().zip(&c.outputs_last.0) {
                    tch_out.insert(name.clone(), json!({"shape": o.shape, "data": data}));
                }
                let input = &windows.input;
                cases.push(json!({
                    "batch": input.batch, "seq": seq,
                    "obs": input.obs, "prev_action": input.prev_action, "rtg": input.rtg,
                    "pad_mask": input.pad_mask,
                    "tch": tch_out,
                    "tract": outputs_json(c.outputs.0.iter().chain(&c.outputs_last.0)),
                }));
            }
        }
        Ok(())
    })?;
    if let Some(path) = check_file {
        let text = serde_json::to_string(&json!({"tolerance": TOLERANCE, "cases": cases}))?;
        dtpipe_core::write_atomic(path, text.as_bytes())?;
    }
    Ok(worst)
}

fn outputs_json<'a>(outputs: impl Iterator<Item = &'a Output>) -> serde_json::Value {
    let map: serde_json::Map<String, serde_json::Value> = outputs
        .map(|o| (o.name.clone(), json!({"shape": o.shape, "data": o.data})))
        .collect();
    serde_json::Value::Object(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(mean: &[f32], log_std: &[f32]) -> HeadOutput {
        let t = |v: &[f32]| Tensor::from_slice(v).view([1, 1, v.len() as i64]);
        HeadOutput::Gaussian {
            mean: t(mean),
            log_std: t(log_std),
        }
    }

    #[test]
    fn differences_are_relative_above_one_and_absolute_below() {
        let reference = gaussian(&[1000.0, 0.5], &[0.0, 0.0]);
        let other = |mean: Vec<f32>| {
            move |name: &str| match name {
                "mean" => Some(mean.clone()),
                _ => Some(vec![0.0, 0.0]),
            }
        };
        let d = worst_difference(&reference, other(vec![1000.5, 0.5005])).unwrap();
        assert!(d.relative <= TOLERANCE, "{d}");
        let d = worst_difference(&reference, other(vec![1000.0, 0.5012])).unwrap();
        assert!(d.relative > TOLERANCE);
        assert_eq!((d.output.as_str(), d.index), ("mean", 1));
        assert!(worst_difference(&reference, other(vec![1.0, f32::NAN])).is_err());
        assert!(worst_difference(&reference, other(vec![1.0])).is_err());
        assert!(worst_difference(&reference, |_| None).is_err());
    }
}
