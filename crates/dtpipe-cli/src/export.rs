//! `dtpipe export-onnx`: a run's checkpoint → an ONNX policy (`dtpipe_export`), checked against
//! the tch model before it is put in place: the exported graph run by tract (`dtpipe_runtime`)
//! and the checkpoint run by tch must agree on random inputs, padded windows included.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use dtpipe_export::{ExportOptions, export_run};
use dtpipe_runtime::{ForwardInput, Outputs, Policy};
use serde_json::json;
use tch::{Device, Kind, Tensor};

/// Largest allowed |tract − tch| relative to max(1, |tch|). Not tighter: both are float32, and
/// libtorch's own outputs moved by up to 2.5e-4 when an input moved by one rounding step (a
/// 2-step policy's export was refused at 1.02e-4 on a `log_stds` value, whose tanh squashing
/// scales differences by half its range); a wrong graph (a lost mask, a mis-folded LayerNorm)
/// is off by far more.
pub const TOLERANCE: f64 = 1e-3;

#[derive(clap::Args)]
pub struct Args {
    /// The run directory written by `dtpipe train`.
    #[arg(long)]
    run: PathBuf,
    /// `best`, `last` or a path to a checkpoint of this run.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// The ONNX file to write (replaced atomically; left alone when the check fails).
    #[arg(long)]
    output: PathBuf,
    /// ONNX opset (17 to 21; GELU is written in its erf form below 20).
    #[arg(long, default_value_t = dtpipe_export::DEFAULT_OPSET)]
    opset: i64,
    /// Skip the tract-vs-tch check.
    #[arg(long)]
    no_verify: bool,
    /// Also write the check's inputs and both sets of outputs to this JSON file (for other
    /// runtimes' parity tests).
    #[arg(long, conflicts_with = "no_verify")]
    check_file: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let export = export_run(
        &args.run,
        &args.checkpoint,
        &ExportOptions { opset: args.opset },
    )?;
    let bytes = export.to_bytes();
    let worst = write_checked(&args.output, &bytes, || {
        if args.no_verify {
            return Ok(None);
        }
        verify(
            &args.run,
            &export.checkpoint,
            &bytes,
            args.check_file.as_deref(),
        )
        .map(Some)
    })?;
    let c = &export.config.model;
    println!(
        "{}: {} head, K = {}, obs {} → action {}, opset {}, {:.1} MB (from {})",
        args.output.display(),
        c.head,
        c.context,
        c.obs_dim,
        c.action_dim,
        args.opset,
        bytes.len() as f64 / 1e6,
        export.checkpoint.display()
    );
    match worst {
        Some(w) => println!(
            "  verified: tract matches tch, max |Δ| / max(1, |tch|) = {w:.2e} (limit {TOLERANCE:.0e})"
        ),
        None => println!("  not verified (--no-verify)"),
    }
    Ok(())
}

/// Writes `bytes` under a temporary name beside `output`, runs `check`, and renames the file to
/// `output` only when the check passed; otherwise removes it.
fn write_checked<T>(output: &Path, bytes: &[u8], check: impl FnOnce() -> Result<T>) -> Result<T> {
    let tmp = dtpipe_train::run::partial_path(output);
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    match check() {
        Ok(v) => {
            std::fs::rename(&tmp, output)
                .with_context(|| format!("cannot rename to {}", output.display()))?;
            Ok(v)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e.context(format!("{} was not written", output.display())))
        }
    }
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(Vec::<f32>::try_from(
        t.to_kind(Kind::Float).contiguous().flatten(0, -1),
    )?)
}

/// Random raw inputs around the training statistics: each dim is `mean + std · N(0, 1)`.
fn random_part(b: i64, l: i64, mean: &[f32], std: &[f32]) -> Tensor {
    let d = mean.len() as i64;
    let z = Tensor::randn([b, l, d], (Kind::Float, Device::Cpu));
    z * Tensor::from_slice(std) + Tensor::from_slice(mean)
}

/// Runs both models on a few batches (full windows, right-padded windows, shorter windows) and
/// returns the worst relative difference; fails above [`TOLERANCE`].
fn verify(run: &Path, checkpoint: &Path, bytes: &[u8], check_file: Option<&Path>) -> Result<f64> {
    let policy = Policy::from_bytes(bytes).context("the exported policy does not load in tract")?;
    let ckpt = checkpoint.to_string_lossy();
    let (config, _vs, model) = dtpipe_train::load_run_model(run, &ckpt, Device::Cpu)?;
    let (s, a, k) = (
        config.model.obs_dim,
        config.model.action_dim,
        config.model.context,
    );
    let norm = &config.normalization;
    tch::manual_seed(0);
    let mut worst = 0.0f64;
    let mut cases = Vec::new();
    // Window lengths per row for sequence lengths K and, if shorter, ⌈K/2⌉.
    let mut shapes = vec![k];
    if k > 1 {
        shapes.push(k.div_ceil(2));
    }
    for seq in shapes {
        let lens: Vec<usize> = vec![seq, 1, seq.div_ceil(2), seq.saturating_sub(1).max(1)];
        let (b, l) = (lens.len() as i64, seq as i64);
        let obs = random_part(b, l, &norm.mean[..s], &norm.std[..s]);
        let prev = random_part(b, l, &norm.mean[s..s + a], &norm.std[s..s + a]).clamp(-1.0, 1.0);
        let rtg = random_part(b, l, &norm.mean[s + a..], &norm.std[s + a..]);
        let pad: Vec<bool> = lens
            .iter()
            .flat_map(|&n| (0..seq).map(move |t| t >= n))
            .collect();
        let pad_t = Tensor::from_slice(&pad).view([b, l]);
        let tokens = Tensor::cat(&[&obs, &prev, &rtg], -1);
        let reference = tch::no_grad(|| model.forward(&tokens, &pad_t, false));
        let input = ForwardInput {
            batch: b as usize,
            seq,
            obs: to_vec(&obs)?,
            prev_action: to_vec(&prev)?,
            rtg: to_vec(&rtg)?,
            pad_mask: pad,
        };
        let got = policy.forward(&input)?;
        let mut tch_out = serde_json::Map::new();
        for (name, t) in reference.named() {
            let want = to_vec(t)?;
            let have = &got.get(name)?.data;
            worst = worst.max(compare(name, seq, &want, have)?);
            tch_out.insert(name.to_owned(), json!({"shape": t.size(), "data": want}));
        }
        if check_file.is_some() {
            cases.push(json!({
                "batch": input.batch, "seq": seq,
                "obs": input.obs, "prev_action": input.prev_action, "rtg": input.rtg,
                "pad_mask": input.pad_mask,
                "tch": tch_out,
                "tract": outputs_json(&got),
            }));
        }
    }
    if let Some(path) = check_file {
        let text = serde_json::to_string(&json!({"tolerance": TOLERANCE, "cases": cases}))?;
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(worst)
}

/// The worst |tract − tch| / max(1, |tch|) of one output; an error above [`TOLERANCE`] or on NaN.
fn compare(name: &str, seq: usize, want: &[f32], have: &[f32]) -> Result<f64> {
    if want.len() != have.len() {
        bail!(
            "output `{name}`: tch has {} values, tract {}",
            want.len(),
            have.len()
        );
    }
    let mut worst = 0.0f64;
    for (i, (w, h)) in want.iter().zip(have).enumerate() {
        let rel = f64::from((w - h).abs()) / f64::from(w.abs()).max(1.0);
        if rel.is_nan() || rel > TOLERANCE {
            bail!(
                "verification failed: output `{name}` (seq {seq}) value {i}: tract {h}, tch {w} \
                 (|Δ| / max(1, |tch|) = {rel:.2e} > {TOLERANCE:.0e})"
            );
        }
        worst = worst.max(rel);
    }
    Ok(worst)
}

fn outputs_json(outputs: &Outputs) -> serde_json::Value {
    let map: serde_json::Map<String, serde_json::Value> = outputs
        .0
        .iter()
        .map(|o| (o.name.clone(), json!({"shape": o.shape, "data": o.data})))
        .collect();
    serde_json::Value::Object(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compare_is_relative_above_one_and_absolute_below() {
        assert!(compare("x", 1, &[1000.0, 0.5], &[1000.5, 0.5005]).unwrap() <= TOLERANCE);
        let e = compare("logits", 3, &[0.5], &[0.5012])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("verification failed: output `logits` (seq 3) value 0"),
            "{e}"
        );
        assert!(compare("x", 1, &[1.0], &[f32::NAN]).is_err());
        assert!(compare("x", 1, &[1.0, 2.0], &[1.0]).is_err());
    }

    #[test]
    fn a_failed_check_leaves_no_file_and_a_passed_one_replaces_it() {
        let dir = tempfile::tempdir().unwrap();
        let tmp = dir.path();
        let output = tmp.join("policy.onnx");
        std::fs::write(&output, b"old").unwrap();
        let e = write_checked(&output, b"new", || -> Result<()> { bail!("mismatch") }).unwrap_err();
        assert!(
            format!("{e:#}").contains("was not written: mismatch"),
            "{e:#}"
        );
        assert_eq!(std::fs::read(&output).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(tmp).unwrap().count(), 1);
        write_checked(&output, b"new", || Ok(())).unwrap();
        assert_eq!(std::fs::read(&output).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(tmp).unwrap().count(), 1);
    }
}
