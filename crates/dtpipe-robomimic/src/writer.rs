use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::{FixedAscii, VarLenUnicode};
use ndarray::{Array1, Array2};

use crate::DataError;

/// One demo to write, with robomimic's dtypes.
#[derive(Debug, Clone)]
pub struct DemoRecord {
    pub name: String,
    /// The MuJoCo model XML the demo was recorded in.
    pub model_file: String,
    pub actions: Array2<f64>,
    pub rewards: Array1<f64>,
    pub dones: Array1<i64>,
    pub states: Array2<f64>,
    /// `obs/<key>`, in the order given.
    pub obs: Vec<(String, Array2<f64>)>,
    /// `next_obs/<key>`.
    pub next_obs: Vec<(String, Array2<f64>)>,
}

/// Writes a robomimic file under a temporary name beside `path` (`.<stem>.partial-<pid>.hdf5`)
/// and renames it to `path` on [`finish`](Self::finish). Dropped unfinished, it removes the
/// partial file, so nothing half-written is left behind; those of killed processes are removed
/// when the next writer of the same path starts ([`stale_removed`](Self::stale_removed)).
pub struct RobomimicWriter {
    path: PathBuf,
    partial: PathBuf,
    stale_removed: Vec<PathBuf>,
    file: Option<hdf5::File>,
    total: i64,
    compress: bool,
}

impl RobomimicWriter {
    /// Starts a file. Refuses to replace an existing `path` unless `overwrite`.
    pub fn create(path: impl AsRef<Path>, overwrite: bool) -> Result<Self, DataError> {
        let path = path.as_ref().to_path_buf();
        if path.exists() && !overwrite {
            return Err(DataError::file(
                &path,
                "already exists (pass --overwrite to replace it)",
            ));
        }
        let stale_removed = dtpipe_core::remove_stale_partials(&path);
        let partial = dtpipe_core::partial_path(&path);
        let file = hdf5::File::create(&partial)
            .map_err(|e| DataError::file(&partial, format!("cannot create: {e}")))?;
        file.create_group("data")
            .map_err(|e| DataError::file(&partial, e.to_string()).key("data"))?;
        Ok(Self {
            path,
            partial,
            stale_removed,
            file: Some(file),
            total: 0,
            compress: false,
        })
    }

    /// The temporary files of processes no longer running that `create` removed.
    pub fn stale_removed(&self) -> &[PathBuf] {
        &self.stale_removed
    }

    /// Gzip-compresses `obs` and `next_obs`, as robomimic's conversion script can.
    pub fn compress_obs(mut self, yes: bool) -> Self {
        self.compress = yes;
        self
    }

    fn err(&self, demo: &str, key: &str, e: impl std::fmt::Display) -> DataError {
        DataError::file(&self.partial, e.to_string())
            .demo(demo)
            .key(key)
    }

    pub fn write_demo(&mut self, demo: &DemoRecord) -> Result<(), DataError> {
        let file = self.file.as_ref().expect("writer used after finish");
        let name = demo.name.as_str();
        let len = demo.actions.nrows();
        let group = file
            .group("data")
            .and_then(|d| d.create_group(name))
            .map_err(|e| self.err(name, "", e))?;
        let vlen =
            |s: &str| VarLenUnicode::from_str(s).map_err(|e| self.err(name, "model_file", e));
        group
            .new_attr::<i64>()
            .create("num_samples")
            .and_then(|a| a.write_scalar(&(len as i64)))
            .map_err(|e| self.err(name, "attrs/num_samples", e))?;
        // A variable-length string: model XMLs are ~40-47 KB, and fixed-length attributes over
        // 64 KB fail.
        let model_file = vlen(&demo.model_file)?;
        group
            .new_attr::<VarLenUnicode>()
            .create("model_file")
            .and_then(|a| a.write_scalar(&model_file))
            .map_err(|e| self.err(name, "attrs/model_file", e))?;
        let put2 = |g: &hdf5::Group, key: &str, data: &Array2<f64>, compress: bool| {
            let builder = g.new_dataset_builder();
            let builder = if compress {
                builder.deflate(4)
            } else {
                builder
            };
            builder
                .with_data(data)
                .create(key)
                .map(|_| ())
                .map_err(|e| self.err(name, key, e))
        };
        put2(&group, "actions", &demo.actions, false)?;
        put2(&group, "states", &demo.states, false)?;
        group
            .new_dataset_builder()
            .with_data(&demo.rewards)
            .create("rewards")
            .map_err(|e| self.err(name, "rewards", e))?;
        group
            .new_dataset_builder()
            .with_data(&demo.dones)
            .create("dones")
            .map_err(|e| self.err(name, "dones", e))?;
        for (sub, items) in [("obs", &demo.obs), ("next_obs", &demo.next_obs)] {
            let g = group
                .create_group(sub)
                .map_err(|e| self.err(name, sub, e))?;
            for (key, values) in items {
                put2(&g, key, values, self.compress)?;
            }
        }
        self.total += len as i64;
        Ok(())
    }

    /// Writes `data` attrs (`total`, `env_args`) and the masks, closes the file and renames it.
    pub fn finish(
        mut self,
        env_args: &str,
        masks: &BTreeMap<String, Vec<String>>,
    ) -> Result<PathBuf, DataError> {
        let file = self.file.take().expect("writer used after finish");
        let err = |key: &str, e: &dyn std::fmt::Display| {
            DataError::file(&self.partial, e.to_string()).key(key)
        };
        let data = file.group("data").map_err(|e| err("data", &e))?;
        data.new_attr::<i64>()
            .create("total")
            .and_then(|a| a.write_scalar(&self.total))
            .map_err(|e| err("data.attrs/total", &e))?;
        let env_args_value =
            VarLenUnicode::from_str(env_args).map_err(|e| err("data.attrs/env_args", &e))?;
        data.new_attr::<VarLenUnicode>()
            .create("env_args")
            .and_then(|a| a.write_scalar(&env_args_value))
            .map_err(|e| err("data.attrs/env_args", &e))?;
        if !masks.is_empty() {
            let group = file.create_group("mask").map_err(|e| err("mask", &e))?;
            for (key, demos) in masks {
                // robomimic writes masks as numpy bytes arrays (fixed-length strings).
                let values = demos
                    .iter()
                    .map(|d| FixedAscii::<64>::from_ascii(d.as_bytes()))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| err(&format!("mask/{key}"), &e))?;
                group
                    .new_dataset_builder()
                    .with_data(&Array1::from(values))
                    .create(key.as_str())
                    .map_err(|e| err(&format!("mask/{key}"), &e))?;
            }
        }
        file.close().map_err(|e| err("", &e))?;
        std::fs::rename(&self.partial, &self.path).map_err(|e| {
            DataError::file(
                &self.path,
                format!("cannot rename the finished file into place: {e}"),
            )
        })?;
        Ok(self.path.clone())
    }
}

impl Drop for RobomimicWriter {
    fn drop(&mut self) {
        if let Some(file) = self.file.take() {
            drop(file);
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_writers_partial_file_is_removed_by_the_next_one_and_nothing_is_left() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("lift_ph.hdf5");
        // pid 4194305 is above Linux's pid_max limit, so no process has it.
        let dead = tmp.path().join(".lift_ph.partial-4194305.hdf5");
        std::fs::write(&dead, b"half a file").unwrap();
        let writer = RobomimicWriter::create(&path, false).unwrap();
        assert_eq!(writer.stale_removed(), std::slice::from_ref(&dead));
        assert!(!dead.exists());
        assert!(writer.partial.exists() && !path.exists());
        drop(writer);
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
    }

    #[test]
    fn the_same_demos_written_at_different_times_give_the_same_bytes() {
        use crate::synthetic::{SyntheticConfig, Tier, generate};
        let tmp = tempfile::tempdir().unwrap();
        let data = generate(SyntheticConfig {
            tier: Tier::Mh,
            demos: 3,
            seed: 5,
        });
        let write = |name: &str| {
            let mut w = RobomimicWriter::create(tmp.path().join(name), false).unwrap();
            for demo in &data.demos {
                w.write_demo(demo).unwrap();
            }
            std::fs::read(w.finish(&data.env_args, &data.masks).unwrap()).unwrap()
        };
        let first = write("a.hdf5");
        // HDF5 can stamp objects with their modification time, to the second (hdf5-metno
        // turns it off for datasets, as h5py does; a stamped dataset fails this test): a file
        // written a second later would differ. A dataset made from a collection run again has
        // the same manifest only if its files have the same bytes.
        std::thread::sleep(std::time::Duration::from_millis(1100));
        let second = write("b.hdf5");
        assert!(first.len() > 10_000, "{} bytes", first.len());
        assert!(first == second, "the two files differ");
    }
}
