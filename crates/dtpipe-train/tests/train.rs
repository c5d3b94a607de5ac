//! Training end to end on toy datasets: the loss falls, runs are reproducible, resume is exact,
//! every baseline trains, and bad data is refused with a clear error.

mod common;

use std::path::{Path, PathBuf};

use dtpipe_train::config::{HeadKind, Method, Preset, TrainConfig};
use dtpipe_train::run::{self, RunConfig, read_metrics};
use dtpipe_train::{ModelOverrides, TrainOptions, load_run_model, train};
use tch::{Device, Kind, Tensor};

fn options(data: &Path, out: PathBuf, method: Method, context: usize, steps: u64) -> TrainOptions {
    TrainOptions {
        data: data.to_path_buf(),
        out,
        method,
        preset: Preset::Tiny,
        context,
        model: ModelOverrides::default(),
        train: TrainConfig {
            steps,
            batch: 32,
            lr: 3e-3,
            warmup_steps: 5,
            log_every: 5,
            eval_every: 20,
            checkpoint_every: 10,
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
    }
}

fn weights(run: &Path) -> Vec<(String, Vec<f32>)> {
    let tensors = run::read_checkpoint(&run::checkpoint_path(run, "last")).unwrap();
    let mut out: Vec<(String, Vec<f32>)> = tensors
        .into_iter()
        .filter(|(n, _)| {
            n.starts_with("model.") || n.starts_with("iterate.") || n.starts_with("adamw.")
        })
        .map(|(n, t)| {
            let v = Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1)).unwrap();
            (n, v)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Every logged number but the timings.
fn metric_rows(run: &Path) -> Vec<(u64, f64, Option<f64>, f64, f64)> {
    read_metrics(run)
        .unwrap()
        .iter()
        .map(|r| (r.step, r.train_loss, r.val_loss, r.lr, r.grad_norm))
        .collect()
}

fn checkpoint_step(run: &Path, name: &str) -> u64 {
    let path = run::checkpoint_path(run, name);
    run::load_trainer_state(&run::read_checkpoint(&path).unwrap(), &path)
        .unwrap()
        .step
}

fn checkpoint_weights(run: &Path, name: &str) -> Vec<(String, Vec<f32>)> {
    prefixed_weights(run, name, "model.")
}

/// A checkpoint's tensors named `prefix*`, prefix kept, in name order.
fn prefixed_weights(run: &Path, name: &str, prefix: &str) -> Vec<(String, Vec<f32>)> {
    let tensors = run::read_checkpoint(&run::checkpoint_path(run, name)).unwrap();
    let mut out: Vec<(String, Vec<f32>)> = tensors
        .into_iter()
        .filter(|(n, _)| n.starts_with(prefix))
        .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn train_losses(run: &Path) -> Vec<(u64, f64)> {
    read_metrics(run)
        .unwrap()
        .iter()
        .map(|r| (r.step, r.train_loss))
        .collect()
}

#[test]
fn the_loss_falls_on_a_memorizable_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 12, 30, &[1, 4], true);
    let mut opts = options(&data, tmp.path().join("run"), Method::Dt, 4, 150);
    opts.model.head = Some(HeadKind::Deterministic);
    opts.model.dropout = Some(0.0);
    let report = train(&opts).unwrap();
    assert_eq!(report.step, 150);
    let losses = train_losses(&opts.out);
    let first = losses.first().unwrap().1;
    let last = losses.last().unwrap().1;
    assert!(last < first * 0.1, "MSE went from {first} to {last}");
    assert!(report.best_val_loss.is_finite());

    // The run directory is complete and self-describing.
    let config = RunConfig::load(&opts.out).unwrap();
    assert_eq!(config.model.context, 4);
    assert_eq!(config.data.valid_episodes, 3);
    assert_eq!(config.target_returns.len(), 101);
    assert_eq!(
        config.normalization.mean.len(),
        common::OBS_DIM + common::ACTION_DIM + 1
    );
    for f in [
        "config.json",
        "metrics.jsonl",
        "loss.png",
        "checkpoints/last.safetensors",
        "checkpoints/best.safetensors",
    ] {
        assert!(opts.out.join(f).is_file(), "{f} missing");
    }
    let png = std::fs::read(opts.out.join("loss.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let rows = read_metrics(&opts.out).unwrap();
    assert!(
        rows.iter()
            .all(|r| r.step % 5 == 0 && r.lr > 0.0 && r.samples_per_s > 0.0)
    );
    assert!(rows.iter().any(|r| r.val_loss.is_some()));
    // No temporary files are left behind.
    for entry in walk(&opts.out) {
        assert!(!entry.contains(".partial"), "left over: {entry}");
    }
}

fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p.display().to_string());
        }
    }
    out
}

#[test]
fn same_seed_same_curve_and_resume_is_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 8, 20, &[3], false);
    let straight = options(&data, tmp.path().join("straight"), Method::Dt, 3, 30);
    train(&straight).unwrap();
    let again = options(&data, tmp.path().join("again"), Method::Dt, 3, 30);
    train(&again).unwrap();
    assert_eq!(train_losses(&straight.out), train_losses(&again.out));
    assert_eq!(weights(&straight.out), weights(&again.out));

    // 20 steps, stop, then resume to 30: the same curve and the same weights and moments.
    let split = options(&data, tmp.path().join("split"), Method::Dt, 3, 20);
    train(&split).unwrap();
    let mut resumed = options(&data, split.out.clone(), Method::Dt, 3, 30);
    resumed.resume = true;
    let report = train(&resumed).unwrap();
    assert_eq!(report.step, 30);
    assert_eq!(train_losses(&split.out), train_losses(&straight.out));
    assert_eq!(weights(&split.out), weights(&straight.out));

    // A cosine run paused at 15 of its 30 steps keeps its 30-step schedule: resumed, it logs,
    // ends and keeps the best-validation checkpoint of the unpaused run.
    let cosine = |name: &str| {
        let mut o = options(&data, tmp.path().join(name), Method::Dt, 3, 30);
        o.train.schedule = dtpipe_train::config::Schedule::Cosine;
        o.train.eval_every = 10;
        o
    };
    let unpaused = cosine("unpaused");
    train(&unpaused).unwrap();
    for at in [15, 17] {
        let name = format!("paused-{at}");
        let mut paused = cosine(&name);
        paused.pause_at = Some(at);
        let report = train(&paused).unwrap();
        assert!(report.paused && !report.interrupted, "{report:?}");
        assert_eq!((report.step, report.steps), (at, 30));
        assert_eq!(checkpoint_step(&paused.out, "last"), at);
        assert_eq!(RunConfig::load(&paused.out).unwrap().train.steps, 30);
        // Pausing where it already is, is refused.
        let mut again = cosine(&name);
        (again.resume, again.pause_at) = (true, Some(at));
        assert!(error_of(&again).contains("already at step"));
        let mut rest = cosine(&name);
        rest.resume = true;
        let report = train(&rest).unwrap();
        assert!(!report.paused && report.step == 30, "{report:?}");
        assert_eq!(
            weights(&paused.out),
            weights(&unpaused.out),
            "paused at {at}"
        );
        assert_eq!(
            checkpoint_step(&paused.out, "best"),
            checkpoint_step(&unpaused.out, "best")
        );
        assert_eq!(
            checkpoint_weights(&paused.out, "best"),
            checkpoint_weights(&unpaused.out, "best")
        );
        // At a multiple of the logging interval every row is the unpaused run's; elsewhere the
        // pause adds a row there and the next one averages the steps after it.
        if at % 5 == 0 {
            assert_eq!(metric_rows(&paused.out), metric_rows(&unpaused.out));
        }
    }
    let mut zero = cosine("zero");
    zero.pause_at = Some(0);
    assert!(error_of(&zero).contains("at least 1"));
    assert!(!zero.out.exists());

    // A different seed gives a different run.
    let mut other = options(&data, tmp.path().join("other"), Method::Dt, 3, 10);
    other.train.seed = 1;
    train(&other).unwrap();
    assert_ne!(train_losses(&other.out)[0], train_losses(&straight.out)[0]);
}

/// `--ema-decay`: the optimizer's iterate is the run without an average, step for step; the
/// policy (`model.*`) is the average of the iterates by the documented rule; validation scores
/// the average; a pause resumes to the same average, iterate and moments.
#[test]
fn a_weight_average_is_the_policy_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 8, 20, &[3], false);
    let run = |name: &str, ema: f64| {
        let mut o = options(&data, tmp.path().join(name), Method::Dt, 3, 30);
        o.train.ema_decay = ema;
        o.train.eval_every = 10;
        o.train.keep_every = 1;
        o
    };
    let plain = run("plain", 0.0);
    train(&plain).unwrap();
    let averaged = run("averaged", 0.5);
    train(&averaged).unwrap();

    let strip = |v: Vec<(String, Vec<f32>)>, prefix: &str| -> Vec<(String, Vec<f32>)> {
        v.into_iter()
            .map(|(n, w)| (n[prefix.len()..].to_string(), w))
            .collect()
    };
    let iterate = strip(
        prefixed_weights(&averaged.out, "last", "iterate."),
        "iterate.",
    );
    let policy = strip(checkpoint_weights(&averaged.out, "last"), "model.");
    assert_eq!(
        iterate,
        strip(checkpoint_weights(&plain.out, "last"), "model.")
    );
    assert_eq!(
        prefixed_weights(&averaged.out, "last", "adamw."),
        prefixed_weights(&plain.out, "last", "adamw.")
    );
    assert!(prefixed_weights(&plain.out, "last", "iterate.").is_empty());

    // The average by hand: from the initialization (rebuilt from the run's config and seed, as
    // the trainer builds it), the plain run's weights after every step folded in. A decay of
    // 0.5 takes the ramp until step 8 and the cap after it.
    let run_config = RunConfig::load(&averaged.out).unwrap();
    let (init, _model) = dtpipe_train::build_model(&run_config, Device::Cpu).unwrap();
    let config = run_config.train;
    let step_weights = |n: u64| {
        strip(
            checkpoint_weights(&plain.out, &format!("step-{n}")),
            "model.",
        )
    };
    let mut by_hand: Vec<(String, Vec<f64>)> = init
        .variables()
        .into_iter()
        .map(|(n, t)| {
            let w = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            (n, w.iter().map(|&x| x as f64).collect())
        })
        .collect();
    by_hand.sort_by(|a, b| a.0.cmp(&b.0));
    for n in 1..=30u64 {
        let d = config.ema_decay_at(n);
        for ((_, avg), (_, w)) in by_hand.iter_mut().zip(step_weights(n)) {
            for (a, x) in avg.iter_mut().zip(w) {
                *a = d * *a + (1.0 - d) * x as f64;
            }
        }
    }
    let mut largest = 0.0f64;
    let mut moved = false;
    for ((name, want), (pname, got)) in by_hand.iter().zip(&policy) {
        assert_eq!(name, pname);
        for (w, g) in want.iter().zip(got) {
            largest = largest.max((w - *g as f64).abs());
        }
    }
    for ((_, p), (_, i)) in policy.iter().zip(&iterate) {
        moved |= p != i;
    }
    assert!(
        largest < 1e-5,
        "the policy is {largest} from the average by hand"
    );
    assert!(moved, "the average equals the iterate");

    // Same training losses (the iterate is the plain run's), other validation losses (scored
    // on the average).
    let rows = |o: &TrainOptions| metric_rows(&o.out);
    let (a, b) = (rows(&plain), rows(&averaged));
    assert_eq!(
        a.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>(),
        b.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>()
    );
    let vals = |rows: &[(u64, f64, Option<f64>, f64, f64)]| -> Vec<f64> {
        rows.iter().filter_map(|r| r.2).collect()
    };
    assert_eq!(vals(&a).len(), 3);
    assert_ne!(vals(&a), vals(&b));

    // Paused at 15 and resumed: the same average, iterate and moments as the unbroken run.
    let mut paused = run("paused", 0.5);
    paused.pause_at = Some(15);
    train(&paused).unwrap();
    let mut rest = run("paused", 0.5);
    rest.resume = true;
    train(&rest).unwrap();
    assert_eq!(weights(&paused.out), weights(&averaged.out));
    assert_eq!(
        checkpoint_weights(&paused.out, "best"),
        checkpoint_weights(&averaged.out, "best")
    );

    // The policy a run hands on is the average.
    let (_c, vs, _m) = load_run_model(&averaged.out, "last", Device::Cpu).unwrap();
    let mut loaded: Vec<(String, Vec<f32>)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
        .collect();
    loaded.sort_by(|a, b| a.0.cmp(&b.0));
    assert_eq!(loaded, policy);

    let mut bad = run("bad", 1.0);
    bad.train.steps = 5;
    assert!(error_of(&bad).contains("ema_decay"));
}

#[test]
fn an_interrupted_run_checkpoints_and_resumes() {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 6, 20, &[3], false);
    let mut opts = options(&data, tmp.path().join("run"), Method::Dt, 3, 1000);
    // Already set: the run stops after its first step, as after a Ctrl-C.
    opts.stop = Some(Arc::new(AtomicBool::new(true)));
    let report = train(&opts).unwrap();
    assert!(report.interrupted);
    assert_eq!(report.step, 1);
    let state = run::load_trainer_state(
        &run::read_checkpoint(&run::checkpoint_path(&opts.out, "last")).unwrap(),
        Path::new("last"),
    )
    .unwrap();
    assert_eq!(state.step, 1);
    // A stop validates only where the whole run would (every 20 steps here).
    let rows = read_metrics(&opts.out).unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!((rows[0].step, rows[0].val_loss), (1, None));
    let mut resumed = options(&data, opts.out.clone(), Method::Dt, 3, 4);
    resumed.resume = true;
    assert_eq!(train(&resumed).unwrap().step, 4);
}

/// The share of K = 1 training rows whose previous action is non-zero, over a few batches.
fn prev_action_nonzero_share(data: &Path) -> f64 {
    use dtpipe_train::data::{DataPlan, EpisodeFilter, Loader};
    let m = dtpipe_dataset::Manifest::load(data).unwrap();
    let plan = DataPlan::new(data, &m, 1, EpisodeFilter::All, &Default::default()).unwrap();
    let loader = Loader::start(std::sync::Arc::new(plan), 32, 128, 2, 0, 0).unwrap();
    let (s, a) = (common::OBS_DIM, common::ACTION_DIM);
    let (mut nonzero, mut rows) = (0, 0);
    for _ in 0..6 {
        let batch = loader.next_batch().unwrap();
        for token in batch.tokens.chunks(m.token_dim) {
            nonzero += usize::from(token[s..s + a].iter().any(|&x| x != 0.0));
            rows += 1;
        }
    }
    nonzero as f64 / rows as f64
}

/// `oversample = {ph: 3}`: one epoch of the loader's stream holds every PH training window three
/// times and every MH one once; a tag the data lacks is refused by name.
#[test]
fn oversampled_sources_repeat_in_every_epoch() {
    use dtpipe_train::data::{DataPlan, EpisodeFilter, Loader};
    use std::collections::{BTreeMap, HashMap};
    let episodes: Vec<_> = (0..7)
        .map(|i| common::episode(if i < 3 { "ph" } else { "mh" }, i, 12 + i, true, i == 6))
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    let data = common::build(tmp.path(), &episodes, &[1]);
    let m = dtpipe_dataset::Manifest::load(&data).unwrap();
    let plain = DataPlan::new(&data, &m, 1, EpisodeFilter::All, &BTreeMap::new()).unwrap();
    let oversample = BTreeMap::from([("ph".to_owned(), 3)]);
    let plan = DataPlan::new(&data, &m, 1, EpisodeFilter::All, &oversample).unwrap();
    let (ph, mh) = (plain.source_windows["ph"], plain.source_windows["mh"]);
    // K = 1: one window per step of the training episodes (the split holds some out).
    assert!(ph >= 12 && mh >= 15, "ph {ph}, mh {mh}");
    assert_eq!(plain.train_rows, ph + mh);
    assert_eq!(plan.source_windows["ph"], 3 * ph);
    assert_eq!(plan.source_windows["mh"], mh);
    assert_eq!(plan.train_rows, 3 * ph + mh);
    assert_eq!(plan.train_episodes, plain.train_episodes);

    let epoch = plan.train_rows as usize;
    let plan = std::sync::Arc::new(plan);
    // The first `n` rows of the stream that starts at row `start`.
    let stream = |start: u64, n: usize| {
        let loader = Loader::start(plan.clone(), 16, 64, 2, 0, start).unwrap();
        let mut rows: Vec<Vec<u32>> = Vec::new();
        while rows.len() < n {
            let batch = loader.next_batch().unwrap();
            let width = batch.tokens.len() / batch.rows;
            rows.extend(
                batch
                    .tokens
                    .chunks(width)
                    .map(|t| t.iter().map(|x| x.to_bits()).collect()),
            );
        }
        rows.truncate(n);
        rows
    };
    let two_epochs = stream(0, 2 * epoch);
    // A resumed run picks the stream up at its position, inside a chunk or across the epoch.
    for start in [37, epoch - 5] {
        assert_eq!(
            stream(start as u64, 40),
            two_epochs[start..start + 40],
            "start {start}"
        );
    }
    let mut times: HashMap<Vec<u32>, u64> = HashMap::new();
    for row in two_epochs[..epoch].iter().cloned() {
        *times.entry(row).or_default() += 1;
    }
    let thrice = times.values().filter(|&&n| n == 3).count() as u64;
    let once = times.values().filter(|&&n| n == 1).count() as u64;
    assert_eq!((thrice, once, times.len() as u64), (ph, mh, ph + mh));

    let unknown = BTreeMap::from([("mg".to_owned(), 2)]);
    let e = DataPlan::new(&data, &m, 1, EpisodeFilter::All, &unknown).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("`mg`") && e.contains("mh, ph"), "{e}");
}

/// bc-action and DT-1 (K = 1) are meant to see the previous action: under the `episode` rule
/// every step but an episode's first carries it; under `window` none does.
#[test]
fn k1_batches_carry_the_previous_action_only_under_the_episode_rule() {
    use dtpipe_core::PrevActionRule;
    let episodes: Vec<_> = (0..8)
        .map(|i| common::episode("ph", i, 20, true, i == 7))
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    let episode = common::build_with_rule(tmp.path(), &episodes, &[1], PrevActionRule::Episode);
    assert!(prev_action_nonzero_share(&episode) > 0.9);
    let tmp = tempfile::tempdir().unwrap();
    let window = common::build_with_rule(tmp.path(), &episodes, &[1], PrevActionRule::Window);
    assert_eq!(prev_action_nonzero_share(&window), 0.0);
}

#[test]
fn every_baseline_trains() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 10, 20, &[1, 3], true);
    for (method, head) in [
        (Method::Bc, HeadKind::Gaussian),
        (Method::BcAction, HeadKind::Gaussian),
        (Method::FilteredBc, HeadKind::Gaussian),
        (Method::Rcbc, HeadKind::Gmm),
        (Method::Dt, HeadKind::Gmm),
    ] {
        let out = tmp.path().join(method.name());
        let opts = options(&data, out.clone(), method, 3, 40);
        let report = train(&opts).unwrap();
        let losses = train_losses(&out);
        assert!(
            losses.last().unwrap().1 < losses.first().unwrap().1,
            "{method:?}: {losses:?}"
        );
        let config = RunConfig::load(&out).unwrap();
        assert_eq!(config.model.head, head, "{method:?}");
        let expected_k = if method == Method::Dt { 3 } else { 1 };
        assert_eq!(config.model.context, expected_k, "{method:?}");
        let mask = &config.normalization.input_mask;
        let (s, a) = (common::OBS_DIM, common::ACTION_DIM);
        assert_eq!(mask[s] == 1.0, method.sees_prev_action(), "{method:?}");
        assert_eq!(mask[s + a] == 1.0, method.sees_rtg(), "{method:?}");
        assert!(report.best_val_loss.is_finite());
        if method == Method::FilteredBc {
            // 10% of the 7 training episodes, rounded up: the single best one.
            assert_eq!(config.data.train_episodes, 1);
            assert!(config.data.filter_threshold.is_some());
        }
    }
}

#[test]
fn a_checkpoint_round_trips() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 6, 20, &[3], false);
    let opts = options(&data, tmp.path().join("run"), Method::Dt, 3, 10);
    train(&opts).unwrap();
    let (_c1, _vs1, m1) = load_run_model(&opts.out, "last", Device::Cpu).unwrap();
    let (_c2, _vs2, m2) = load_run_model(&opts.out, "last", Device::Cpu).unwrap();
    // Through the generator's lock: a bare draw could land between another test's seeding
    // and its draws.
    let x =
        dtpipe_train::random::with_seed(0, || Tensor::randn([2, 3, 6], (Kind::Float, Device::Cpu)));
    let pad = Tensor::zeros([2, 3], (Kind::Bool, Device::Cpu));
    let a = m1.forward(&x, &pad, false).mode();
    let b = m2.forward(&x, &pad, false).mode();
    assert_eq!((a - b).abs().max().double_value(&[]), 0.0);
    // Weights differ from a fresh initialization: they really came from the checkpoint.
    let config = RunConfig::load(&opts.out).unwrap();
    let (_vs, fresh) = dtpipe_train::build_model(&config, Device::Cpu).unwrap();
    let c = fresh.forward(&x, &pad, false).mode();
    assert!(
        (m1.forward(&x, &pad, false).mode() - c)
            .abs()
            .max()
            .double_value(&[])
            > 0.0
    );
}

fn error_of(opts: &TrainOptions) -> String {
    format!("{:#}", train(opts).expect_err("should fail"))
}

#[test]
fn bad_data_and_config_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 6, 20, &[1, 3], false);

    // A context the dataset has no windows for.
    let e = error_of(&options(&data, tmp.path().join("k20"), Method::Dt, 20, 5));
    assert!(
        e.contains("no windows for context 20") && e.contains("K = 1, 3"),
        "{e}"
    );
    assert!(
        !tmp.path().join("k20").exists(),
        "a refused run left a directory"
    );

    // Heads that do not divide the width.
    let mut opts = options(&data, tmp.path().join("heads"), Method::Dt, 3, 5);
    opts.model.heads = Some(5);
    let e = error_of(&opts);
    assert!(e.contains("not divisible by heads 5"), "{e}");

    // An existing run is neither overwritten nor silently continued.
    let run = tmp.path().join("run");
    train(&options(&data, run.clone(), Method::Dt, 3, 5)).unwrap();
    let e = error_of(&options(&data, run.clone(), Method::Dt, 3, 5));
    assert!(e.contains("--resume") && e.contains("--overwrite"), "{e}");

    // --overwrite keeps the old run until the new one is complete: a new run that fails (no
    // windows for K = 7) puts it back as it was, one that finishes replaces it.
    let before = weights(&run);
    let mut failing = options(&data, run.clone(), Method::Dt, 7, 5);
    failing.overwrite = true;
    let e = error_of(&failing);
    assert!(e.contains("no windows for context 7"), "{e}");
    assert_eq!(
        weights(&run),
        before,
        "a failed --overwrite changed the old run"
    );
    let mut replacing = options(&data, run.clone(), Method::Dt, 3, 10);
    replacing.overwrite = true;
    assert_eq!(train(&replacing).unwrap().step, 10);
    assert_eq!(RunConfig::load(&run).unwrap().train.steps, 10);
    let leftovers: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // A run another trainer holds (its lock beside it) is neither set aside by --overwrite nor
    // continued by --resume, and the refusal names the lock; once let go, it trains again.
    let held = dtpipe_core::RunLock::acquire(&run).unwrap();
    let before = weights(&run);
    let mut overwriting = options(&data, run.clone(), Method::Dt, 3, 10);
    overwriting.overwrite = true;
    let mut resuming = options(&data, run.clone(), Method::Dt, 3, 20);
    resuming.resume = true;
    for opts in [&overwriting, &resuming] {
        let e = error_of(opts);
        assert!(
            e.contains("is being trained by another process") && e.contains("run.lock"),
            "{e}"
        );
        assert_eq!(
            weights(&run),
            before,
            "a refused trainer changed the held run"
        );
    }
    drop(held);
    assert_eq!(train(&resuming).unwrap().step, 20);
    assert!(
        !dtpipe_core::lock_path(&run).exists(),
        "the trainer left its lock file"
    );

    // Resuming on another dataset (a different manifest) is refused.
    let other_dir = tmp.path().join("other");
    std::fs::create_dir_all(&other_dir).unwrap();
    let other = common::dataset(&other_dir, 7, 20, &[3], false);
    let mut resume = options(&other, run.clone(), Method::Dt, 3, 10);
    resume.resume = true;
    let e = error_of(&resume);
    assert!(
        e.contains("manifest.json") && e.contains("not the one this run was trained on"),
        "{e}"
    );

    // Two bytes flipped in the middle of a shard, same size: its sha256 gives it away (and
    // --no-verify trains on it, as asked).
    let manifest = dtpipe_dataset::Manifest::load(&data).unwrap();
    let shard = data.join(&manifest.windows(3).unwrap().shards[0].path);
    let original = std::fs::read(&shard).unwrap();
    let mut flipped = original.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0xff;
    flipped[mid + 1] ^= 0xff;
    std::fs::write(&shard, &flipped).unwrap();
    let e = error_of(&options(
        &data,
        tmp.path().join("flipped"),
        Method::Dt,
        3,
        5,
    ));
    assert!(
        e.contains(&shard.display().to_string())
            && e.contains("is not the manifest's")
            && e.contains("rerun it"),
        "{e}"
    );
    assert!(
        !tmp.path().join("flipped").join("config.json").exists(),
        "a refused run writes nothing"
    );
    std::fs::write(&shard, &original).unwrap();

    // A shard that changed size after preprocess.
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes.extend_from_slice(b"junk");
    std::fs::write(&shard, bytes).unwrap();
    let e = error_of(&options(
        &data,
        tmp.path().join("changed"),
        Method::Dt,
        3,
        5,
    ));
    assert!(
        e.contains(&shard.display().to_string()) && e.contains("the manifest says"),
        "{e}"
    );

    // Not a dataset at all.
    let e = error_of(&options(
        tmp.path(),
        tmp.path().join("none"),
        Method::Dt,
        3,
        5,
    ));
    assert!(e.contains("manifest.json"), "{e}");
}

#[test]
fn a_dataset_smaller_than_a_batch_still_trains() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::dataset(tmp.path(), 2, 5, &[3], false);
    let mut opts = options(&data, tmp.path().join("run"), Method::Dt, 3, 6);
    opts.train.batch = 64;
    let report = train(&opts).unwrap();
    assert_eq!(report.step, 6);
    let config = RunConfig::load(&opts.out).unwrap();
    assert!(config.data.train_windows < 64);
}
