//! `dtpipe experiment` end to end against real robosuite (needs the set-up's venv): a tiny
//! experiment (two collected Lift sources, BC and DT-3 on the `tiny` preset, a two-point
//! learning curve rolled out as training reaches it, three final checkpoints, a two-target
//! sweep) run once straight through, and once interrupted by Ctrl-C and run again: the rerun
//! skips what was finished and the results equal the straight run's; a fresh checkout of the
//! interrupted moment (its results directory only) continues the paused run from its carried
//! state to the same results. Then the work directory goes (a fresh checkout): the committed
//! results stand for the finished runs, and new rows collect only the data they need, one of
//! them run alone with `--only`, and one left alone while another process holds its lock.

mod common;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

fn write_experiment(dir: &Path) -> PathBuf {
    let text = format!(
        r#"
name = "tiny"
description = "A test."
work = "{work}"
results = "{results}"
workers = 1
[[data]]
tag = "ph"
collect = {{ task = "lift", tier = "ph", episodes = 3, seed = 11, horizon = 150 }}
[[data]]
tag = "mg"
collect = {{ task = "lift", tier = "mg", episodes = 2, seed = 11, horizon = 30 }}
[train]
preset = "tiny"
steps = 1200
batch = 32
warmup-steps = 20
eval-every = 250
checkpoint-every = 50
log-every = 50
threads = 1
[[method]]
name = "BC"
method = "bc"
paper = 35
[[method]]
name = "DT-3"
context = 3
paper = 92
[curve]
every = 600
episodes = 2
seed = 1
[eval]
episodes = 2
seed = 2
horizon = 30
[sweep]
targets = "0:500:2"
episodes = 1
"#,
        work = dir.join("work").display(),
        results = dir.join("results").display()
    );
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn experiment(file: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dtpipe"));
    cmd.args(["experiment", file.to_str().unwrap()])
        .env("DTPIPE_LOG", "warn");
    cmd
}

fn ok(out: Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "experiment failed:\n{stderr}");
    stderr
}

fn results(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("results/results.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// The entry of `dir` whose name starts with `prefix`.
fn entry_starting_with(dir: &Path, prefix: &str) -> PathBuf {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_str().unwrap().starts_with(prefix))
        .unwrap_or_else(|| panic!("nothing in {} starts with {prefix}", dir.display()))
}

/// Every file under `dir`.
fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}

fn mtime(path: &Path) -> std::time::SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn an_interrupted_experiment_continues_to_the_same_results() {
    common::require_venv();
    let tmp = tempfile::tempdir().unwrap();
    let straight = tmp.path().join("straight");
    let broken = tmp.path().join("broken");
    std::fs::create_dir_all(&straight).unwrap();
    std::fs::create_dir_all(&broken).unwrap();

    // The dry run lists every stage before anything exists.
    let file = write_experiment(&straight);
    let plan = ok(experiment(&file).arg("--dry-run").output().unwrap());
    assert!(
        plan.contains("todo")
            && plan.contains("dtpipe collect --task lift --tier ph")
            && plan.contains("--keep-every 600")
            && plan.contains("CPU hours"),
        "{plan}"
    );
    // A report before anything ran says so, not only by showing every row pending.
    let empty = ok(experiment(&file).arg("--report-only").output().unwrap());
    assert!(empty.contains("nothing finished"), "{empty}");

    let log = ok(experiment(&file).output().unwrap());
    // Each run trains to its first curve point, rolls it out, then trains on from there.
    for name in ["bc-s0-", "dt-3-s0-"] {
        let at = |needle: &str| {
            log.lines()
                .position(|l| l.contains(needle) && l.contains(name))
                .unwrap_or_else(|| panic!("no `{needle}` line for {name}:\n{log}"))
        };
        let first = at("(1200 steps), to step 600");
        let curve = at("run      curve    ");
        let rest = at("(1200 steps), resumed at step 600");
        assert!(first < curve && curve < rest, "{log}");
    }
    let a = results(&straight);
    assert_eq!(a["complete"], true, "{a:#}");
    let methods = a["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 2);
    for m in methods {
        let seed = &m["seeds"][0];
        let steps: Vec<u64> = seed["curve"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["step"].as_u64().unwrap())
            .collect();
        assert_eq!(steps, [600, 1200], "{m:#}");
        let labels: Vec<&str> = seed["finals"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["checkpoint"].as_str().unwrap())
            .collect();
        assert_eq!(labels, ["best rollout", "last", "best validation"], "{m:#}");
        assert_eq!(m["selected"]["episodes"], 2, "{m:#}");
    }
    assert_eq!(a["sweep"]["rows"].as_array().unwrap().len(), 2, "{a:#}");
    // Each source names its file's bytes, and each run the bytes it was trained on.
    let mut hashes = serde_json::Map::new();
    for source in a["sources"].as_array().unwrap() {
        let tag = source["tag"].as_str().unwrap();
        let file = entry_starting_with(&straight.join("work/collect"), &format!("{tag}-"));
        let sha = dtpipe_dataset::sha256_file(&file).unwrap();
        assert_eq!(source["sha256"], sha, "{source:#}");
        hashes.insert(tag.to_string(), Value::String(sha));
    }
    for m in methods {
        assert_eq!(
            m["seeds"][0]["data_sha256"],
            Value::Object(hashes.clone()),
            "{m:#}"
        );
    }
    let md = std::fs::read_to_string(straight.join("results/results.md")).unwrap();
    assert!(
        !md.contains("trained on other bytes") && !md.contains("is not recorded"),
        "{md}"
    );
    assert!(
        md.contains("| BC | 35% |") && md.contains("| DT-3 | 92% |"),
        "{md}"
    );
    for png in ["curves.png", "final.png", "sweep.png"] {
        assert!(straight.join("results").join(png).is_file(), "{png}");
    }
    // A finished experiment's plan has nothing left, the sweep included.
    let plan = ok(experiment(&file).arg("--dry-run").output().unwrap());
    assert!(
        plan.contains("done          sweep 2 targets") && plan.contains("about 0.0 CPU hours"),
        "{plan}"
    );

    // Again in another directory, stopped by Ctrl-C once the first run's first curve point is
    // rolled out and its state carried into the results directory.
    let file = write_experiment(&broken);
    let mut child = experiment(&file)
        .stderr(std::process::Stdio::piped())
        .process_group(0)
        .spawn()
        .unwrap();
    let started = Instant::now();
    let carried = broken.join("results/carried");
    let bc_carry = || -> Option<PathBuf> {
        std::fs::read_dir(&carried)
            .ok()?
            .map(|e| e.unwrap().path())
            // Not a carry still being written (`.<run>.partial-<pid>`).
            .find(|p| {
                let name = p.file_name().unwrap().to_str().unwrap();
                name.starts_with("bc-s0-") && p.join("carry.json").exists()
            })
    };
    loop {
        if bc_carry().is_some() {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before any run was carried"
        );
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "no run carried"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The whole group, as a terminal's Ctrl-C: the experiment and its running stage.
    let status = Command::new("kill")
        .args(["-INT", "--", &format!("-{}", child.id())])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("rerun `dtpipe experiment"), "{stderr}");
    let collected: Vec<PathBuf> = std::fs::read_dir(broken.join("work/collect"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(collected.len(), 2, "{collected:?}");
    let before: Vec<_> = collected.iter().map(|p| mtime(p)).collect();

    // What a fresh checkout of this moment would have: the results directory, with the paused
    // run's state carried (its last checkpoint whole, the curve's choice as weights, the report).
    let carry_dir = bc_carry().expect("carried");
    let carry: Value =
        serde_json::from_str(&std::fs::read_to_string(carry_dir.join("carry.json")).unwrap())
            .unwrap();
    let files: Vec<&String> = carry["files"].as_object().unwrap().keys().collect();
    assert!(
        carry["step"].as_u64().unwrap() >= 600
            && files
                .iter()
                .any(|f| f.ends_with("checkpoints/last.safetensors"))
            && files
                .iter()
                .any(|f| f.ends_with("checkpoints/step-600.safetensors"))
            && files.iter().any(|f| f.starts_with("evals/bc-s0-")),
        "{carry:#}"
    );
    let bytes = |f: &str| carry["files"][f]["bytes"].as_u64().unwrap();
    let (last, kept) = files.iter().fold((0, 0), |(l, k), f| {
        if f.ends_with("last.safetensors") {
            (bytes(f), k)
        } else if f.ends_with("step-600.safetensors") {
            (l, bytes(f))
        } else {
            (l, k)
        }
    });
    assert!(kept * 2 < last, "weights only: {kept} bytes against {last}");
    let fresh = tmp.path().join("fresh");
    std::fs::create_dir_all(fresh.join("results")).unwrap();
    for entry in walk(&broken.join("results")) {
        let target = fresh
            .join("results")
            .join(entry.strip_prefix(broken.join("results")).unwrap());
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &target).unwrap();
    }

    // The table of what is finished, without running anything.
    let report = ok(experiment(&file).arg("--report-only").output().unwrap());
    assert!(!report.contains("run      "), "{report}");
    assert!(!report.contains("nothing finished"), "{report}");
    let partial = results(&broken);
    assert_eq!(partial["complete"], false);
    let md = std::fs::read_to_string(broken.join("results/results.md")).unwrap();
    assert!(
        md.contains("pending") && md.contains("Not every stage is done"),
        "{md}"
    );

    // A run another `dtpipe experiment` holds (between its training segments, say) is left to
    // it: here the paused BC, its carry moved away first, so that a sitting which carried the
    // held run would show. The other runs go on.
    let bc_dir = broken
        .join("work/runs")
        .join(carry_dir.file_name().unwrap());
    let held = dtpipe_core::RunLock::acquire_as(&bc_dir, dtpipe_core::Role::Experiment).unwrap();
    let kept = tmp.path().join("kept-carry");
    std::fs::rename(&carry_dir, &kept).unwrap();
    let beside = ok(experiment(&file).output().unwrap());
    assert!(
        beside.contains("busy     bc-s0-")
            && beside.contains("is being worked on by a `dtpipe experiment` in another process")
            && !beside.contains("train    bc-s0-")
            && beside.contains("run      train    dt-3-s0-")
            && beside.contains("skipped  sweep (it waits for the runs left to another process)")
            && beside.contains("left     1 run(s) to the other process that holds them"),
        "{beside}"
    );
    assert!(!carry_dir.exists(), "a held run was carried");
    drop(held);
    // (The emptied `carried/` went with the sitting's tidying.)
    std::fs::create_dir_all(carry_dir.parent().unwrap()).unwrap();
    std::fs::rename(&kept, &carry_dir).unwrap();

    let rerun = ok(experiment(&file).output().unwrap());
    assert!(
        rerun.contains("done     collect  ph")
            && rerun.contains("done     collect  mg")
            && rerun.contains("done     preprocess ph+mg"),
        "{rerun}"
    );
    assert!(!rerun.contains("run      collect"), "{rerun}");
    let after: Vec<_> = collected.iter().map(|p| mtime(p)).collect();
    assert_eq!(before, after, "collected files were rewritten");

    let b = results(&broken);
    assert_eq!(b["methods"], a["methods"]);
    assert_eq!(b["sweep"], a["sweep"]);
    assert_eq!(b["complete"], true);
    assert!(!carried.exists(), "a finished experiment keeps no carries");

    // The fresh checkout: the data are collected and preprocessed again (to the same bytes),
    // the carried run is restored and continues from its checkpoint, and the results are the
    // straight run's. First two carries it must refuse, before anything is copied.
    let fresh_file = write_experiment(&fresh);
    let fresh_carry = fresh
        .join("results/carried")
        .join(carry_dir.file_name().unwrap());
    let failed = |what: &str| {
        let out = experiment(&fresh_file).output().unwrap();
        let said = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success() && said.contains(what), "{said}");
        assert!(
            said.contains(&fresh_carry.display().to_string()),
            "names the carry: {said}"
        );
        let restored = std::fs::read_dir(fresh.join("work/runs")).is_ok_and(|mut d| {
            d.any(|e| {
                e.unwrap()
                    .file_name()
                    .to_str()
                    .unwrap()
                    .starts_with("bc-s0-")
            })
        });
        assert!(
            !restored,
            "a refused carry left files in the work directory"
        );
    };
    // Its dry run counts the carried run from the carry: training from the carried step, and
    // only the curve point the carry has no report for.
    let plan = ok(experiment(&fresh_file).arg("--dry-run").output().unwrap());
    let carried_at = format!("carried at {}", carry["step"].as_u64().unwrap());
    assert!(
        plan.lines()
            .any(|l| l.contains(&carried_at) && l.contains("--out") && l.contains("bc-s0-"))
            && plan
                .lines()
                .any(|l| l.contains("eval bc-s0-") && l.contains(": 1 of 2 curve points")),
        "{plan}"
    );
    // Refused: a carry made on other data (its manifest's sha256 is not this dataset's) ...
    let carry_json = fresh_carry.join("carry.json");
    let good = std::fs::read_to_string(&carry_json).unwrap();
    let sha = carry["manifest_sha256"].as_str().unwrap();
    std::fs::write(&carry_json, good.replace(sha, &"0".repeat(64))).unwrap();
    failed("the data differ");
    std::fs::write(&carry_json, &good).unwrap();
    // ... and a damaged one (one byte of its last checkpoint changed).
    let last = walk(&fresh_carry)
        .into_iter()
        .find(|p| p.ends_with("checkpoints/last.safetensors"))
        .unwrap();
    let whole = std::fs::read(&last).unwrap();
    let mut damaged = whole.clone();
    let at = damaged.len() - 1;
    damaged[at] ^= 1;
    std::fs::write(&last, &damaged).unwrap();
    failed("the carry is damaged");
    std::fs::write(&last, &whole).unwrap();
    let resumed = ok(experiment(&fresh_file).output().unwrap());
    assert!(
        !resumed.contains("run      collect")
            && resumed.contains("restored bc-s0-")
            && resumed.contains("done     curve    bc-s0-")
            && resumed.contains("finished bc-s0-"),
        "{resumed}"
    );
    let bc_training: Vec<&str> = resumed
        .lines()
        .filter(|l| l.starts_with("run      train    bc-s0-"))
        .collect();
    assert!(
        !bc_training.is_empty() && bc_training.iter().all(|l| l.contains("resumed at step")),
        "{resumed}"
    );
    let f = results(&fresh);
    assert_eq!(f["methods"], a["methods"]);
    // Every run's wall times name the machine that measured them, the carried run's too.
    let here = Value::from(vec![dtpipe_experiment::machine::this_machine()]);
    let machines = f["machines"].as_object().unwrap();
    assert_eq!(
        machines.len(),
        f["wall_s"].as_object().unwrap().len(),
        "{f:#}"
    );
    assert!(machines.values().all(|m| *m == here), "{f:#}");
    assert_eq!(f["sweep"], a["sweep"]);
    assert!(!fresh.join("results/carried").exists());

    // Another action rule over the restored run (what a `runs-of` file does: the same work
    // directory, its own results), after losing a curve checkpoint and its policy as a run
    // restored from a carry does: that step is "not kept", and the curve chooses among the rest.
    let bc_dir = entry_starting_with(&fresh.join("work/runs"), "bc-s0-");
    let bc_name = bc_dir.file_name().unwrap().to_str().unwrap().to_string();
    std::fs::remove_file(bc_dir.join("checkpoints/step-600.safetensors")).unwrap();
    // Its curve report came with the carry, so its policy was never exported here.
    assert!(
        !walk(&fresh.join("work/policies")).iter().any(|p| p
            .to_str()
            .unwrap()
            .ends_with("step600.onnx")
            && p.to_str().unwrap().contains("bc-s0-")),
        "the restored run's step-600 policy was exported"
    );
    let mode_file = fresh.join("tiny-mode.toml");
    std::fs::write(
        &mode_file,
        format!(
            "base = \"tiny.toml\"\nname = \"tiny-mode\"\nwork = \"{}\"\nresults = \"{}\"\n\
             [eval]\nactions = \"mode\"\n",
            fresh.join("work").display(),
            fresh.join("mode/results").display()
        ),
    )
    .unwrap();
    let mode = ok(experiment(&mode_file)
        .args(["--only", "BC"])
        .output()
        .unwrap());
    assert!(
        mode.contains(&format!("not kept curve    {bc_name} step 600"))
            && !mode.contains("run      train"),
        "{mode}"
    );
    let m = results(&fresh.join("mode"));
    let bc = &m["methods"][0]["seeds"][0];
    assert_eq!(bc["not_kept"], serde_json::json!([600]), "{m:#}");
    let steps: Vec<u64> = bc["curve"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [1200], "{m:#}");
    let chosen = bc["finals"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["checkpoint"] == "best rollout")
        .unwrap();
    assert_eq!(chosen["step"], 1200, "{m:#}");
    let md = std::fs::read_to_string(fresh.join("mode/results/results.md")).unwrap();
    assert!(md.contains("| 600 | seed 0 not kept |"), "{md}");

    // A third run finds everything done and changes nothing.
    let third = ok(experiment(&file).output().unwrap());
    assert!(!third.contains("run      "), "{third}");
    let b = results(&broken);

    // A fresh checkout: the work directory is gone, the committed results stay. Nothing is run
    // again and the table is the same.
    std::fs::rename(broken.join("work"), tmp.path().join("gone")).unwrap();
    let fresh = ok(experiment(&file).output().unwrap());
    assert!(
        !fresh.contains("run      ") && fresh.contains("recorded bc-s0-"),
        "{fresh}"
    );
    assert_eq!(results(&broken), b);

    // New rows: only their data is collected again (ph, not mg), the recorded rows stay.
    // `--only` runs one of them; the other (a DT with a weight average) waits.
    let mut text = std::fs::read_to_string(&file).unwrap();
    text.push_str("\n[[method]]\nname = \"BC (PH only)\"\nmethod = \"bc\"\ndata = [\"ph\"]\n");
    std::fs::write(&file, &text).unwrap();
    let plan = ok(experiment(&file).arg("--dry-run").output().unwrap());
    assert!(
        plan.contains("unneeded      dtpipe collect --task lift --tier mg")
            && plan.contains("todo")
            && plan.contains("recorded      dt-3-s0-"),
        "{plan}"
    );
    text.push_str("\n[[method]]\nname = \"DT-3, EMA\"\ncontext = 3\nema-decay = 0.9\n");
    std::fs::write(&file, &text).unwrap();
    let plan = ok(experiment(&file).arg("--dry-run").output().unwrap());
    assert!(
        !plan.contains("unneeded") && plan.contains("--ema-decay 0.9"),
        "{plan}"
    );
    // The plan of an `--only` sitting: the named row and its data, no sweep yet.
    let only = ok(experiment(&file)
        .args(["--dry-run", "--only", "BC (PH only)"])
        .output()
        .unwrap());
    assert!(
        only.contains("skipped       dt-3-ema-s0-")
            && only.contains("todo   0 min  dtpipe train --data")
            && only.contains("unneeded      dtpipe collect --task lift --tier mg")
            && !only.contains("sweep 2 targets"),
        "{only}"
    );
    let unknown = experiment(&file).args(["--only", "DT-4"]).output().unwrap();
    let said = String::from_utf8_lossy(&unknown.stderr);
    assert!(
        !unknown.status.success()
            && said.contains("no such method")
            && said.contains("BC (PH only)"),
        "{said}"
    );
    // `--seed` narrows to training seeds; one no row trains is refused before anything runs.
    let unknown = experiment(&file).args(["--seed", "3"]).output().unwrap();
    let said = String::from_utf8_lossy(&unknown.stderr);
    assert!(
        !unknown.status.success()
            && said
                .contains("--seed 3: no row of the experiment trains that seed (their seeds: 0)"),
        "{said}"
    );
    let grown = ok(experiment(&file)
        .args(["--only", "BC (PH only)"])
        .output()
        .unwrap());
    assert!(
        grown.contains("run      collect  ph")
            && !grown.contains("collect  mg")
            && grown.contains("run      train    bc-ph-only-s0-")
            && grown.contains("skipped  dt-3-ema-s0-")
            && grown.contains("skipped  sweep")
            && !grown.contains("train    dt-3-ema-s0-"),
        "{grown}"
    );
    let c = results(&broken);
    assert_eq!(c["methods"][0], b["methods"][0]);
    assert_eq!(c["methods"][1], b["methods"][1]);
    assert_eq!(c["sweep"], b["sweep"]);
    assert_eq!(c["methods"][2]["selected"]["episodes"], 2, "{c:#}");
    assert_eq!(c["complete"], false);

    // A run another process is training (it holds the run's lock) is left to it: the runner
    // says so, collects nothing for it, trains nothing and carries nothing of it.
    let ema_run = grown
        .split_whitespace()
        .find(|w| w.starts_with("dt-3-ema-s0-"))
        .expect("the averaged DT's run name")
        .to_string();
    let held = dtpipe_core::RunLock::acquire(&broken.join("work/runs").join(&ema_run)).unwrap();
    let plan = ok(experiment(&file).arg("--dry-run").output().unwrap());
    assert!(
        plan.contains(&format!(
            "busy          {ema_run} (being trained by another process (pid {}); left to it)",
            std::process::id()
        )) && plan.contains("unneeded      dtpipe collect --task lift --tier mg")
            && plan.contains("skipped       sweep (it waits for the runs left to another process)"),
        "{plan}"
    );
    let left = ok(experiment(&file).output().unwrap());
    assert!(
        left.contains(&format!(
            "busy     {ema_run} is being trained by another process (pid {})",
            std::process::id()
        )) && left.contains("left     1 run(s) to the other process that holds them")
            && left.contains("skipped  sweep (it waits for the runs left to another process)")
            && !left.contains("run      "),
        "{left}"
    );
    assert!(!broken.join("work/runs").join(&ema_run).exists());
    assert!(!broken.join("results/carried").join(&ema_run).exists());
    assert_eq!(results(&broken), c);
    drop(held);

    // The rest: the averaged DT needs mg again (this work directory is the fresh one), not ph.
    let rest = ok(experiment(&file).output().unwrap());
    assert!(
        rest.contains("run      train    dt-3-ema-s0-")
            && rest.contains("run      collect  mg")
            && !rest.contains("run      collect  ph")
            && !rest.contains("run      train    bc-ph-only"),
        "{rest}"
    );
    let d = results(&broken);
    assert_eq!(d["methods"][2], c["methods"][2]);
    assert_eq!(d["methods"][3]["flags"]["ema-decay"], 0.9, "{d:#}");
    assert_eq!(d["methods"][3]["selected"]["episodes"], 2, "{d:#}");
    assert_eq!(d["complete"], true);

    // A whole table, one row named: the sweep belongs to the best DT, which `--only` did not
    // name, so the sitting leaves it (and that row's data) alone, in its plan and its run.
    let named = ["--only", "BC (PH only)"];
    let plan = ok(experiment(&file)
        .arg("--dry-run")
        .args(named)
        .output()
        .unwrap());
    assert!(
        plan.contains("skipped       sweep of DT-3") && plan.contains("(not named by --only)"),
        "{plan}"
    );
    let alone = ok(experiment(&file).args(named).output().unwrap());
    assert!(
        alone.contains("skipped  sweep of DT-3")
            && alone.contains("(not named by --only)")
            && !alone.contains("run      "),
        "{alone}"
    );
    assert_eq!(results(&broken), d);
}
