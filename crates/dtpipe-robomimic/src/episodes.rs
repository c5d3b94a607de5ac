//! A file's demos as dtpipe [`Episode`]s: the selected obs keys concatenated, the masks that
//! list each demo, and the shape every input of one dataset must share.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;

use dtpipe_core::Episode;

use crate::{DataError, RobomimicFile};

/// Reads the selected demos of one file as episodes.
pub fn read_episodes(
    file: &RobomimicFile,
    tag: &str,
    obs_keys: &[String],
    filter_key: Option<&str>,
) -> Result<Vec<Episode>, DataError> {
    let demos: Vec<String> = match filter_key {
        None => file.demo_names().to_vec(),
        Some(key) => {
            let Some(listed) = file.masks().get(key) else {
                let have: Vec<&str> = file.masks().keys().map(String::as_str).collect();
                return Err(DataError::file(
                    file.path(),
                    format!("no such filter key (the file has: {})", have.join(", ")),
                )
                .key(format!("mask/{key}")));
            };
            let listed: HashSet<&str> = listed.iter().map(String::as_str).collect();
            file.demo_names()
                .iter()
                .filter(|d| listed.contains(d.as_str()))
                .cloned()
                .collect()
        }
    };
    if demos.is_empty() {
        return Err(DataError::file(file.path(), "no demos to read").key("data"));
    }
    // demo → the masks that list it.
    let mut keys_of: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    for (mask, names) in file.masks() {
        for name in names {
            keys_of.entry(name.as_str()).or_default().push(mask.clone());
        }
    }
    demos
        .iter()
        .map(|name| {
            let d = file.read_demo(name, obs_keys)?;
            Ok(Episode {
                source: tag.to_owned(),
                name: d.name,
                filter_keys: keys_of.get(name.as_str()).cloned().unwrap_or_default(),
                obs_dim: d.obs_dim,
                action_dim: d.action_dim,
                obs: d.obs,
                actions: d.actions,
                env_rewards: d.rewards,
                dones: d.dones,
            })
        })
        .collect()
}

/// The obs key dims and action dim of one input, which every input must share.
pub struct InputShape {
    pub path: PathBuf,
    /// (key, dim) in the order asked for.
    pub obs: Vec<(String, usize)>,
    pub action_dim: usize,
}

impl InputShape {
    pub fn of(
        file: &RobomimicFile,
        episodes: &[Episode],
        obs_keys: &[String],
    ) -> Result<Self, DataError> {
        let first = &episodes[0];
        let dims: BTreeMap<String, usize> = file.obs_keys(&first.name)?.into_iter().collect();
        for e in episodes {
            if e.action_dim != first.action_dim {
                let problem = format!(
                    "{}-dim here but {}-dim in `{}`",
                    e.action_dim, first.action_dim, first.name
                );
                return Err(DataError::file(file.path(), problem)
                    .demo(&e.name)
                    .key("actions"));
            }
            if e.obs_dim != first.obs_dim {
                let problem = format!(
                    "selected obs are {}-dim here but {}-dim in `{}`",
                    e.obs_dim, first.obs_dim, first.name
                );
                return Err(DataError::file(file.path(), problem)
                    .demo(&e.name)
                    .key("obs"));
            }
        }
        Ok(Self {
            path: file.path().to_path_buf(),
            obs: obs_keys.iter().map(|k| (k.clone(), dims[k])).collect(),
            action_dim: first.action_dim,
        })
    }

    /// Every input of a dataset must share the first one's dims; errors name the key.
    pub fn check_same(&self, other: &InputShape) -> Result<(), DataError> {
        let differ = |key: String, here: usize, there: usize| {
            let problem = format!(
                "is {here}-dim here but {there}-dim in {}",
                self.path.display()
            );
            Err(DataError::file(&other.path, problem).key(key))
        };
        for ((key, dim), (_, first_dim)) in other.obs.iter().zip(&self.obs) {
            if dim != first_dim {
                return differ(format!("obs/{key}"), *dim, *first_dim);
            }
        }
        if other.action_dim != self.action_dim {
            return differ("actions".into(), other.action_dim, self.action_dim);
        }
        Ok(())
    }
}
