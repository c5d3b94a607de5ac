//! `dtpipe export-onnx`: a run's checkpoint → an ONNX policy (`dtpipe_export`), checked against
//! the tch model before it is put in place (`dtpipe_export::verify`: the exported graph run by
//! tract and the checkpoint run by tch must agree on random inputs, padded windows included).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dtpipe_export::verify::{TOLERANCE, verify_export};
use dtpipe_export::{ExportOptions, export_run};

#[derive(clap::Args)]
pub struct Args {
    /// The run directory written by `dtpipe train`.
    #[arg(long)]
    run: PathBuf,
    /// `best`, `last` or a path to a checkpoint of this run.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// The ONNX file to write (under a temporary name, renamed once checked).
    #[arg(long)]
    output: PathBuf,
    /// Replace an existing --output (only once the new file is written and checked; a failed
    /// export leaves the old one as it was).
    #[arg(long)]
    overwrite: bool,
    /// ONNX opset (17 to 21; GELU is written in its erf form below 20).
    #[arg(long, default_value_t = dtpipe_export::DEFAULT_OPSET)]
    opset: i64,
    /// Skip the tract-vs-tch check.
    #[arg(long)]
    no_verify: bool,
    /// Also write the check's inputs and both sets of outputs to this JSON file (for other
    /// runtimes' parity tests) [default: none].
    #[arg(long, conflicts_with = "no_verify")]
    check_file: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    if args.output.exists() && !args.overwrite {
        anyhow::bail!(
            "output {} already exists (pass --overwrite to replace it)",
            args.output.display()
        );
    }
    crate::report_stale(&dtpipe_core::remove_stale_partials(&args.output));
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
        verify_export(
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
        c.head.name(),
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
    dtpipe_core::replace_atomically(output, |tmp| {
        std::fs::write(tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
        check().map_err(|e| e.context(format!("{} was not written", output.display())))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::bail;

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
