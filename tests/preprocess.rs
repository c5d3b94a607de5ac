//! `dtpipe preprocess` end to end: generated robomimic files in, Parquet and a manifest out.

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::{dtpipe_ok, files, lift_all, s};
use dtpipe_core::RewardSpec;
use dtpipe_dataset::Manifest;
use dtpipe_dataset::read::{read_steps, read_windows};
use dtpipe_robomimic::RobomimicFile;

const KEYS: [&str; 4] = [
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "object",
];

fn preprocess(inputs: &[&Path], out: &Path, extra: &[&str]) -> Manifest {
    common::preprocess(inputs, out, extra);
    Manifest::load(out).unwrap()
}

/// (source, episode) → the episode's steps, read back from the steps table.
fn steps_by_episode(dir: &Path, m: &Manifest) -> HashMap<(String, String), Vec<usize>> {
    let mut out: HashMap<(String, String), Vec<usize>> = HashMap::new();
    let mut offset = 0;
    for shard in &m.steps.shards {
        let source = shard
            .path
            .split('/')
            .nth(1)
            .unwrap()
            .trim_start_matches("source=")
            .to_owned();
        let rows = read_steps(&dir.join(&shard.path)).unwrap();
        for (i, ep) in rows.episode.iter().enumerate() {
            out.entry((source.clone(), ep.clone()))
                .or_default()
                .push(offset + i);
        }
        offset += rows.t.len();
    }
    out
}

#[test]
fn rewards_and_rtg_follow_the_files_and_the_reward_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    let out = tmp.path().join("lift-all");
    let m = preprocess(&[&ph, &mh, &mg], &out, &["--context", "1,3"]);

    assert_eq!(
        m.inputs.iter().map(|i| i.tag.as_str()).collect::<Vec<_>>(),
        ["ph", "mh", "mg"]
    );
    assert_eq!(m.obs_dim, 19);
    assert_eq!(m.action_dim, 7);
    assert_eq!(m.token_dim, 27);
    assert_eq!(m.counts.episodes, 34);

    let spec = RewardSpec::default();
    for (path, tag) in [(&ph, "ph"), (&mh, "mh"), (&mg, "mg")] {
        let file = RobomimicFile::open(path).unwrap();
        let shard = m
            .steps
            .shards
            .iter()
            .find(|sh| sh.path.contains(&format!("source={tag}/")))
            .unwrap();
        let rows = read_steps(&out.join(&shard.path)).unwrap();
        let mut row = 0;
        let mut successes = 0;
        for demo in file.demo_names() {
            let d = file.read_demo(demo, &KEYS.map(String::from)).unwrap();
            let first_success = d.rewards.iter().position(|&r| r >= 1.0);
            successes += usize::from(first_success.is_some());
            for t in 0..d.len {
                assert_eq!(rows.episode[row], *demo);
                assert_eq!(rows.t[row], t as i32);
                assert_eq!(
                    &rows.obs[row * 19..(row + 1) * 19],
                    &d.obs[t * 19..(t + 1) * 19]
                );
                assert_eq!(rows.env_reward[row], d.rewards[t]);
                // The semi-sparse return: 500 - (1-based success step) until success, 0 after.
                let expected = match first_success {
                    Some(s) if t <= s => 500.0 - (s + 1) as f32,
                    _ => 0.0,
                };
                assert_eq!(rows.rtg[row], expected, "{tag}/{demo} t={t}");
                row += 1;
            }
        }
        assert_eq!(row, rows.t.len(), "{tag}: every step and no other");
        assert_eq!(m.counts_per_source[tag].successful_episodes, successes);
        let _ = spec;
    }
}

#[test]
fn windows_match_the_steps_they_come_from() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    let out = tmp.path().join("ds");
    let m = preprocess(
        &[&ph, &mh, &mg],
        &out,
        &["--context", "1,4,20", "--shard-rows", "300"],
    );
    let mut all_steps = dtpipe_dataset::read::StepRows::default();
    for shard in &m.steps.shards {
        let r = read_steps(&out.join(&shard.path)).unwrap();
        all_steps.obs.extend(r.obs);
        all_steps.action.extend(r.action);
        all_steps.rtg.extend(r.rtg);
    }
    let index = steps_by_episode(&out, &m);
    let (s_dim, a_dim, d) = (m.obs_dim, m.action_dim, m.token_dim);

    for k in [1usize, 4, 20] {
        let table = m.windows(k).unwrap();
        assert_eq!(
            table.rows as usize, m.counts.steps,
            "one window per step, k={k}"
        );
        assert!(table.shards.len() > 1, "shard rows split the windows");
        let mut seen = std::collections::HashSet::new();
        for shard in &table.shards {
            let w = read_windows(&out.join(&shard.path)).unwrap();
            assert_eq!(w.len() as u64, shard.rows);
            for i in 0..w.len() {
                let key = (w.source[i].clone(), w.episode[i].clone());
                assert!(
                    seen.insert((key.clone(), w.t[i])),
                    "window {key:?}@{} twice",
                    w.t[i]
                );
                let ep = &index[&key];
                let start = w.t[i] as usize;
                for j in 0..k {
                    let token = &w.tokens[(i * k + j) * d..(i * k + j + 1) * d];
                    let target = &w.actions[(i * k + j) * a_dim..(i * k + j + 1) * a_dim];
                    let padded = w.pad_mask[i * k + j];
                    assert_eq!(padded, start + j >= ep.len());
                    // Padded positions repeat the last valid one.
                    let jj = j.min(ep.len() - 1 - start);
                    let row = ep[start + jj];
                    assert_eq!(
                        &token[..s_dim],
                        &all_steps.obs[row * s_dim..(row + 1) * s_dim]
                    );
                    let prev = &token[s_dim..s_dim + a_dim];
                    // The default token rule (`episode`): zero only at the episode's first step.
                    if start + jj == 0 {
                        assert!(
                            prev.iter().all(|&x| x == 0.0),
                            "an episode's first previous action is zero"
                        );
                    } else {
                        assert_eq!(prev, &all_steps.action[(row - 1) * a_dim..row * a_dim]);
                    }
                    assert_eq!(token[s_dim + a_dim], all_steps.rtg[row]);
                    assert_eq!(target, &all_steps.action[row * a_dim..(row + 1) * a_dim]);
                }
            }
        }
        assert_eq!(seen.len(), m.counts.steps);
    }
}

#[test]
fn same_seed_gives_byte_identical_shards_and_another_seed_another_order() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    let a = preprocess(
        &[&ph, &mh, &mg],
        &tmp.path().join("a"),
        &["--seed", "7", "--context", "3"],
    );
    let b = preprocess(
        &[&ph, &mh, &mg],
        &tmp.path().join("b"),
        &["--seed", "7", "--context", "3"],
    );
    let c = preprocess(
        &[&ph, &mh, &mg],
        &tmp.path().join("c"),
        &["--seed", "8", "--context", "3"],
    );
    assert_eq!(files(&tmp.path().join("a")), files(&tmp.path().join("b")));
    for f in files(&tmp.path().join("a")) {
        let x = std::fs::read(tmp.path().join("a").join(&f)).unwrap();
        let y = std::fs::read(tmp.path().join("b").join(&f)).unwrap();
        assert!(
            x == y,
            "{} differs between runs with the same seed",
            f.display()
        );
    }
    assert_eq!(a.windows, b.windows);
    assert_ne!(a.windows[0].shards[0].sha256, c.windows[0].shards[0].sha256);
    // Shuffled: the rows are not in episode order.
    let w = read_windows(&tmp.path().join("a").join(&a.windows[0].shards[0].path)).unwrap();
    let in_order = w.t.windows(2).filter(|p| p[1] == p[0] + 1).count();
    assert!(
        in_order < w.len() / 4,
        "windows look unshuffled ({in_order} of {} in order)",
        w.len()
    );
}

#[test]
fn manifest_records_stats_returns_and_checksums() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    let out = tmp.path().join("ds");
    let m = preprocess(&[&ph, &mh, &mg], &out, &["--context", "1"]);

    // Stats over the training split, checked against the steps table.
    let mut obs0 = Vec::new();
    let mut returns = Vec::new();
    for shard in &m.steps.shards {
        let r = read_steps(&out.join(&shard.path)).unwrap();
        for i in 0..r.t.len() {
            if r.filter_keys[i].iter().any(|k| k == "valid") {
                continue;
            }
            obs0.push(f64::from(r.obs[i * m.obs_dim]));
            if r.t[i] == 0 {
                returns.push(r.rtg[i]);
            }
        }
    }
    let mean = obs0.iter().sum::<f64>() / obs0.len() as f64;
    assert!((m.stats.obs.mean[0] - mean).abs() < 1e-9);
    assert_eq!(m.stats.obs.count as usize, obs0.len());
    assert_eq!(m.returns.overall.episodes, returns.len());
    assert_eq!(m.split.train_episodes, returns.len());
    returns.sort_by(f32::total_cmp);
    assert_eq!(m.returns.overall.percentiles.len(), 101);
    assert_eq!(m.returns.overall.percentiles[0], returns[0]);
    assert_eq!(m.returns.overall.percentiles[100], *returns.last().unwrap());
    assert!(m.return_percentile(95).unwrap() >= m.return_percentile(50).unwrap());
    assert!(m.returns.per_source.contains_key("mg"));

    for shard in m
        .steps
        .shards
        .iter()
        .chain(m.windows.iter().flat_map(|w| &w.shards))
    {
        let path = out.join(&shard.path);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), shard.bytes);
        assert_eq!(dtpipe_dataset::sha256_file(&path).unwrap(), shard.sha256);
    }
    assert_eq!(
        m.inputs[0].sha256,
        dtpipe_dataset::sha256_file(&ph).unwrap()
    );
    let env_args = &m.inputs[0].env_args;
    assert_eq!(env_args["env_name"], "SyntheticLift");
}

/// An episode: (source, demo name).
type EpisodeId = (String, String);

/// Every episode, and those in the `valid` mask, from the steps table.
fn episodes_and_masked(dir: &Path, m: &Manifest) -> (Vec<EpisodeId>, Vec<EpisodeId>) {
    let (mut all, mut masked) = (Vec::new(), Vec::new());
    for shard in &m.steps.shards {
        let source = shard.path.split('/').nth(1).unwrap();
        let source = source.trim_start_matches("source=").to_owned();
        let r = read_steps(&dir.join(&shard.path)).unwrap();
        for i in (0..r.t.len()).filter(|&i| r.t[i] == 0) {
            let id = (source.clone(), r.episode[i].clone());
            if r.filter_keys[i].iter().any(|k| k == "valid") {
                masked.push(id.clone());
            }
            all.push(id);
        }
    }
    all.sort();
    masked.sort();
    (all, masked)
}

#[test]
fn the_split_is_decided_once_and_listed_in_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    let held_out = |m: &Manifest| -> Vec<EpisodeId> {
        m.split
            .held_out
            .iter()
            .map(|e| (e.source.clone(), e.episode.clone()))
            .collect()
    };
    // robomimic's `valid` mask, when the demos carry it.
    let out = tmp.path().join("mask");
    let m = preprocess(&[&ph, &mh, &mg], &out, &["--context", "1"]);
    let (all, masked) = episodes_and_masked(&out, &m);
    assert_eq!(m.split.rule, dtpipe_dataset::SplitRule::Mask);
    assert!(!masked.is_empty());
    assert_eq!(held_out(&m), masked);
    assert_eq!(m.split.train_episodes + m.split.valid_episodes, all.len());

    // Without it (only the `train` demos are read): a seeded share of each source, recorded.
    let fraction = |name: &str, seed: &str| {
        let out = tmp.path().join(name);
        let extra = [
            "--context",
            "1",
            "--filter-key",
            "train",
            "--valid-fraction",
            "0.25",
            "--seed",
            seed,
        ];
        let m = preprocess(&[&ph, &mh, &mg], &out, &extra);
        (out, m)
    };
    let (out, m) = fraction("fraction", "0");
    let (all, masked) = episodes_and_masked(&out, &m);
    assert!(masked.is_empty());
    assert_eq!(m.split.rule, dtpipe_dataset::SplitRule::Fraction);
    assert_eq!(m.split.valid_fraction, Some(0.25));
    for source in ["ph", "mh", "mg"] {
        let n = all.iter().filter(|e| e.0 == source).count();
        let held = held_out(&m).iter().filter(|e| e.0 == source).count();
        assert_eq!(held, (n as f64 * 0.25).round() as usize, "{source}");
    }
    // Statistics and returns are over the training episodes only.
    assert_eq!(
        m.returns.overall.episodes,
        all.len() - m.split.valid_episodes
    );
    // The same seed draws the same episodes; another seed others.
    assert_eq!(held_out(&fraction("again", "0").1), held_out(&m));
    assert_ne!(held_out(&fraction("other", "1").1), held_out(&m));

    let e = common::dtpipe_err(&[
        "preprocess",
        "--input",
        s(&ph),
        "--output",
        common::s(&tmp.path().join("bad")),
        "--valid-fraction",
        "1.5",
    ]);
    assert!(e.contains("--valid-fraction 1.5 is not in [0, 1)"), "{e}");
}

#[test]
fn filter_keys_and_reward_options() {
    let tmp = tempfile::tempdir().unwrap();
    let [_, mh, mg] = lift_all(tmp.path());
    let better = preprocess(
        &[&mh],
        &tmp.path().join("better"),
        &["--filter-key", "better", "--context", "1"],
    );
    let listed = RobomimicFile::open(&mh).unwrap().masks()["better"].len();
    assert_eq!(better.counts.episodes, listed);
    assert_eq!(better.inputs[0].filter_key.as_deref(), Some("better"));

    // The authors' done-based success signal gives failed MG rollouts a bonus of 500 - 150.
    let dones = preprocess(
        &[&mg],
        &tmp.path().join("dones"),
        &["--success-signal", "dones", "--context", "1"],
    );
    let rewards = preprocess(&[&mg], &tmp.path().join("rewards"), &["--context", "1"]);
    assert!(
        rewards.counts.successful_episodes < rewards.counts.episodes,
        "mg has failures"
    );
    assert_eq!(rewards.return_percentile(0), Some(0.0));
    assert_eq!(dones.return_percentile(0), Some(350.0));
    assert_eq!(dones.counts.successful_episodes, dones.counts.episodes);

    let sparse = preprocess(
        &[&mg],
        &tmp.path().join("sparse"),
        &["--reward", "sparse", "--context", "1"],
    );
    assert_eq!(sparse.return_percentile(100), Some(1.0));
    let add = preprocess(
        &[&mg],
        &tmp.path().join("add"),
        &["--bonus-mode", "add", "--context", "1"],
    );
    assert!(add.return_percentile(100).unwrap() > rewards.return_percentile(100).unwrap());
}

#[test]
fn tags_from_parent_directories_for_robomimic_download_names() {
    let tmp = tempfile::tempdir().unwrap();
    for tier in ["ph", "mg"] {
        std::fs::create_dir_all(tmp.path().join("lift").join(tier)).unwrap();
    }
    let ph = common::synth(
        &tmp.path().join("lift/ph"),
        "low_dim_v15.hdf5",
        dtpipe_robomimic::synthetic::Tier::Ph,
        3,
        1,
    );
    let mg = common::synth(
        &tmp.path().join("lift/mg"),
        "low_dim_v15.hdf5",
        dtpipe_robomimic::synthetic::Tier::Mg,
        3,
        1,
    );
    let m = preprocess(&[&ph, &mg], &tmp.path().join("ds"), &["--context", "1"]);
    assert_eq!(
        m.inputs.iter().map(|i| i.tag.as_str()).collect::<Vec<_>>(),
        ["ph", "mg"]
    );
    assert!(
        m.steps
            .shards
            .iter()
            .any(|sh| sh.path.starts_with("steps/source=mg/"))
    );
}

#[test]
fn overwrite_replaces_a_finished_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, ..] = lift_all(tmp.path());
    let out = tmp.path().join("ds");
    preprocess(&[&ph], &out, &["--context", "1"]);
    let m = preprocess(&[&ph], &out, &["--context", "3", "--overwrite"]);
    assert_eq!(m.windows.iter().map(|w| w.k).collect::<Vec<_>>(), [3]);
    assert!(!out.join("windows/k=1").exists());
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            name.starts_with('.').then_some(name)
        })
        .collect();
    assert!(
        leftovers.is_empty(),
        "temporary directories left: {leftovers:?}"
    );

    // A killed run's temporary output (its pid is no process: above Linux's pid_max) is removed
    // by the next run and reported; one of a running process (this test's) is left alone.
    let stale = tmp.path().join(".ds.partial-4194305");
    let live = tmp
        .path()
        .join(format!(".ds.partial-{}", std::process::id()));
    for dir in [&stale, &live] {
        std::fs::create_dir(dir).unwrap();
        std::fs::write(dir.join("part-00000.parquet"), b"half").unwrap();
    }
    let mut args = vec!["preprocess", "--input", s(&ph), "--output", s(&out)];
    args.extend(["--context", "1", "--overwrite"]);
    let run = common::dtpipe(&args);
    assert!(run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("removed 1 stale temporary output")
            && stderr.contains(".ds.partial-4194305"),
        "{stderr}"
    );
    assert!(!stale.exists() && live.exists());
}

#[test]
fn inspect_describes_files_and_datasets() {
    let tmp = tempfile::tempdir().unwrap();
    let [_, mh, _] = lift_all(tmp.path());
    let text = dtpipe_ok(&["inspect", s(&mh)]);
    assert!(text.contains("demos      12"), "{text}");
    assert!(text.contains("better_operator_1"), "{text}");
    // Each mask's line gives its demos' mean and longest length, from the file itself.
    let file = RobomimicFile::open(&mh).unwrap();
    let worse = &file.masks()["worse"];
    let lens: Vec<usize> = worse.iter().map(|d| file.demo_len(d).unwrap()).collect();
    let line = format!(
        "{:<28} {} demos, length mean {:.1} / max {}",
        "worse",
        worse.len(),
        lens.iter().sum::<usize>() as f64 / lens.len() as f64,
        lens.iter().max().unwrap()
    );
    assert!(text.contains(&line), "{line}\n{text}");
    assert!(text.contains("successes  12 of 12"), "{text}");
    let out = tmp.path().join("ds");
    preprocess(&[&mh], &out, &["--context", "1,3"]);
    let text = dtpipe_ok(&["inspect", s(&out)]);
    assert!(text.contains("k=3"), "{text}");
    assert!(text.contains("source mh"), "{text}");
    assert!(text.contains("previous action rule `episode`"), "{text}");

    // --verify reads every shard; two flipped bytes (same size) are named.
    let text = dtpipe_ok(&["inspect", "--verify", s(&out)]);
    assert!(
        text.contains("sizes and sha256 as the manifest says"),
        "{text}"
    );
    let m = Manifest::load(&out).unwrap();
    let shard = out.join(&m.windows(3).unwrap().shards[0].path);
    let mut bytes = std::fs::read(&shard).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    bytes[mid + 1] ^= 1;
    std::fs::write(&shard, bytes).unwrap();
    let e = common::dtpipe_err(&["inspect", "--verify", s(&out)]);
    assert!(
        e.contains(&shard.display().to_string()) && e.contains("rerun"),
        "{e}"
    );
    let e = common::dtpipe_err(&["inspect", "--verify", s(&mh)]);
    assert!(e.contains("--verify checks a dataset directory"), "{e}");
}
