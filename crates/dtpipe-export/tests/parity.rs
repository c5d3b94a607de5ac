//! The exported graph, run by tract (`dtpipe-runtime`), against the trainer's tch model on tiny
//! trained runs: every head, padded and shorter windows, both GELU forms (opset 17 and 20), an
//! episode context stepped along the dataset's demos against its own windows, the metadata, and
//! the export's refusals.

// The trainer tests' toy world, shared rather than copied.
#[path = "../../dtpipe-train/tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use std::collections::HashMap;

use dtpipe_core::RunConfig;
use dtpipe_dataset::{Manifest, read};
use dtpipe_export::{ExportOptions, export_run, verify};
use dtpipe_runtime::{ActionSelection, ContextSpec, EpisodeContext, HeadKind, Policy};
use dtpipe_train::config::{HeadKind as TrainHead, Method, Preset, TrainConfig};
use dtpipe_train::{DecisionTransformer, ModelOverrides, TrainOptions, load_run_model, train};
use tch::{Device, Kind, Tensor};

const TOLERANCE: f64 = 1e-4;

fn train_run(
    data: &Path,
    out: PathBuf,
    method: Method,
    context: usize,
    head: Option<TrainHead>,
) -> PathBuf {
    let opts = TrainOptions {
        data: data.to_path_buf(),
        out: out.clone(),
        method,
        preset: Preset::Tiny,
        context,
        model: ModelOverrides {
            head,
            ..ModelOverrides::default()
        },
        train: TrainConfig {
            steps: 30,
            batch: 32,
            lr: 3e-3,
            warmup_steps: 5,
            log_every: 10,
            eval_every: 15,
            checkpoint_every: 15,
            shuffle_buffer: 128,
            ..TrainConfig::default()
        },
        epochs: None,
        device: Device::Cpu,
        threads: 1,
        resume: false,
        overwrite: false,
        progress: false,
        verify_data: true,
        stop: None,
        pause_at: None,
    };
    train(&opts).expect("toy training");
    out
}

/// One dataset and the runs trained on it, shared by the tests.
struct Runs {
    _tmp: tempfile::TempDir,
    data: PathBuf,
    dt_gmm: PathBuf,
    bc_gaussian: PathBuf,
    dt_deterministic: PathBuf,
}

fn runs() -> &'static Runs {
    static RUNS: OnceLock<Runs> = OnceLock::new();
    RUNS.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let data = common::dataset(tmp.path(), 10, 20, &[1, 3, 4], true);
        let dt_gmm = train_run(&data, tmp.path().join("dt"), Method::Dt, 4, None);
        let bc_gaussian = train_run(&data, tmp.path().join("bc"), Method::Bc, 1, None);
        let dt_deterministic = train_run(
            &data,
            tmp.path().join("det"),
            Method::Dt,
            3,
            Some(TrainHead::Deterministic),
        );
        Runs {
            _tmp: tmp,
            data,
            dt_gmm,
            bc_gaussian,
            dt_deterministic,
        }
    })
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().flatten(0, -1)).unwrap()
}

/// Worst |tract − tch| / max(1, |tch|) over every output value for windows of `lens` tokens
/// right-padded to `seq`, drawn around the run's normalization statistics.
fn worst_difference(
    config: &RunConfig,
    model: &DecisionTransformer,
    policy: &Policy,
    seq: usize,
    lens: &[usize],
) -> f64 {
    let m = &config.model;
    let windows =
        verify::random_windows(&config.normalization, m.obs_dim, m.action_dim, seq, lens).unwrap();
    verify::compare(model, policy, &windows)
        .unwrap()
        .worst
        .relative
}

fn exported(run: &Path, opset: i64) -> Policy {
    let export = export_run(run, "last", &ExportOptions { opset }).unwrap();
    Policy::from_bytes(&export.to_bytes()).unwrap()
}

fn check_parity(run: &Path, opset: i64) {
    let (config, _vs, model) = load_run_model(run, "last", Device::Cpu).unwrap();
    let policy = exported(run, opset);
    let k = config.model.context;
    let mut cases: Vec<(usize, Vec<usize>)> = vec![(k, vec![k, 1, k.div_ceil(2), k])];
    if k > 1 {
        cases.push((k - 1, vec![k - 1, 1]));
        cases.push((1, vec![1, 1, 1]));
    }
    dtpipe_train::random::with_seed(3, || {
        for (seq, lens) in cases {
            let worst = worst_difference(&config, &model, &policy, seq, &lens);
            assert!(
                worst <= TOLERANCE,
                "{}: opset {opset}, seq {seq}, lens {lens:?}: worst relative difference \
                 {worst:.2e}",
                run.display()
            );
        }
    });
}

#[test]
fn gmm_head_matches_tch_with_padding_and_shorter_windows() {
    check_parity(&runs().dt_gmm, 17);
}

#[test]
fn the_gelu_op_of_opset_20_matches_too() {
    check_parity(&runs().dt_gmm, 20);
}

#[test]
fn gaussian_and_deterministic_heads_match_tch() {
    check_parity(&runs().bc_gaussian, 17);
    check_parity(&runs().dt_deterministic, 17);
}

/// Every episode of the fixture's dataset, driven through a runtime context along its recorded
/// steps (its observations, the demo's actions recorded after each step, its shaped rewards):
/// the runtime's mode action at each step equals tch's on the `windows/k=K` row of the dataset
/// that covers the same steps. The windows come from preprocess, not from the runtime.
#[test]
fn a_runtime_context_acts_like_tch_on_the_datasets_windows() {
    let r = runs();
    let run = &r.dt_gmm;
    let (config, _vs, model) = load_run_model(run, "last", Device::Cpu).unwrap();
    let policy = exported(run, 17);
    let (s, a, k) = (
        config.model.obs_dim,
        config.model.action_dim,
        config.model.context,
    );
    let d = config.model.token_dim;
    assert_eq!(policy.meta().prev_action, config.data.prev_action);
    let manifest = Manifest::load(&r.data).unwrap();
    let mut windows = read::WindowRows::default();
    for shard in &manifest.windows(k).unwrap().shards {
        let rows = read::read_windows(&r.data.join(&shard.path)).unwrap();
        windows.episode.extend(rows.episode);
        windows.t.extend(rows.t);
        windows.tokens.extend(rows.tokens);
    }
    let row_of: HashMap<(String, i32), usize> = (0..windows.t.len())
        .map(|i| ((windows.episode[i].clone(), windows.t[i]), i))
        .collect();
    let mut compared = 0;
    for shard in &manifest.steps.shards {
        let steps = read::read_steps(&r.data.join(&shard.path)).unwrap();
        let mut ctx: Option<EpisodeContext> = None;
        for i in 0..steps.t.len() {
            let t = steps.t[i] as usize;
            if t == 0 {
                let spec = ContextSpec::of(policy.meta());
                let target = steps.rtg[i];
                ctx = Some(EpisodeContext::from_spec(
                    spec,
                    target,
                    ActionSelection::Mode,
                    0,
                ));
            }
            let ctx = ctx.as_mut().unwrap();
            ctx.push(&steps.obs[i * s..(i + 1) * s]);
            let action = policy
                .next_actions(std::slice::from_mut(ctx))
                .unwrap()
                .remove(0);

            let len = ctx.len();
            let row = row_of[&(steps.episode[i].clone(), (t + 1 - len) as i32)];
            let window = &windows.tokens[row * k * d..(row * k + len) * d];
            let x = Tensor::from_slice(window).view([1, len as i64, d as i64]);
            let pad = Tensor::zeros([1, len as i64], (Kind::Bool, Device::Cpu));
            let mode = tch::no_grad(|| model.forward(&x, &pad, false).mode());
            let want = to_vec(&mode.select(1, len as i64 - 1));
            for (w, h) in want.iter().zip(&action) {
                assert!(
                    (w - h).abs() <= 1e-4,
                    "{} step {t}: runtime {action:?}, tch {want:?}",
                    steps.episode[i]
                );
            }
            ctx.record_action(&steps.action[i * a..(i + 1) * a]);
            ctx.observe_reward(steps.reward[i]).unwrap();
            compared += 1;
        }
    }
    assert_eq!(compared, manifest.counts.steps);
}

#[test]
fn metadata_describes_the_run() {
    let run = &runs().dt_gmm;
    let config = dtpipe_train::RunConfig::load(run).unwrap();
    let policy = exported(run, 17);
    let meta = policy.meta();
    assert_eq!(meta.format_version, 3);
    assert_eq!(meta.prev_action, config.data.prev_action);
    assert_eq!(meta.head, HeadKind::Gmm);
    assert_eq!(meta.modes, config.model.modes);
    assert_eq!(meta.context, 4);
    assert_eq!(meta.obs_dim, common::OBS_DIM);
    assert_eq!(meta.action_dim, common::ACTION_DIM);
    assert_eq!(meta.method, Method::Dt);
    assert_eq!(meta.target_returns, config.target_returns);
    assert_eq!(meta.manifest_sha256, config.data.manifest_sha256);
    assert_eq!(meta.obs_keys.len(), 1);
    assert_eq!(meta.obs_keys[0].name, "object");
    assert_eq!(meta.env_args["ph"]["env_name"], "Toy");
    assert_eq!(meta.reward, config.data.reward);
    assert_eq!(meta.schedule.steps, 30);
    assert_eq!(meta.schedule.checkpoint_step, Some(30));
    assert_eq!(meta.opset, 17);
}

#[test]
fn the_export_refuses_what_it_cannot_write() {
    let r = runs();
    let err = |run: &Path, ckpt: &str, opset: i64| {
        format!(
            "{:#}",
            export_run(run, ckpt, &ExportOptions { opset }).unwrap_err()
        )
    };
    let e = err(&r.dt_gmm, "last", 16);
    assert!(e.contains("opset 16 is not supported"), "{e}");
    // A checkpoint of another run (K = 3, a deterministic head) does not fit K = 4 and a GMM.
    let other = r.dt_deterministic.join("checkpoints/last.safetensors");
    let e = err(&r.dt_gmm, &other.to_string_lossy(), 17);
    assert!(e.contains("config and checkpoint disagree"), "{e}");
    let e = err(&r.dt_gmm, "/nonexistent/x.safetensors", 17);
    assert!(e.contains("cannot read checkpoint"), "{e}");
    let e = err(Path::new("/nonexistent-run"), "last", 17);
    assert!(e.contains("config.json"), "{e}");
}
