"""Forward-pass latency of exported dtpipe policies in onnxruntime (CPU), the reference for the
tract runtime's `act` latency (`cargo bench -p dtpipe-runtime --bench latency`).

Each model runs on full windows (seq = K, nothing padded: an episode past its first K steps) with
random observations, previous actions in [-1, 1] and returns-to-go around 100, the inputs the
runtime builds for `act` / `act_batch`. One timed call is one `session.run` of the outputs a
step needs: the act outputs (`*_last`, policy format 3), or every output of a format 2 file.

    python ort_latency.py MODEL.onnx [MODEL.onnx ...] [--batch 1 8] [--threads 1 2]
        [--iters 200] [--warmup 20] [--json]

`--json` prints one object per (model, batch, threads): `framework`, `model` (file stem),
`context`, `batch`, `threads`, `ms` (median), `ms_min`, `ms_p90`, `iters`, `ort_version`,
`loadavg_1m_before`. Sessions use the CPU provider, all graph optimizations, sequential
execution, and `threads` intra-op threads (inter-op 1).
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def session(path, threads):
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Threads spin between calls by default; a policy step in a rollout loop waits on the
    # simulator in between, so do not let them spin (tract does not spin either).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def feeds(sess, batch, rng):
    meta = sess.get_modelmeta().custom_metadata_map
    s, a, k = int(meta["dtpipe.obs_dim"]), int(meta["dtpipe.action_dim"]), int(meta["dtpipe.context"])
    return k, {
        "obs": rng.standard_normal((batch, k, s), dtype=np.float32),
        "prev_action": rng.uniform(-1, 1, (batch, k, a)).astype(np.float32),
        "rtg": (100 + 10 * rng.standard_normal((batch, k, 1))).astype(np.float32),
        "pad_mask": np.zeros((batch, k), dtype=bool),
    }


def bench(path, batch, threads, iters, warmup):
    sess = session(path, threads)
    rng = np.random.default_rng(0)
    k, inputs = feeds(sess, batch, rng)
    wanted = [o.name for o in sess.get_outputs() if o.name.endswith("_last")] or None
    for _ in range(warmup):
        sess.run(wanted, inputs)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        sess.run(wanted, inputs)
        times.append(time.perf_counter() - t0)
    times = np.array(times) * 1e3
    return k, float(np.median(times)), float(times.min()), float(np.percentile(times, 90))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    p.add_argument("--threads", type=int, nargs="+", default=[1])
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if not args.json:
        print("| model | K | batch | threads | ms (median) | ms (min) | ms (p90) |")
        print("|---|---:|---:|---:|---:|---:|---:|")
    for path in args.models:
        for threads in args.threads:
            for batch in args.batch:
                load = os.getloadavg()[0]
                k, med, lo, p90 = bench(path, batch, threads, args.iters, args.warmup)
                if args.json:
                    print(json.dumps({
                        "framework": "onnxruntime", "model": path.stem, "context": k,
                        "batch": batch, "threads": threads, "ms": round(med, 4),
                        "ms_min": round(lo, 4), "ms_p90": round(p90, 4), "iters": args.iters,
                        "ort_version": ort.__version__, "loadavg_1m_before": load,
                    }), flush=True)
                else:
                    print(f"| {path.stem} | {k} | {batch} | {threads} | {med:.3f} | {lo:.3f} | {p90:.3f} |",
                          flush=True)


if __name__ == "__main__":
    main()
