"""dtpipe's files as other tools see them: pyarrow reads the Parquet tables, the manifest
validates against its JSON Schema, h5py sees robomimic's layout, and a file written the way
robomimic's own scripts write (h5py, gzip, bytes masks) goes through `dtpipe preprocess`."""

import hashlib
import json

import h5py
import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from dtpipe_cli import REPO, dtpipe


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("interop")
    for tier, n in [("ph", 6), ("mh", 12), ("mg", 9)]:
        dtpipe("synth", "--tier", tier, "--demos", n, "--seed", 4, "--output", tmp / f"{tier}.hdf5")
    out = tmp / "lift-all"
    dtpipe(
        "preprocess", "--input", tmp / "ph.hdf5", "--input", tmp / "mh.hdf5", "--input", tmp / "mg.hdf5",
        "--output", out, "--context", "1,3,10", "--shard-rows", "500",
    )
    return tmp, out, json.loads((out / "manifest.json").read_text())


def test_manifest_validates_against_its_schema(dataset):
    _, _, manifest = dataset
    schema = json.loads((REPO / "schemas" / "manifest.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(manifest, schema)
    broken = dict(manifest, obs_dim="nineteen")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, schema)


def test_pyarrow_reads_steps_as_a_hive_dataset(dataset):
    _, out, manifest = dataset
    table = ds.dataset(out / "steps", format="parquet", partitioning="hive").to_table()
    assert table.num_rows == manifest["counts"]["steps"]
    sources = table.column("source").to_pylist()
    for tag, counts in manifest["counts_per_source"].items():
        assert sources.count(tag) == counts["steps"]
    assert table.schema.field("obs").type == pa.list_(pa.field("item", pa.float32(), nullable=False), manifest["obs_dim"])
    # Training returns (RTG at t = 0 of the episodes the manifest does not hold out) span the
    # manifest's p0..p100.
    rtg = table.column("rtg").to_numpy()
    t = table.column("t").to_numpy()
    held_out = {(e["source"], e["episode"]) for e in manifest["split"]["held_out"]}
    episodes = zip(sources, table.column("episode").to_pylist())
    train = np.array([key not in held_out for key in episodes])
    returns = rtg[(t == 0) & train]
    percentiles = manifest["returns"]["overall"]["percentiles"]
    assert len(returns) == manifest["returns"]["overall"]["episodes"]
    assert returns.min() == percentiles[0] and returns.max() == percentiles[100]


def test_pyarrow_reads_windows_per_context_length(dataset):
    _, out, manifest = dataset
    d = manifest["token_dim"]
    for entry in manifest["windows"]:
        k = entry["k"]
        table = pq.read_table(out / "windows" / f"k={k}")
        assert table.num_rows == entry["rows"] == manifest["counts"]["steps"]
        tokens = np.asarray(table.column("tokens").combine_chunks().flatten()).reshape(-1, k, d)
        pad = np.asarray(table.column("pad_mask").combine_chunks().flatten()).reshape(-1, k)
        assert not pad[:, 0].any(), "the first token of a window is never padding"
        # Under the default token rule (`episode`) a window that starts an episode has a zero
        # first previous action; later windows carry the action before them (zero only where
        # that action was, e.g. a pause).
        assert manifest["prev_action"] == "episode"
        s, a = manifest["obs_dim"], manifest["action_dim"]
        starts = np.asarray(table.column("t").to_numpy()) == 0
        first = tokens[:, 0, s : s + a]
        assert np.all(first[starts] == 0)
        assert np.mean(np.abs(first[~starts]).sum(axis=1) > 0) > 0.5
        for shard in entry["shards"]:
            data = (out / shard["path"]).read_bytes()
            assert len(data) == shard["bytes"]
            assert hashlib.sha256(data).hexdigest() == shard["sha256"]
            meta = pq.ParquetFile(out / shard["path"]).metadata
            col = [meta.row_group(0).column(i) for i in range(meta.num_columns)]
            tokens_col = next(c for c in col if c.path_in_schema == "tokens.list.item")
            assert "BYTE_STREAM_SPLIT" in tokens_col.encodings
            assert tokens_col.compression == "ZSTD"


def test_synthetic_files_have_robomimics_layout(dataset):
    tmp, _, _ = dataset
    with h5py.File(tmp / "mh.hdf5", "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert {"env_name", "env_version", "type", "env_kwargs"} <= env_args.keys()
        demos = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        assert int(data.attrs["total"]) == sum(int(data[d].attrs["num_samples"]) for d in demos)
        demo = data[demos[0]]
        n = demo.attrs["num_samples"]
        assert isinstance(demo.attrs["model_file"], str)
        assert demo["actions"].shape == (n, 7) and demo["actions"].dtype == np.float64
        assert demo["rewards"].shape == (n,) and demo["dones"].dtype == np.int64
        assert demo["dones"][-1] == 1
        for key in ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]:
            assert demo["obs"][key].shape[0] == n == demo["next_obs"][key].shape[0]
        masks = {k: [x.decode() for x in f["mask"][k][:]] for k in f["mask"]}
        assert sorted(masks["train"] + masks["valid"], key=lambda n: int(n.split("_")[1])) == demos
        assert set(masks["better"]) | set(masks["okay"]) | set(masks["worse"]) == set(demos)


def write_like_robomimic(path, rng):
    """A file written the way robomimic's conversion scripts write theirs."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        names = []
        for i in range(3):
            n = 20 + i
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco/>"
            g.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
            rewards = np.zeros(n)
            rewards[-3:] = 1.0
            g.create_dataset("rewards", data=rewards)
            dones = np.zeros(n, dtype=np.int64)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            g.create_dataset("states", data=rng.normal(size=(n, 32)))
            for key, dim in [("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("object", 10)]:
                g.create_dataset(f"obs/{key}", data=rng.normal(size=(n, dim)), compression="gzip")
                g.create_dataset(f"next_obs/{key}", data=rng.normal(size=(n, dim)), compression="gzip")
            total += n
            names.append(f"demo_{i}")
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "env_version": "1.5.2", "type": 1, "env_kwargs": {}})
        f.create_dataset("mask/train", data=np.array(names[:2], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(names[2:], dtype="S"))


def test_a_file_written_like_robomimics_preprocesses(tmp_path):
    src = tmp_path / "low_dim_v15.hdf5"
    write_like_robomimic(src, np.random.default_rng(0))
    out = tmp_path / "ds"
    dtpipe("preprocess", "--input", src, "--output", out, "--context", "1,3")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["episodes"] == 3
    assert manifest["counts"]["successful_episodes"] == 3
    assert manifest["split"]["valid_episodes"] == 1
    assert manifest["inputs"][0]["env_args"]["env_name"] == "Lift"
    table = ds.dataset(out / "steps", format="parquet", partitioning="hive").to_table()
    with h5py.File(src, "r") as f:
        expected = f["data/demo_1/obs/object"][:].astype(np.float32)
    rows = table.filter(pa.compute.equal(table.column("episode"), "demo_1"))
    obs = np.asarray(rows.column("obs").combine_chunks().flatten()).reshape(-1, 19)
    offset = next(k["offset"] for k in manifest["obs_keys"] if k["name"] == "object")
    assert np.array_equal(obs[:, offset : offset + 10], expected)
    # Semi-sparse: the first success of demo_1 (21 steps, success from step 19, 1-based) is 500 - 19.
    assert rows.column("rtg").to_pylist()[0] == 481.0
