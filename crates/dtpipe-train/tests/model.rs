//! The network against its definition: shapes, causality, padding, the GMM likelihood.

use dtpipe_train::config::{HeadKind, ModelConfig, Normalization, Preset};
use dtpipe_train::model::{DecisionTransformer, HeadOutput};
use tch::{Device, Kind, Tensor, nn};

const S: usize = 4;
const A: usize = 3;
const K: usize = 6;

fn model(head: HeadKind) -> (nn::VarStore, DecisionTransformer) {
    tch::set_num_threads(1);
    tch::manual_seed(7);
    let config = ModelConfig::new(Preset::Tiny, S, A, K, head);
    let vs = nn::VarStore::new(Device::Cpu);
    let norm = Normalization::identity(&config);
    let m = DecisionTransformer::new(&vs.root(), &config, &norm).unwrap();
    (vs, m)
}

fn tokens(b: i64, l: i64) -> Tensor {
    Tensor::randn([b, l, (S + A + 1) as i64], (Kind::Float, Device::Cpu))
}

fn no_padding(b: i64, l: i64) -> Tensor {
    Tensor::zeros([b, l], (Kind::Bool, Device::Cpu))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

fn outputs(out: &HeadOutput) -> Vec<Tensor> {
    out.named()
        .into_iter()
        .map(|(_, t)| t.shallow_clone())
        .collect()
}

#[test]
fn output_shapes_per_head() {
    let (b, l) = (2i64, K as i64);
    for (head, shapes) in [
        (
            HeadKind::Gmm,
            vec![
                vec![b, l, 5, A as i64],
                vec![b, l, 5, A as i64],
                vec![b, l, 5],
            ],
        ),
        (
            HeadKind::Gaussian,
            vec![vec![b, l, A as i64], vec![b, l, A as i64]],
        ),
        (HeadKind::Deterministic, vec![vec![b, l, A as i64]]),
    ] {
        let (_vs, m) = model(head);
        let out = m.forward(&tokens(b, l), &no_padding(b, l), false);
        let got: Vec<Vec<i64>> = outputs(&out).iter().map(|t| t.size()).collect();
        assert_eq!(got, shapes, "{head:?}");
        assert_eq!(out.mode().size(), vec![b, l, A as i64]);
        // Shorter sequences than K work too (the runtime's first steps).
        let short = m.forward(&tokens(b, 2), &no_padding(b, 2), false);
        assert_eq!(short.mode().size(), vec![b, 2, A as i64]);
    }
}

#[test]
fn log_stds_stay_in_bounds() {
    let (_vs, m) = model(HeadKind::Gmm);
    let out = m.forward(
        &(tokens(4, K as i64) * 1000.0),
        &no_padding(4, K as i64),
        false,
    );
    let HeadOutput::Gmm { log_stds, .. } = out else {
        panic!("not a GMM")
    };
    assert!(log_stds.min().double_value(&[]) >= -5.0);
    assert!(log_stds.max().double_value(&[]) <= 2.0);
}

#[test]
fn a_later_token_never_changes_an_earlier_output() {
    let (_vs, m) = model(HeadKind::Gmm);
    let x = tokens(3, K as i64);
    let pad = no_padding(3, K as i64);
    let base = outputs(&m.forward(&x, &pad, false));
    for j in 1..K as i64 {
        let y = x.copy();
        let _ = y.narrow(1, j, 1).fill_(123.0);
        let changed = outputs(&m.forward(&y, &pad, false));
        for (a, b) in base.iter().zip(&changed) {
            assert_eq!(
                max_abs_diff(&a.narrow(1, 0, j), &b.narrow(1, 0, j)),
                0.0,
                "perturbing token {j} moved an earlier position"
            );
            assert!(
                max_abs_diff(&a.narrow(1, j, 1), &b.narrow(1, j, 1)) > 0.0,
                "token {j} does not reach its own output"
            );
        }
    }
}

#[test]
fn padded_positions_never_influence_valid_ones() {
    let (_vs, m) = model(HeadKind::Gmm);
    let valid_len = 3i64;
    let x = tokens(2, K as i64);
    let pad = Tensor::from_slice(
        &(0..2 * K)
            .map(|i| (i % K) as i64 >= valid_len)
            .collect::<Vec<bool>>(),
    )
    .view([2, K as i64]);
    let base = outputs(&m.forward(&x, &pad, false));
    // Different padding content: same valid outputs.
    let y = x.copy();
    let _ = y.narrow(1, valid_len, K as i64 - valid_len).fill_(-77.0);
    let other = outputs(&m.forward(&y, &pad, false));
    // And the same as running only the valid prefix.
    let prefix = outputs(&m.forward(&x.narrow(1, 0, valid_len), &no_padding(2, valid_len), false));
    for ((a, b), c) in base.iter().zip(&other).zip(&prefix) {
        assert_eq!(
            max_abs_diff(&a.narrow(1, 0, valid_len), &b.narrow(1, 0, valid_len)),
            0.0
        );
        assert!(max_abs_diff(&a.narrow(1, 0, valid_len), c) < 1e-5);
    }
}

/// log p(a) of the tanh-squashed GMM, written out in f64 loops.
fn direct_gmm_log_prob(means: &[f64], log_stds: &[f64], logits: &[f64], action: &[f64]) -> f64 {
    let (m, a) = (logits.len(), action.len());
    let max_logit = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let log_z = max_logit
        + logits
            .iter()
            .map(|l| (l - max_logit).exp())
            .sum::<f64>()
            .ln();
    let clamped: Vec<f64> = action.iter().map(|x| x.clamp(-0.999, 0.999)).collect();
    let u: Vec<f64> = clamped.iter().map(|x| x.atanh()).collect();
    let mut terms = Vec::with_capacity(m);
    for k in 0..m {
        let mut log_n = 0.0;
        for i in 0..a {
            let (mu, ls) = (means[k * a + i], log_stds[k * a + i]);
            let z = (u[i] - mu) / ls.exp();
            log_n += -0.5 * z * z - ls - 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        terms.push(logits[k] - log_z + log_n);
    }
    // log Σ exp(terms), shifted by the largest so that far-off modes do not underflow.
    let top = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let log_mixture = top + terms.iter().map(|t| (t - top).exp()).sum::<f64>().ln();
    let log_det: f64 = clamped.iter().map(|x| (1.0 - x * x).ln()).sum();
    log_mixture - log_det
}

fn to_f64(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

#[test]
fn gmm_log_prob_matches_a_direct_computation() {
    let (_vs, m) = model(HeadKind::Gmm);
    let out = m.forward(&tokens(2, 4), &no_padding(2, 4), false);
    // Include actions at and beyond the clamp.
    let actions = Tensor::rand([2, 4, A as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let _ = actions.get(0).get(0).fill_(1.0);
    let _ = actions.get(1).get(3).fill_(-1.0);
    let logp = to_f64(&out.log_prob(&actions));
    let HeadOutput::Gmm {
        means,
        log_stds,
        logits,
    } = &out
    else {
        panic!("not a GMM")
    };
    let (means, log_stds, logits, acts) = (
        to_f64(means),
        to_f64(log_stds),
        to_f64(logits),
        to_f64(&actions),
    );
    let modes = 5;
    for p in 0..8 {
        let direct = direct_gmm_log_prob(
            &means[p * modes * A..(p + 1) * modes * A],
            &log_stds[p * modes * A..(p + 1) * modes * A],
            &logits[p * modes..(p + 1) * modes],
            &acts[p * A..(p + 1) * A],
        );
        assert!(
            (logp[p] - direct).abs() < 1e-3 * direct.abs().max(1.0),
            "position {p}: tch {} vs direct {direct}",
            logp[p]
        );
    }
}

#[test]
fn loss_ignores_padded_positions() {
    let (_vs, m) = model(HeadKind::Gaussian);
    let x = tokens(1, K as i64);
    let pad = Tensor::from_slice(&[false, false, true, true, true, true]).view([1, K as i64]);
    let out = m.forward(&x, &pad, false);
    let actions = Tensor::rand([1, K as i64, A as i64], (Kind::Float, Device::Cpu)) * 0.5;
    let loss = out.loss(&actions, &pad).double_value(&[]);
    let per = to_f64(&out.per_position_loss(&actions));
    // f32 sums: the tolerance scales with the loss (a Gaussian NLL of random actions can be ~10²).
    let expected = (per[0] + per[1]) / 2.0;
    assert!(
        (loss - expected).abs() < 1e-5 * expected.abs().max(1.0),
        "loss {loss} vs mean of the two valid positions {expected}"
    );
    let wild = actions.copy();
    let _ = wild.narrow(1, 2, 4).fill_(0.99);
    assert_eq!(out.loss(&wild, &pad).double_value(&[]), loss);
}

#[test]
fn normalization_is_part_of_the_model() {
    tch::manual_seed(3);
    let config = ModelConfig::new(Preset::Tiny, S, A, K, HeadKind::Deterministic);
    let d = config.token_dim;
    let mean: Vec<f32> = (0..d).map(|i| i as f32).collect();
    let std: Vec<f32> = (0..d).map(|i| 1.0 + i as f32).collect();
    let norm = Normalization {
        mean: mean.clone(),
        std: std.clone(),
        std_floor: 0.0,
        input_mask: vec![1.0; d],
    };
    let vs_a = nn::VarStore::new(Device::Cpu);
    let a = DecisionTransformer::new(&vs_a.root(), &config, &norm).unwrap();
    let mut vs_b = nn::VarStore::new(Device::Cpu);
    let b =
        DecisionTransformer::new(&vs_b.root(), &config, &Normalization::identity(&config)).unwrap();
    // Same weights, different normalization buffers.
    let saved: Vec<(String, Tensor)> = vs_a
        .variables()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("normalizer"))
        .collect();
    tch::no_grad(|| {
        let vars = vs_b.variables();
        for (n, t) in &saved {
            vars[n].shallow_clone().copy_(t);
        }
    });
    vs_b.freeze();
    let raw = tokens(2, K as i64);
    let normalized = (&raw - Tensor::from_slice(&mean)) / Tensor::from_slice(&std);
    let pad = no_padding(2, K as i64);
    let out_a = a.forward(&raw, &pad, false).mode();
    let out_b = b.forward(&normalized, &pad, false).mode();
    assert!(max_abs_diff(&out_a, &out_b) < 1e-5);
}
