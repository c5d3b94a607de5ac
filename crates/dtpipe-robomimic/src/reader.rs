use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdf5::types::{FixedAscii, FixedUnicode, TypeDescriptor, VarLenAscii, VarLenUnicode};

use ndarray::{Array1, Array2};

use crate::{DataError, DemoRecord};

/// Actions may exceed [-1, 1] by this much (float64 → float32 rounding, writers that clip late).
const ACTION_TOLERANCE: f32 = 1e-5;

/// An open robomimic HDF5 file: its demo list, env_args and masks, read up front.
pub struct RobomimicFile {
    path: PathBuf,
    data: hdf5::Group,
    demos: Vec<String>,
    env_args: String,
    masks: BTreeMap<String, Vec<String>>,
    total: Option<u64>,
}

/// One demo's arrays, validated, with the selected observation keys concatenated in order.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoArrays {
    pub name: String,
    pub len: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Row-major `[len, obs_dim]`.
    pub obs: Vec<f32>,
    /// Row-major `[len, action_dim]`.
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub dones: Vec<bool>,
}

/// Sorts demo names numerically by their suffix (`demo_2` before `demo_10`); other names last.
pub fn sort_demo_names(names: &mut [String]) {
    fn number(name: &str) -> Option<u64> {
        name.rsplit('_').next()?.parse().ok()
    }
    names.sort_by(|a, b| match (number(a), number(b)) {
        (Some(x), Some(y)) => x.cmp(&y).then_with(|| a.cmp(b)),
        (Some(_), None) => std::cmp::Ordering::Less,
        (None, Some(_)) => std::cmp::Ordering::Greater,
        (None, None) => a.cmp(b),
    });
}

impl RobomimicFile {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref().to_path_buf();
        let err = |problem: String| DataError::file(&path, problem);
        if !path.exists() {
            return Err(err("no such file".into()));
        }
        let file = hdf5::File::open(&path).map_err(|e| {
            err(format!(
                "not a readable HDF5 file (truncated or another format?): {e}"
            ))
        })?;
        let data = file
            .group("data")
            .map_err(|_| err("no `data` group: not a robomimic dataset".into()).key("data"))?;
        let mut demos = data
            .member_names()
            .map_err(|e| err(format!("cannot list `data`: {e}")).key("data"))?;
        demos.retain(|name| data.group(name).is_ok());
        sort_demo_names(&mut demos);
        let env_args = match data.attr("env_args") {
            Ok(attr) => read_string(&attr).map_err(|e| {
                err(format!("unreadable attribute: {e}")).key("data.attrs/env_args")
            })?,
            Err(_) => {
                return Err(
                    err("missing attribute `env_args` on `data`".into()).key("data.attrs/env_args")
                );
            }
        };
        let total = data
            .attr("total")
            .ok()
            .and_then(|a| a.read_scalar::<i64>().ok())
            .map(|t| t as u64);
        let masks = read_masks(&file).map_err(|(key, problem)| err(problem).key(key))?;
        Ok(Self {
            path,
            data,
            demos,
            env_args,
            masks,
            total,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Demo names, sorted numerically.
    pub fn demo_names(&self) -> &[String] {
        &self.demos
    }

    /// The `env_args` attribute, verbatim (a JSON string).
    pub fn env_args(&self) -> &str {
        &self.env_args
    }

    /// `mask/<key>` → demo names.
    pub fn masks(&self) -> &BTreeMap<String, Vec<String>> {
        &self.masks
    }

    /// The `total` attribute of `data`, if present.
    pub fn total(&self) -> Option<u64> {
        self.total
    }

    fn err(&self, demo: &str, key: &str, problem: impl Into<String>) -> DataError {
        DataError::file(&self.path, problem).demo(demo).key(key)
    }

    fn group(&self, demo: &str) -> Result<hdf5::Group, DataError> {
        self.data
            .group(demo)
            .map_err(|_| DataError::file(&self.path, "no such demo in `data`").demo(demo))
    }

    /// The demo's observation keys and their dims (the second axis of `obs/<key>`), sorted by name.
    pub fn obs_keys(&self, demo: &str) -> Result<Vec<(String, usize)>, DataError> {
        let obs = self
            .group(demo)?
            .group("obs")
            .map_err(|_| self.err(demo, "obs", "missing group"))?;
        let mut keys = obs
            .member_names()
            .map_err(|e| self.err(demo, "obs", e.to_string()))?;
        keys.sort();
        keys.into_iter()
            .map(|key| {
                let shape = obs.dataset(&key).map(|d| d.shape()).unwrap_or_default();
                Ok((key, shape.get(1).copied().unwrap_or(1)))
            })
            .collect()
    }

    /// The demo's length (rows of `actions`), without reading the data.
    pub fn demo_len(&self, demo: &str) -> Result<usize, DataError> {
        let ds = self
            .group(demo)?
            .dataset("actions")
            .map_err(|_| self.err(demo, "actions", "missing dataset"))?;
        Ok(ds.shape().first().copied().unwrap_or(0))
    }

    /// Reads and validates one demo, concatenating `obs_keys` in the given order.
    pub fn read_demo(&self, demo: &str, obs_keys: &[String]) -> Result<DemoArrays, DataError> {
        let group = self.group(demo)?;
        let (actions, len, action_dim) = self.read_matrix(&group, demo, "actions", None)?;
        if len == 0 {
            return Err(self.err(demo, "actions", "empty demo (0 steps)"));
        }
        if let Ok(attr) = group.attr("num_samples")
            && let Ok(n) = attr.read_scalar::<i64>()
            && n as usize != len
        {
            return Err(self.err(
                demo,
                "attrs/num_samples",
                format!("says {n} steps but `actions` has {len}"),
            ));
        }
        for (i, &a) in actions.iter().enumerate() {
            if a.abs() > 1.0 + ACTION_TOLERANCE {
                let (t, d) = (i / action_dim, i % action_dim);
                return Err(self.err(
                    demo,
                    "actions",
                    format!("value {a} at step {t}, dim {d} is outside [-1, 1]"),
                ));
            }
        }
        let rewards = self.read_vector(&group, demo, "rewards", len)?;
        let dones = self
            .read_vector(&group, demo, "dones", len)?
            .into_iter()
            .map(|d| d != 0.0)
            .collect();

        let obs_group = group
            .group("obs")
            .map_err(|_| self.err(demo, "obs", "missing group"))?;
        let mut parts = Vec::with_capacity(obs_keys.len());
        for key in obs_keys {
            let path = format!("obs/{key}");
            if !obs_group.link_exists(key) {
                let available: Vec<String> =
                    self.obs_keys(demo)?.into_iter().map(|(k, _)| k).collect();
                return Err(self.err(
                    demo,
                    &path,
                    format!(
                        "missing observation key (the demo has: {})",
                        available.join(", ")
                    ),
                ));
            }
            parts.push(
                self.read_matrix(&obs_group, demo, key, Some(len))
                    .map_err(|mut e| {
                        e.key = Some(path.clone());
                        e
                    })?,
            );
        }
        let obs_dim = parts.iter().map(|p| p.2).sum();
        let mut obs = Vec::with_capacity(len * obs_dim);
        for t in 0..len {
            for (values, _, dim) in &parts {
                obs.extend_from_slice(&values[t * dim..(t + 1) * dim]);
            }
        }
        Ok(DemoArrays {
            name: demo.to_owned(),
            len,
            obs_dim,
            action_dim,
            obs,
            actions,
            rewards,
            dones,
        })
    }

    /// Reads one demo in full and at full precision (f64), as the writer's [`DemoRecord`]: every
    /// `obs/` and `next_obs/` key, `states` and the `model_file` attribute. For tools that need
    /// more than [`read_demo`](Self::read_demo) gives, such as a physical replay.
    pub fn read_record(&self, demo: &str) -> Result<DemoRecord, DataError> {
        let group = self.group(demo)?;
        let len = self.demo_len(demo)?;
        let matrix = |g: &hdf5::Group, key: &str, path: &str| -> Result<Array2<f64>, DataError> {
            let ds = g
                .dataset(key)
                .map_err(|_| self.err(demo, path, "missing dataset"))?;
            let values = ds
                .read_2d::<f64>()
                .map_err(|e| self.err(demo, path, format!("unreadable as [steps, dim]: {e}")))?;
            if values.nrows() != len {
                return Err(self.err(
                    demo,
                    path,
                    format!("has {} steps but `actions` has {len}", values.nrows()),
                ));
            }
            Ok(values)
        };
        let vector = |key: &str| -> Result<Vec<f64>, DataError> {
            let ds = group
                .dataset(key)
                .map_err(|_| self.err(demo, key, "missing dataset"))?;
            let values = ds
                .read_raw::<f64>()
                .map_err(|e| self.err(demo, key, format!("unreadable: {e}")))?;
            if values.len() != len {
                return Err(self.err(
                    demo,
                    key,
                    format!("has {} values, expected {len}", values.len()),
                ));
            }
            Ok(values)
        };
        let model_file = group
            .attr("model_file")
            .map_err(|_| self.err(demo, "attrs/model_file", "missing attribute"))
            .and_then(|a| {
                read_string(&a).map_err(|e| self.err(demo, "attrs/model_file", e.to_string()))
            })?;
        let series = |sub: &str| -> Result<Vec<(String, Array2<f64>)>, DataError> {
            let g = group
                .group(sub)
                .map_err(|_| self.err(demo, sub, "missing group"))?;
            let mut keys = g
                .member_names()
                .map_err(|e| self.err(demo, sub, e.to_string()))?;
            keys.sort();
            keys.into_iter()
                .map(|k| {
                    let path = format!("{sub}/{k}");
                    Ok((k.clone(), matrix(&g, &k, &path)?))
                })
                .collect()
        };
        let obs = series("obs")?;
        let next_obs = series("next_obs")?;
        Ok(DemoRecord {
            name: demo.to_owned(),
            model_file,
            actions: matrix(&group, "actions", "actions")?,
            rewards: Array1::from(vector("rewards")?),
            dones: Array1::from(
                vector("dones")?
                    .into_iter()
                    .map(|d| d as i64)
                    .collect::<Vec<_>>(),
            ),
            states: matrix(&group, "states", "states")?,
            obs,
            next_obs,
        })
    }

    /// Reads a finite `[T, d]` dataset as f32; `expect_len` checks T.
    fn read_matrix(
        &self,
        group: &hdf5::Group,
        demo: &str,
        key: &str,
        expect_len: Option<usize>,
    ) -> Result<(Vec<f32>, usize, usize), DataError> {
        let ds = group
            .dataset(key)
            .map_err(|_| self.err(demo, key, "missing dataset"))?;
        let shape = ds.shape();
        if shape.len() != 2 {
            return Err(self.err(
                demo,
                key,
                format!(
                    "has rank {} (shape {shape:?}), expected 2: [steps, dim]",
                    shape.len()
                ),
            ));
        }
        let (len, dim) = (shape[0], shape[1]);
        if let Some(expected) = expect_len
            && len != expected
        {
            return Err(self.err(
                demo,
                key,
                format!("has {len} steps but `actions` has {expected}"),
            ));
        }
        let values = read_f32(&ds).map_err(|e| self.err(demo, key, format!("unreadable: {e}")))?;
        check_finite(&values, dim).map_err(|p| self.err(demo, key, p))?;
        Ok((values, len, dim))
    }

    /// Reads a finite `[T]` (or `[T, 1]`) dataset as f32.
    fn read_vector(
        &self,
        group: &hdf5::Group,
        demo: &str,
        key: &str,
        len: usize,
    ) -> Result<Vec<f32>, DataError> {
        let ds = group
            .dataset(key)
            .map_err(|_| self.err(demo, key, "missing dataset"))?;
        let shape = ds.shape();
        let ok_shape = shape == [len] || shape == [len, 1];
        if !ok_shape {
            return Err(self.err(
                demo,
                key,
                format!("has shape {shape:?}, expected [{len}] to match `actions`"),
            ));
        }
        let values = read_f32(&ds).map_err(|e| self.err(demo, key, format!("unreadable: {e}")))?;
        check_finite(&values, 1).map_err(|p| self.err(demo, key, p))?;
        Ok(values)
    }
}

/// Reads any numeric dataset as f32. Reads in the file's own type and converts here: HDF5's
/// conversion path sets up a 1 MB conversion buffer per read, which dominated reading many demos.
fn read_f32(ds: &hdf5::Dataset) -> hdf5::Result<Vec<f32>> {
    use hdf5::types::{FloatSize, IntSize};
    Ok(match ds.dtype()?.to_descriptor()? {
        TypeDescriptor::Float(FloatSize::U4) => ds.read_raw::<f32>()?,
        TypeDescriptor::Float(FloatSize::U8) => ds
            .read_raw::<f64>()?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        TypeDescriptor::Integer(IntSize::U8) => ds
            .read_raw::<i64>()?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        TypeDescriptor::Integer(IntSize::U4) => ds
            .read_raw::<i32>()?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        TypeDescriptor::Unsigned(IntSize::U1) | TypeDescriptor::Boolean => {
            ds.read_raw::<u8>()?.into_iter().map(f32::from).collect()
        }
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => ds
            .read_raw::<f64>()?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        other => return Err(format!("expected numbers, found {other}").into()),
    })
}

fn check_finite(values: &[f32], dim: usize) -> Result<(), String> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(format!(
            "non-finite value {} at step {}, dim {}",
            values[i],
            i / dim.max(1),
            i % dim.max(1)
        )),
    }
}

/// Reads a scalar string dataset or attribute in any of the string encodings h5py writes.
pub(crate) fn read_string(container: &hdf5::Container) -> hdf5::Result<String> {
    let descriptor = container.dtype()?.to_descriptor()?;
    Ok(match descriptor {
        TypeDescriptor::VarLenUnicode => container
            .read_scalar::<VarLenUnicode>()?
            .as_str()
            .to_owned(),
        TypeDescriptor::VarLenAscii => container.read_scalar::<VarLenAscii>()?.as_str().to_owned(),
        TypeDescriptor::FixedAscii(_) => container
            .read_scalar::<FixedAscii<65536>>()?
            .as_str()
            .to_owned(),
        TypeDescriptor::FixedUnicode(_) => container
            .read_scalar::<FixedUnicode<65536>>()?
            .as_str()
            .to_owned(),
        other => return Err(format!("expected a string, found {other}").into()),
    })
}

/// Reads a 1-D array of strings (robomimic masks: fixed-length bytes, or variable-length str).
fn read_string_array(ds: &hdf5::Dataset) -> hdf5::Result<Vec<String>> {
    let descriptor = ds.dtype()?.to_descriptor()?;
    Ok(match descriptor {
        TypeDescriptor::VarLenUnicode => ds
            .read_raw::<VarLenUnicode>()?
            .iter()
            .map(|s| s.as_str().to_owned())
            .collect(),
        TypeDescriptor::VarLenAscii => ds
            .read_raw::<VarLenAscii>()?
            .iter()
            .map(|s| s.as_str().to_owned())
            .collect(),
        TypeDescriptor::FixedAscii(_) => ds
            .read_raw::<FixedAscii<256>>()?
            .iter()
            .map(|s| s.as_str().to_owned())
            .collect(),
        TypeDescriptor::FixedUnicode(_) => ds
            .read_raw::<FixedUnicode<256>>()?
            .iter()
            .map(|s| s.as_str().to_owned())
            .collect(),
        other => return Err(format!("expected strings, found {other}").into()),
    })
}

fn read_masks(file: &hdf5::File) -> Result<BTreeMap<String, Vec<String>>, (String, String)> {
    let mut masks = BTreeMap::new();
    let Ok(group) = file.group("mask") else {
        return Ok(masks);
    };
    let names = group
        .member_names()
        .map_err(|e| ("mask".to_owned(), e.to_string()))?;
    for name in names {
        let key = format!("mask/{name}");
        let ds = group
            .dataset(&name)
            .map_err(|e| (key.clone(), format!("not a dataset: {e}")))?;
        let demos =
            read_string_array(&ds).map_err(|e| (key.clone(), format!("unreadable mask: {e}")))?;
        masks.insert(name, demos);
    }
    Ok(masks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_names_sort_numerically() {
        let mut names: Vec<String> = ["demo_10", "demo_2", "demo_1", "other", "demo_100"]
            .map(String::from)
            .to_vec();
        sort_demo_names(&mut names);
        assert_eq!(names, ["demo_1", "demo_2", "demo_10", "demo_100", "other"]);
    }
}
