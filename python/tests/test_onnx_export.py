"""The exported ONNX policy as other tools see it: `onnx.checker` (full check, with shape
inference) accepts it, and onnxruntime computes the same outputs as tract and tch on the export's
own check inputs (`dtpipe export-onnx --check-file`), padded windows and shorter windows included.

onnx and onnxruntime are in requirements.txt, so the set-up installs them: a missing one is a
failed import, not a skip."""

import json

import numpy as np
import pytest

import onnx
import onnxruntime as ort

from dtpipe_cli import dtpipe
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("onnx")
    dtpipe("synth", "--tier", "ph", "--demos", 6, "--seed", 2, "--output", tmp / "ph.hdf5")
    dtpipe("preprocess", "--input", tmp / "ph.hdf5", "--output", tmp / "data", "--context", "1,4")
    out = {}
    for name, method, k, head in [("dt", "dt", 4, "gmm"), ("bc", "bc", 1, "gaussian"), ("det", "dt", 4, "deterministic")]:
        run = tmp / f"run-{name}"
        dtpipe(
            "train", "--data", tmp / "data", "--out", run, "--method", method, "--context", k,
            "--preset", "tiny", "--head", head, "--steps", 10, "--batch", 16, "--warmup-steps", 2,
            "--eval-every", 10, "--checkpoint-every", 10, "--threads", 1,
        )
        for opset in (17, 20):
            policy = tmp / f"{name}-{opset}.onnx"
            check = tmp / f"{name}-{opset}.json"
            dtpipe("export-onnx", "--run", run, "--checkpoint", "last", "--output", policy,
                   "--opset", opset, "--check-file", check)
            out[(name, opset)] = (policy, json.loads(check.read_text()))
    return out


KEYS = [("dt", 17), ("dt", 20), ("bc", 17), ("det", 17), ("det", 20)]


@pytest.mark.parametrize("key", KEYS, ids=[f"{n}-opset{o}" for n, o in KEYS])
def test_onnx_checker_accepts_the_policy(exported, key):
    path, _ = exported[key]
    onnx.checker.check_model(str(path), full_check=True)
    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props}
    assert props["dtpipe.format"] == "dtpipe-policy"
    assert props["dtpipe.opset"] == str(key[1])
    assert len(json.loads(props["dtpipe.target_returns"])) == 101
    assert [i.name for i in model.graph.input] == ["obs", "prev_action", "rtg", "pad_mask"]
    dims = [d.dim_param or d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims[:2] == ["batch", "seq"]


@pytest.mark.parametrize("key", KEYS, ids=[f"{n}-opset{o}" for n, o in KEYS])
def test_onnxruntime_matches_tract_and_tch(exported, key):
    path, check = exported[key]
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    s, a = int(meta["dtpipe.obs_dim"]), int(meta["dtpipe.action_dim"])
    assert check["cases"], "the check file has no cases"
    for case in check["cases"]:
        b, l = case["batch"], case["seq"]
        feeds = {
            "obs": np.asarray(case["obs"], np.float32).reshape(b, l, s),
            "prev_action": np.asarray(case["prev_action"], np.float32).reshape(b, l, a),
            "rtg": np.asarray(case["rtg"], np.float32).reshape(b, l, 1),
            "pad_mask": np.asarray(case["pad_mask"], bool).reshape(b, l),
        }
        got = dict(zip(names, session.run(names, feeds)))
        for name in names:
            for ref in ("tch", "tract"):
                want = np.asarray(case[ref][name]["data"], np.float32).reshape(case[ref][name]["shape"])
                assert got[name].shape == want.shape, (name, ref)
                rel = np.abs(got[name] - want) / np.maximum(1.0, np.abs(want))
                assert rel.max() <= TOLERANCE, f"{name} vs {ref} (seq {l}): {rel.max():.2e}"
