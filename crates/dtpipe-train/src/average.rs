//! An exponential moving average of the weights (`--ema-decay`): the policy a run hands on.
//!
//! At a constant learning rate the optimizer's iterate keeps moving, and policies a few thousand
//! steps apart can differ by tens of points of success while their losses agree. The average
//! `avg ← d·avg + (1 − d)·w`, taken after every step, follows the iterate's trend without its
//! step-to-step noise. Checkpoints store the average as the policy (`model.*`) and the iterate
//! beside it (`iterate.*`), so validation, the `best` checkpoint, the export and evaluation all
//! see the average while a resumed run continues the iterate bit for bit.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use tch::{Tensor, nn};

/// One averaged variable: the model's tensor (shared storage) and its average.
#[derive(Debug)]
struct Averaged {
    name: String,
    value: Tensor,
    average: Tensor,
}

#[derive(Debug)]
pub struct WeightAverage {
    /// Every variable with a gradient, in name order; the others (normalization constants)
    /// never change and are the model's own.
    params: Vec<Averaged>,
}

impl WeightAverage {
    /// Starts the average at the model's current weights.
    pub fn new(vs: &nn::VarStore) -> Self {
        let params = crate::run::trainable_tensors(vs)
            .into_iter()
            .map(|(name, value)| Averaged {
                average: tch::no_grad(|| value.detach().copy()),
                name,
                value,
            })
            .collect();
        Self { params }
    }

    /// Folds the model's weights in with `decay` (the average keeps `decay` of itself).
    pub fn update(&mut self, decay: f64) {
        tch::no_grad(|| {
            for p in &mut self.params {
                let _ = p.average.lerp_(&p.value, 1.0 - decay);
            }
        });
    }

    /// Runs `f` with the average in the model's variables, then puts the iterate back.
    pub fn with_average_weights<T>(&self, f: impl FnOnce() -> T) -> T {
        let iterate: Vec<Tensor> = tch::no_grad(|| {
            self.params
                .iter()
                .map(|p| {
                    let saved = p.value.detach().copy();
                    p.value.shallow_clone().copy_(&p.average);
                    saved
                })
                .collect()
        });
        let out = f();
        tch::no_grad(|| {
            for (p, saved) in self.params.iter().zip(&iterate) {
                p.value.shallow_clone().copy_(saved);
            }
        });
        out
    }

    /// The average of variable `name` (a variable without gradients has none).
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.params
            .iter()
            .find(|p| p.name == name)
            .map(|p| &p.average)
    }

    /// Restores the average from a checkpoint's `prefix`-named tensors.
    pub fn load(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
        path: &Path,
    ) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for p in &mut self.params {
                let key = format!("{prefix}{}", p.name);
                let saved = tensors
                    .get(&key)
                    .with_context(|| format!("{}: no tensor `{key}`", path.display()))?;
                if saved.size() != p.average.size() {
                    bail!(
                        "{}: `{key}` is {:?}, the model's is {:?}",
                        path.display(),
                        saved.size(),
                        p.average.size()
                    );
                }
                p.average.copy_(saved);
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    fn store() -> (nn::VarStore, Tensor) {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().zeros("w", &[3]);
        (vs, w)
    }

    #[test]
    fn the_average_follows_the_weights_and_swaps_back() {
        let (vs, mut w) = store();
        let mut avg = WeightAverage::new(&vs);
        tch::no_grad(|| {
            let _ = w.fill_(1.0);
        });
        avg.update(0.75);
        tch::no_grad(|| {
            let _ = w.fill_(2.0);
        });
        avg.update(0.75);
        // 0 → 0.25 → 0.25·0.75 + 2·0.25 = 0.6875
        let a = avg.get("w").unwrap().double_value(&[0]);
        assert!((a - 0.6875).abs() < 1e-6, "{a}");
        let seen = avg.with_average_weights(|| w.sum(Kind::Double).double_value(&[]));
        assert!((seen - 3.0 * 0.6875).abs() < 1e-5, "{seen}");
        assert_eq!(w.double_value(&[2]), 2.0, "the iterate is back");
    }

    #[test]
    fn a_checkpoint_without_the_average_is_refused_by_name() {
        let (vs, _w) = store();
        let mut avg = WeightAverage::new(&vs);
        let err = avg
            .load(&HashMap::new(), "model.", Path::new("c.safetensors"))
            .unwrap_err();
        assert!(format!("{err:#}").contains("`model.w`"), "{err:#}");
    }
}
