#!/usr/bin/env bash
# The whole test suite: set-up (idempotent), the Rust workspace's tests, then the Python-side tests
# (pyarrow reads our Parquet, the manifest validates against its schema, robosuite worker checks).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

bash scripts/setup.sh
echo "== cargo test"
cargo test --workspace --all-targets
echo "== pytest"
# `cargo test` above built the binary (the integration tests run it); a separate `cargo build`
# would resolve features without the dev-dependencies and rebuild half the tree.
[ -x target/debug/dtpipe ] || cargo build --bin dtpipe
DTPIPE_BIN="$repo/target/debug/dtpipe" MUJOCO_GL=disable .venv/bin/python -m pytest python/tests -q
