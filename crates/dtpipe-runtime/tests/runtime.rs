//! The runtime on policies with random weights: the context at episode start and after K steps,
//! RTG bookkeeping and target strategies, seeded sampling, the batch API against single
//! episodes (bit for bit, padded windows and threads included), fixed-shape plans and threads against the symbolic plan, and clear errors for bad
//! files and bad observations.

mod common;

use dtpipe_runtime::{
    ActionSelection, EpisodeContext, EpisodeOptions, ForwardInput, HeadKind, MAX_FIXED_PLANS,
    Policy, PolicyOptions, PrevActionRule, TargetReturn,
};
use prost::Message;

fn obs(t: usize) -> Vec<f32> {
    let x = t as f32 * 0.3;
    vec![x.sin(), x.cos(), 0.5 * x.sin() * x.cos(), t as f32 / 10.0]
}

/// The context's tokens, oldest first, as its model input lays them out: (obs, previous action,
/// RTG) each.
fn tokens(ep: &EpisodeContext) -> Vec<(Vec<f32>, Vec<f32>, f32)> {
    let ForwardInput {
        seq,
        obs,
        prev_action,
        rtg,
        pad_mask,
        ..
    } = ep.model_input();
    assert_eq!(seq, ep.len());
    assert!(pad_mask.iter().all(|p| !p));
    let (s, a) = (obs.len() / seq.max(1), prev_action.len() / seq.max(1));
    (0..seq)
        .map(|j| {
            (
                obs[j * s..(j + 1) * s].to_vec(),
                prev_action[j * a..(j + 1) * a].to_vec(),
                rtg[j],
            )
        })
        .collect()
}

fn policy(head: &str, k: usize) -> Policy {
    Policy::from_bytes(&common::bytes(head, k)).expect("policy loads")
}

/// A sampling episode `steps` steps in (observations `obs(t + seed)`, reward 2 each step).
fn prepared(p: &Policy, seed: u64, steps: usize) -> EpisodeContext {
    let mut ep = p.episode(sample(seed)).unwrap();
    for t in 0..steps {
        p.act(&mut ep, &obs(t + seed as usize)).unwrap();
        ep.observe_reward(2.0).unwrap();
    }
    ep
}

fn sample(seed: u64) -> EpisodeOptions {
    EpisodeOptions {
        seed,
        ..EpisodeOptions::default()
    }
}

#[test]
fn loads_with_its_metadata_from_a_file() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("policy.onnx");
    std::fs::write(&path, common::bytes("gmm", 5)).unwrap();
    let p = Policy::load(&path).unwrap();
    let m = p.meta();
    assert_eq!(m.head, HeadKind::Gmm);
    assert_eq!((m.obs_dim, m.action_dim, m.context, m.modes), (4, 2, 5, 3));
    assert_eq!(m.target_returns, common::target_returns());
    assert_eq!(m.obs_keys[1].name, "object");
    assert_eq!(m.env_args["ph"]["env_name"], "Toy");
    assert_eq!(m.manifest_sha256.len(), 64);
}

#[test]
fn the_context_starts_with_a_zero_action_and_keeps_the_last_k_tokens() {
    let k = 3;
    for rule in [PrevActionRule::Episode, PrevActionRule::Window] {
        let p = Policy::from_bytes(&common::bytes_with_rule(k, rule)).unwrap();
        assert_eq!(p.meta().prev_action, rule);
        let mut ep = p.episode(sample(0)).unwrap();
        assert!(ep.is_empty());
        let first = p.act(&mut ep, &obs(0)).unwrap();
        assert_eq!(ep.len(), 1);
        let (o, a, r) = tokens(&ep).remove(0);
        assert_eq!(o, obs(0));
        assert_eq!(a, [0.0, 0.0]);
        assert_eq!(r, 950.0); // p95 of 0, 10, …, 1000
        assert_eq!(ep.last_action(), first);

        let mut actions = vec![first];
        for t in 1..7 {
            actions.push(p.act(&mut ep, &obs(t)).unwrap());
            assert_eq!(ep.len(), (t + 1).min(k));
        }
        assert_eq!(ep.steps(), 7);
        // After K steps the window holds steps 4, 5, 6, each with the action taken before it,
        // except the oldest under the `window` rule, whose previous action is zero.
        for (i, (o, a, _)) in tokens(&ep).iter().enumerate() {
            let t = 7 - k + i;
            assert_eq!(*o, obs(t), "{rule} token {i}");
            let expected = if i == 0 && rule == PrevActionRule::Window {
                vec![0.0; 2]
            } else {
                actions[t - 1].clone()
            };
            assert_eq!(*a, expected, "{rule} token {i}");
        }
        for a in actions.iter().flatten() {
            assert!((-1.0..=1.0).contains(a), "action {a} outside [-1, 1]");
        }
    }
}

#[test]
fn rewards_decrement_the_return_to_go() {
    let p = policy("gmm", 4);
    let mut ep = p.episode(sample(0)).unwrap();
    assert_eq!(ep.target_return(), 950.0);
    p.act(&mut ep, &obs(0)).unwrap();
    ep.observe_reward(0.0).unwrap();
    p.act(&mut ep, &obs(1)).unwrap();
    ep.observe_reward(400.0).unwrap();
    assert_eq!(ep.rtg(), 550.0);
    p.act(&mut ep, &obs(2)).unwrap();
    ep.observe_reward(1.5).unwrap();
    let rtgs: Vec<f32> = tokens(&ep).into_iter().map(|(_, _, r)| r).collect();
    assert_eq!(rtgs, vec![950.0, 950.0, 550.0]);
    assert_eq!(ep.rtg(), 548.5);
    assert!(ep.observe_reward(f32::NAN).is_err());

    let target = |t| {
        p.episode(EpisodeOptions {
            target: t,
            ..EpisodeOptions::default()
        })
    };
    assert_eq!(target(TargetReturn::Percentile(50)).unwrap().rtg(), 500.0);
    assert_eq!(target(TargetReturn::Percentile(100)).unwrap().rtg(), 1000.0);
    assert_eq!(target(TargetReturn::Fixed(123.0)).unwrap().rtg(), 123.0);
    let e = target(TargetReturn::Percentile(101)).unwrap_err();
    assert!(e.to_string().contains("percentile 101"), "{e}");
    assert!(target(TargetReturn::Fixed(f32::INFINITY)).is_err());
}

fn rollout(p: &Policy, opts: EpisodeOptions, steps: usize) -> Vec<Vec<f32>> {
    let mut ep = p.episode(opts).unwrap();
    (0..steps)
        .map(|t| {
            let a = p.act(&mut ep, &obs(t)).unwrap();
            ep.observe_reward(1.0).unwrap();
            a
        })
        .collect()
}

#[test]
fn seeded_sampling_is_reproducible_and_the_mode_ignores_the_seed() {
    for head in ["gmm", "gaussian"] {
        let p = policy(head, 3);
        assert_eq!(
            rollout(&p, sample(7), 5),
            rollout(&p, sample(7), 5),
            "{head}"
        );
        assert_ne!(
            rollout(&p, sample(7), 5),
            rollout(&p, sample(8), 5),
            "{head}"
        );
        let mode = |seed| {
            rollout(
                &p,
                EpisodeOptions {
                    selection: ActionSelection::Mode,
                    seed,
                    ..EpisodeOptions::default()
                },
                5,
            )
        };
        assert_eq!(mode(1), mode(2), "{head}");
        assert_ne!(mode(1), rollout(&p, sample(1), 5), "{head}");
    }
    // The deterministic head has nothing to sample.
    let p = policy("deterministic", 3);
    assert_eq!(rollout(&p, sample(1), 4), rollout(&p, sample(2), 4));
}

#[test]
fn a_batch_step_equals_stepping_each_episode_alone() {
    let p = policy("gmm", 4);
    // Episodes at different points (0, 2 and 6 steps in), so the batch pads their windows.
    let prepare = |seed, steps| prepared(&p, seed, steps);
    let mut batch = vec![prepare(0, 0), prepare(1, 2), prepare(2, 6)];
    let mut alone = batch.clone();
    for step in 0..3 {
        let observations: Vec<Vec<f32>> = (0..3).map(|i| obs(10 * i + step)).collect();
        let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
        let together = p.act_batch(&mut batch, &refs).unwrap();
        for (i, ep) in alone.iter_mut().enumerate() {
            let single = p.act(ep, &observations[i]).unwrap();
            for (x, y) in single.iter().zip(&together[i]) {
                assert!(
                    (x - y).abs() < 1e-5,
                    "step {step} episode {i}: {single:?} vs {:?}",
                    together[i]
                );
            }
        }
    }
    let lens: Vec<usize> = batch.iter().map(EpisodeContext::len).collect();
    assert_eq!(lens, vec![3, 4, 4]);
}

#[test]
fn bad_observations_are_refused_and_leave_the_episode_as_it_was() {
    let p = policy("gmm", 2);
    let mut ep = p.episode(sample(0)).unwrap();
    p.act(&mut ep, &obs(0)).unwrap();
    p.act(&mut ep, &obs(1)).unwrap();
    let before = tokens(&ep);

    let e = p.act(&mut ep, &[0.0; 3]).unwrap_err().to_string();
    assert!(
        e.contains("observation has 3 values, the policy expects 4"),
        "{e}"
    );
    assert!(e.contains("robot0_eef_pos 3, object 1"), "{e}");

    let mut bad = obs(2);
    bad[3] = f32::NAN;
    let e = p.act(&mut ep, &bad).unwrap_err().to_string();
    assert!(e.contains("object[0]") && e.contains("NaN"), "{e}");
    bad[3] = 0.0;
    bad[1] = f32::INFINITY;
    let e = p.act(&mut ep, &bad).unwrap_err().to_string();
    assert!(e.contains("robot0_eef_pos[1]"), "{e}");

    assert_eq!(before, tokens(&ep));
    assert_eq!(ep.steps(), 2);

    // In a batch, the message says which episode.
    let mut eps = vec![p.episode(sample(0)).unwrap(), p.episode(sample(1)).unwrap()];
    let good = obs(0);
    let e = format!(
        "{:#}",
        p.act_batch(&mut eps, &[good.as_slice(), &[1.0f32][..]])
            .unwrap_err()
    );
    assert!(e.contains("episode 1"), "{e}");
    let e = format!(
        "{:#}",
        p.act_batch(&mut eps, &[good.as_slice()]).unwrap_err()
    );
    assert!(e.contains("2 episodes but 1 observations"), "{e}");
}

#[test]
fn files_that_are_not_dtpipe_policies_are_refused() {
    let e = format!(
        "{:#}",
        Policy::from_bytes(b"certainly not protobuf").unwrap_err()
    );
    assert!(
        e.contains("not an ONNX model") || e.contains("not a dtpipe policy"),
        "{e}"
    );

    let mut model = common::model("gmm", 3);
    model.metadata_props.clear();
    let e = format!(
        "{:#}",
        Policy::from_bytes(&model.encode_to_vec()).unwrap_err()
    );
    assert!(e.contains("not a dtpipe policy"), "{e}");

    let mut model = common::model("gmm", 3);
    for p in &mut model.metadata_props {
        if p.key == "dtpipe.format_version" {
            p.value = "99".into();
        }
    }
    let e = format!(
        "{:#}",
        Policy::from_bytes(&model.encode_to_vec()).unwrap_err()
    );
    assert!(e.contains("format version 99"), "{e}");

    // Metadata that disagrees with the graph (a wrong obs dim).
    let mut model = common::model("gmm", 3);
    for p in &mut model.metadata_props {
        if p.key == "dtpipe.obs_dim" {
            p.value = "5".into();
        }
    }
    let e = format!(
        "{:#}",
        Policy::from_bytes(&model.encode_to_vec()).unwrap_err()
    );
    assert!(e.contains("obs keys add up to 4"), "{e}");

    let e = format!(
        "{:#}",
        Policy::load("/nonexistent/policy.onnx").unwrap_err()
    );
    assert!(e.contains("cannot read"), "{e}");
}

#[test]
fn windows_longer_than_k_are_refused_by_forward() {
    let p = policy("deterministic", 2);
    let e = p
        .forward(&dtpipe_runtime::ForwardInput {
            batch: 1,
            seq: 3,
            obs: vec![0.0; 12],
            prev_action: vec![0.0; 6],
            rtg: vec![0.0; 3],
            pad_mask: vec![false; 3],
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("context is K = 2"), "{e}");
}

#[test]
fn fixed_shape_plans_threads_and_the_symbolic_plan_agree() {
    let bytes = common::bytes("gmm", 4);
    let with = |threads, fixed_plans| {
        Policy::from_bytes_with(
            &bytes,
            PolicyOptions {
                threads,
                fixed_plans,
                ..PolicyOptions::default()
            },
        )
        .unwrap()
    };
    let symbolic = with(1, false);
    let fixed = with(1, true);
    let two_threads = with(2, true);
    // Episodes that start together and one that starts later, so the windows are short, full
    // and mixed; the fixed-shape policies pad every window to K.
    let run = |p: &Policy| -> Vec<Vec<f32>> {
        let mut eps: Vec<EpisodeContext> = (0..3).map(|i| p.episode(sample(i)).unwrap()).collect();
        let mut actions = Vec::new();
        for t in 0..7 {
            let n = if t < 2 { 2 } else { 3 };
            let observations: Vec<Vec<f32>> = (0..n).map(|i| obs(t + 5 * i)).collect();
            let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
            actions.extend(p.act_batch(&mut eps[..n], &refs).unwrap());
            let single = p.act(&mut eps[2], &obs(100 + t)).unwrap();
            actions.push(single);
        }
        actions
    };
    let want = run(&symbolic);
    for (name, p) in [("fixed", &fixed), ("two threads", &two_threads)] {
        let got = run(p);
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            for (x, y) in g.iter().zip(w) {
                assert!((x - y).abs() < 1e-5, "{name}, action {i}: {g:?} vs {w:?}");
            }
        }
    }
    assert!(symbolic.fixed_batch_sizes().is_empty());
    // A single window runs as a batch of two (the policy's batch-of-one rule).
    assert_eq!(fixed.fixed_batch_sizes(), vec![2, 3]);
    // Two threads cut batches of 2 and 3 into parts of 1 and 2 windows.
    assert_eq!(two_threads.fixed_batch_sizes(), vec![2]);

    // Raw forward passes: a full window runs on a fixed plan, a shorter one on the symbolic one.
    let input = |seq: usize| dtpipe_runtime::ForwardInput {
        batch: 2,
        seq,
        obs: (0..2 * seq * 4).map(|i| (i as f32 * 0.1).sin()).collect(),
        prev_action: vec![0.5; 2 * seq * 2],
        rtg: vec![300.0; 2 * seq],
        pad_mask: (0..2 * seq).map(|i| i == 2 * seq - 1).collect(),
    };
    for seq in [4, 2] {
        let a = symbolic.forward(&input(seq)).unwrap();
        for other in [&fixed, &two_threads] {
            let b = other.forward(&input(seq)).unwrap();
            assert_close(&a, &b, &format!("seq {seq}"));
        }
    }
}

fn assert_close(a: &dtpipe_runtime::Outputs, b: &dtpipe_runtime::Outputs, what: &str) {
    assert_eq!(a.0.len(), b.0.len());
    for (x, y) in a.0.iter().zip(&b.0) {
        assert_eq!((&x.name, &x.shape), (&y.name, &y.shape), "{what}");
        for (u, v) in x.data.iter().zip(&y.data) {
            assert!(
                (u - v).abs() <= 1e-5 * u.abs().max(1.0),
                "{what}, {}: {u} vs {v}",
                x.name
            );
        }
    }
}

#[test]
fn a_batch_cut_into_uneven_parts_gives_the_whole_batch_rows() {
    let bytes = common::bytes("gmm", 3);
    let with = |threads| {
        Policy::from_bytes_with(
            &bytes,
            PolicyOptions {
                threads,
                ..PolicyOptions::default()
            },
        )
        .unwrap()
    };
    let (b, l) = (5, 3);
    // Windows of different lengths, so a part boundary cannot hide a row mix-up.
    let input = dtpipe_runtime::ForwardInput {
        batch: b,
        seq: l,
        obs: (0..b * l * 4).map(|i| (i as f32 * 0.37).sin()).collect(),
        prev_action: (0..b * l * 2).map(|i| (i as f32 * 0.11).cos()).collect(),
        rtg: (0..b * l).map(|i| 100.0 + i as f32).collect(),
        // Row r holds 1 + r mod l valid tokens.
        pad_mask: (0..b * l).map(|i| i % l > (i / l) % l).collect(),
    };
    let whole = with(1).forward(&input).unwrap();
    // Part sizes with a plan: 5 windows on 2 threads → 3 + 2, on 3 → 2 + 2 + 1, on 8 → 5 × 1
    // (a part of one window runs as two).
    for (threads, sizes) in [(2, vec![2, 3]), (3, vec![2]), (8, vec![2])] {
        let p = with(threads);
        assert_close(
            &whole,
            &p.forward(&input).unwrap(),
            &format!("{threads} threads"),
        );
        assert_eq!(p.fixed_batch_sizes(), sizes, "{threads} threads");
    }
}

#[test]
fn fixed_shape_plans_stop_at_the_cap_and_zero_threads_are_refused() {
    let p = policy("deterministic", 2);
    for batch in 1..=MAX_FIXED_PLANS + 2 {
        let mut eps: Vec<EpisodeContext> = (0..batch)
            .map(|i| p.episode(sample(i as u64)).unwrap())
            .collect();
        let observations: Vec<Vec<f32>> = (0..batch).map(obs).collect();
        let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
        p.act_batch(&mut eps, &refs).unwrap();
        p.act_batch(&mut eps, &refs).unwrap();
    }
    // Batch 1 runs on batch 2's plan.
    assert_eq!(
        p.fixed_batch_sizes(),
        (2..=MAX_FIXED_PLANS + 1).collect::<Vec<_>>()
    );
    let e = Policy::from_bytes_with(
        &common::bytes("gmm", 2),
        PolicyOptions {
            threads: 0,
            fixed_plans: true,
            last_outputs: true,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("at least one thread"), "{e}");
}

/// Evaluation reproducibility rests on this: an episode's action is bit for bit the same whether
/// it is stepped alone or in a batch with other episodes (of any length, so its window is
/// padded), on one thread or cut into parts on several. Which episodes share a batch depends on
/// when env resets finish, so anything less would make a re-run differ.
#[test]
fn a_batch_steps_each_episode_bit_for_bit_as_alone() {
    let bytes = common::bytes("gmm", 4);
    // Three episodes on two threads: one part holds a single window.
    for (threads, episodes) in [(1, 4), (2, 4), (2, 3)] {
        let p = Policy::from_bytes_with(
            &bytes,
            PolicyOptions {
                threads,
                ..PolicyOptions::default()
            },
        )
        .unwrap();
        let prepare = |seed, steps| prepared(&p, seed, steps);
        // Episodes 0, 1, 3 and 7 steps in: windows of 1 to 4 tokens, padded in the batch.
        let mut batch = vec![prepare(0, 0), prepare(1, 1), prepare(2, 3), prepare(3, 7)];
        batch.truncate(episodes);
        let mut alone = batch.clone();
        for step in 0..4 {
            let observations: Vec<Vec<f32>> = (0..episodes).map(|i| obs(10 * i + step)).collect();
            let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
            let together = p.act_batch(&mut batch, &refs).unwrap();
            for (i, ep) in alone.iter_mut().enumerate() {
                let single = p.act(ep, &observations[i]).unwrap();
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&single),
                    bits(&together[i]),
                    "{threads} threads, step {step}, episode {i}: {single:?} vs {:?}",
                    together[i]
                );
            }
        }
    }
}

/// Windows of 1..=seq valid tokens (row r holds 1 + r mod seq), right-padded to `seq`.
fn uneven_windows(b: usize, seq: usize, s: usize, a: usize) -> ForwardInput {
    ForwardInput {
        batch: b,
        seq,
        obs: (0..b * seq * s).map(|i| (i as f32 * 0.37).sin()).collect(),
        prev_action: (0..b * seq * a).map(|i| (i as f32 * 0.11).cos()).collect(),
        rtg: (0..b * seq).map(|i| 100.0 + i as f32).collect(),
        pad_mask: (0..b * seq).map(|i| i % seq > (i / seq) % seq).collect(),
    }
}

/// One policy file loaded twice: choosing actions from its act outputs, and reading them from
/// its per-position outputs.
fn both_ways(head: &str, k: usize) -> (Policy, Policy) {
    let bytes = common::bytes(head, k);
    let with = |last_outputs| {
        Policy::from_bytes_with(
            &bytes,
            PolicyOptions {
                last_outputs,
                ..PolicyOptions::default()
            },
        )
        .unwrap()
    };
    (with(true), with(false))
}

#[test]
fn act_outputs_are_the_per_position_outputs_at_each_windows_last_valid_token() {
    for head in ["gmm", "gaussian", "deterministic"] {
        let (graph, read) = both_ways(head, 4);
        assert!(graph.uses_last_outputs() && !read.uses_last_outputs());
        let (s, a) = (graph.meta().obs_dim, graph.meta().action_dim);
        // Full windows (the fixed-shape plan) and shorter ones (the symbolic plan).
        for seq in [4, 3, 1] {
            let input = uneven_windows(5, seq, s, a);
            let from_graph = graph.forward_last(&input).unwrap();
            let from_positions = read.forward_last(&input).unwrap();
            let names: Vec<&str> = from_graph.0.iter().map(|o| o.name.as_str()).collect();
            assert_eq!(names, HeadKind::parse(head).unwrap().last_output_names());
            assert_close(&from_positions, &from_graph, &format!("{head}, seq {seq}"));
            // Read by hand: row r at position (1 + r mod seq) − 1 of the per-position outputs.
            let positions = read.forward(&input).unwrap();
            for (o, last) in positions.0.iter().zip(&from_positions.0) {
                let width: usize = o.shape[2..].iter().product();
                assert_eq!(last.shape[0], 5);
                assert_eq!(&last.shape[1..], &o.shape[2..]);
                for r in 0..5 {
                    let p = r * seq + r % seq;
                    assert_eq!(
                        last.data[r * width..(r + 1) * width],
                        o.data[p * width..(p + 1) * width],
                        "{head}, {}, row {r}",
                        o.name
                    );
                }
            }
        }
        let mut empty = uneven_windows(2, 3, s, a);
        empty.pad_mask[3..].fill(true);
        let e = graph.forward_last(&empty).unwrap_err().to_string();
        assert!(e.contains("window 1 has no valid token"), "{e}");
    }
}

#[test]
fn act_outputs_choose_the_actions_that_reading_every_position_chooses() {
    let (graph, read) = both_ways("gmm", 3);
    for selection in [ActionSelection::Mode, ActionSelection::Sample] {
        let opts = |seed| EpisodeOptions {
            selection,
            ..sample(seed)
        };
        let mut a: Vec<EpisodeContext> = (0..3).map(|i| graph.episode(opts(i)).unwrap()).collect();
        let mut b: Vec<EpisodeContext> = (0..3).map(|i| read.episode(opts(i)).unwrap()).collect();
        // Past K, so windows are both shorter than K and full.
        for t in 0..6 {
            let observations: Vec<Vec<f32>> = (0..3).map(|i| obs(t + i)).collect();
            let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
            let x = graph.act_batch(&mut a, &refs).unwrap();
            let y = read.act_batch(&mut b, &refs).unwrap();
            for (u, v) in x.iter().flatten().zip(y.iter().flatten()) {
                assert!((u - v).abs() <= 1e-5, "{selection:?} step {t}: {u} vs {v}");
            }
        }
    }
}

#[test]
fn a_format_2_file_without_act_outputs_runs_the_same() {
    let mut model = common::model("gmm", 3);
    let graph = model.graph.as_mut().unwrap();
    graph.output.retain(|o| !o.name.ends_with("_last"));
    assert_eq!(graph.output.len(), 3);
    for p in &mut model.metadata_props {
        if p.key == "dtpipe.format_version" {
            p.value = "2".into();
        }
    }
    let old = Policy::from_bytes(&model.encode_to_vec()).expect("a format 2 file loads");
    assert_eq!(old.meta().format_version, 2);
    assert!(!old.uses_last_outputs());
    let (_, read) = both_ways("gmm", 3);
    let mut x = old.episode(sample(7)).unwrap();
    let mut y = read.episode(sample(7)).unwrap();
    for t in 0..5 {
        assert_eq!(
            old.act(&mut x, &obs(t)).unwrap(),
            read.act(&mut y, &obs(t)).unwrap(),
            "step {t}"
        );
    }
    // A format 3 file must have its act outputs.
    let mut model = common::model("gmm", 3);
    let graph = model.graph.as_mut().unwrap();
    graph.output.retain(|o| !o.name.ends_with("_last"));
    let e = format!(
        "{:#}",
        Policy::from_bytes(&model.encode_to_vec()).unwrap_err()
    );
    assert!(e.contains("means_last") && e.contains("format 3"), "{e}");
}
