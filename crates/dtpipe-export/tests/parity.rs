//! The exported graph, run by tract (`dtpipe-runtime`), against the trainer's tch model on tiny
//! trained runs: every head, padded and shorter windows, both GELU forms (opset 17 and 20), an
//! episode stepped by the runtime against the same windows built by hand, the metadata, and
//! the export's refusals.

// The trainer tests' toy world, shared rather than copied.
#[path = "../../dtpipe-train/tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use dtpipe_export::{ExportOptions, export_run};
use dtpipe_runtime::{
    ActionSelection, EpisodeOptions, ForwardInput, HeadKind, Policy, TargetReturn,
};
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
        stop: None,
    };
    train(&opts).expect("toy training");
    out
}

/// One dataset and the runs trained on it, shared by the tests.
struct Runs {
    _tmp: tempfile::TempDir,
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
/// right-padded to `seq`.
fn worst_difference(
    model: &DecisionTransformer,
    policy: &Policy,
    seq: usize,
    lens: &[usize],
) -> f64 {
    let meta = policy.meta();
    let (s, a) = (meta.obs_dim as i64, meta.action_dim as i64);
    let (b, l) = (lens.len() as i64, seq as i64);
    let obs = Tensor::randn([b, l, s], (Kind::Float, Device::Cpu));
    let prev = Tensor::rand([b, l, a], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let rtg = Tensor::rand([b, l, 1], (Kind::Float, Device::Cpu)) * 500.0;
    let pad: Vec<bool> = lens
        .iter()
        .flat_map(|&n| (0..seq).map(move |t| t >= n))
        .collect();
    let pad_t = Tensor::from_slice(&pad).view([b, l]);
    let tokens = Tensor::cat(&[&obs, &prev, &rtg], -1);
    let reference = tch::no_grad(|| model.forward(&tokens, &pad_t, false));
    let got = policy
        .forward(&ForwardInput {
            batch: lens.len(),
            seq,
            obs: to_vec(&obs),
            prev_action: to_vec(&prev),
            rtg: to_vec(&rtg),
            pad_mask: pad,
        })
        .unwrap();
    let mut worst = 0.0f64;
    for (name, t) in reference.named() {
        let want = to_vec(t);
        let out = got.get(name).unwrap();
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        assert_eq!(out.shape, shape, "output `{name}`");
        for (w, h) in want.iter().zip(&out.data) {
            let rel = f64::from((w - h).abs()) / f64::from(w.abs()).max(1.0);
            assert!(!rel.is_nan(), "output `{name}`: NaN");
            worst = worst.max(rel);
        }
    }
    worst
}

fn exported(run: &Path, opset: i64) -> Policy {
    let export = export_run(run, "last", &ExportOptions { opset }).unwrap();
    Policy::from_bytes(&export.to_bytes()).unwrap()
}

fn check_parity(run: &Path, opset: i64) {
    let (config, _vs, model) = load_run_model(run, "last", Device::Cpu).unwrap();
    let policy = exported(run, opset);
    let k = config.model.context;
    tch::manual_seed(3);
    let mut cases: Vec<(usize, Vec<usize>)> = vec![(k, vec![k, 1, k.div_ceil(2), k])];
    if k > 1 {
        cases.push((k - 1, vec![k - 1, 1]));
        cases.push((1, vec![1, 1, 1]));
    }
    for (seq, lens) in cases {
        let worst = worst_difference(&model, &policy, seq, &lens);
        assert!(
            worst <= TOLERANCE,
            "{}: opset {opset}, seq {seq}, lens {lens:?}: worst relative difference {worst:.2e}",
            run.display()
        );
    }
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

#[test]
fn a_runtime_episode_acts_like_tch_on_the_same_windows() {
    let run = &runs().dt_gmm;
    let (config, _vs, model) = load_run_model(run, "last", Device::Cpu).unwrap();
    let policy = exported(run, 17);
    let (s, a, k) = (
        config.model.obs_dim,
        config.model.action_dim,
        config.model.context,
    );
    let mut episode = policy
        .episode(EpisodeOptions {
            target: TargetReturn::default(),
            selection: ActionSelection::Mode,
            seed: 0,
        })
        .unwrap();
    let target = config.target_returns[95];
    assert_eq!(episode.rtg(), target);
    // The history as the training windows lay it out: obs_t, a_{t−1} (zero at t = 0), R̂_t.
    let mut tokens: Vec<Vec<f32>> = Vec::new();
    let mut prev = vec![0.0f32; a];
    let mut rtg = target;
    for t in 0..(2 * k + 1) {
        let x = t as f32 * 0.25;
        let obs = vec![x.sin(), x.cos(), t as f32 / 20.0];
        assert_eq!(obs.len(), s);
        let action = policy.act(&mut episode, &obs).unwrap();

        let mut token = obs.clone();
        token.extend_from_slice(&prev);
        token.push(rtg);
        tokens.push(token);
        let window = &tokens[tokens.len().saturating_sub(k)..];
        let l = window.len() as i64;
        let flat: Vec<f32> = window.concat();
        let x = Tensor::from_slice(&flat).view([1, l, (s + a + 1) as i64]);
        let pad = Tensor::zeros([1, l], (Kind::Bool, Device::Cpu));
        let mode = tch::no_grad(|| model.forward(&x, &pad, false).mode());
        let want = to_vec(&mode.select(1, l - 1));
        for (w, h) in want.iter().zip(&action) {
            assert!(
                (w - h).abs() <= 1e-4,
                "step {t}: runtime {action:?}, tch {want:?}"
            );
        }
        assert_eq!(episode.len(), (t + 1).min(k));

        let reward = if t % 3 == 2 { 1.0 } else { 0.0 };
        episode.observe_reward(reward).unwrap();
        rtg -= reward;
        prev = action;
    }
}

#[test]
fn metadata_describes_the_run() {
    let run = &runs().dt_gmm;
    let config = dtpipe_train::RunConfig::load(run).unwrap();
    let policy = exported(run, 17);
    let meta = policy.meta();
    assert_eq!(meta.format_version, 1);
    assert_eq!(meta.head, HeadKind::Gmm);
    assert_eq!(meta.modes, config.model.modes);
    assert_eq!(meta.context, 4);
    assert_eq!(meta.obs_dim, common::OBS_DIM);
    assert_eq!(meta.action_dim, common::ACTION_DIM);
    assert_eq!(meta.method, "dt");
    assert_eq!(meta.target_returns, config.target_returns);
    assert_eq!(meta.manifest_sha256, config.data.manifest_sha256);
    assert_eq!(meta.obs_keys.len(), 1);
    assert_eq!(meta.obs_keys[0].name, "object");
    assert_eq!(meta.env_args["ph"]["env_name"], "Toy");
    assert_eq!(meta.reward["bonus_horizon"], 500);
    assert_eq!(meta.schedule["steps"], 30);
    assert_eq!(meta.schedule["checkpoint_step"], 30);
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
