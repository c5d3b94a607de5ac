//! A safetensors checkpoint's `model.*` tensors, read without libtorch. The run's
//! `config.json` and the checkpoint names are the shared contract (`dtpipe_core::run`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use dtpipe_core::run::{MODEL_PREFIX, STEP_TENSOR};
use safetensors::{Dtype, SafeTensors};

/// One f32 tensor: shape and row-major values.
#[derive(Debug, Clone)]
pub struct Weight {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A checkpoint's `model.*` tensors (prefix stripped) and the trainer's step, when present.
#[derive(Debug)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub tensors: HashMap<String, Weight>,
    pub step: Option<u64>,
}

impl Checkpoint {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        let st = SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not a safetensors file", path.display()))?;
        let mut tensors = HashMap::new();
        let mut step = None;
        for (name, view) in st.tensors() {
            if name == STEP_TENSOR && view.dtype() == Dtype::I64 && view.data().len() == 8 {
                let raw: [u8; 8] = view.data().try_into().expect("8 bytes");
                step = u64::try_from(i64::from_le_bytes(raw)).ok();
                continue;
            }
            let Some(short) = name.strip_prefix(MODEL_PREFIX) else {
                continue;
            };
            if view.dtype() != Dtype::F32 {
                bail!(
                    "{}: `{name}` is {:?}, expected F32",
                    path.display(),
                    view.dtype()
                );
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let shape = view.shape().to_vec();
            ensure!(
                shape.iter().product::<usize>() == data.len(),
                "{}: `{name}` has {} values for shape {shape:?}",
                path.display(),
                data.len()
            );
            tensors.insert(short.to_owned(), Weight { shape, data });
        }
        if tensors.is_empty() {
            bail!(
                "{}: no `{MODEL_PREFIX}*` tensors (not a dtpipe checkpoint)",
                path.display()
            );
        }
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
            step,
        })
    }

    /// The tensor `name` (without `model.`), which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&Weight> {
        let w = self.tensors.get(name).with_context(|| {
            format!("{}: no tensor `{MODEL_PREFIX}{name}`", self.path.display())
        })?;
        if w.shape != shape {
            bail!(
                "{}: `{MODEL_PREFIX}{name}` is {:?}, the config says {shape:?} (config and \
                 checkpoint disagree)",
                self.path.display(),
                w.shape
            );
        }
        if let Some(bad) = w.data.iter().find(|v| !v.is_finite()) {
            bail!(
                "{}: `{MODEL_PREFIX}{name}` holds a non-finite value ({bad})",
                self.path.display()
            );
        }
        Ok(w)
    }
}
