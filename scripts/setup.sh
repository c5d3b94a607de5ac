#!/usr/bin/env bash
# One-time, idempotent set-up for dtpipe on Debian 12 (run as root, or with sudo for apt).
#
# Installs, each only when missing:
#   1. system packages: HDF5 (Debian's libhdf5-dev + pkg-config, which the hdf5-metno crate
#      links), gcc, python3-venv;
#   2. the Python virtual environment for the simulator side (python/requirements.txt);
#   3. libtorch 2.13.0 for tch, CPU-only, from PyPI's torch wheel (see README "libtorch");
#   4. the runtime's Python wheel (crates/dtpipe-py, built by maturin), installed into the venv.
#
# Everything downloaded lives under $DTPIPE_CACHE (default ~/.cache/dtpipe) and is linked into
# the repository as .deps/libtorch and .venv, which .cargo/config.toml and dtpipe look for.
# Set DTPIPE_SKIP_LIBTORCH=1, DTPIPE_SKIP_VENV=1 or DTPIPE_SKIP_WHEEL=1 to leave a piece out.
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cache=${DTPIPE_CACHE:-$HOME/.cache/dtpipe}
torch_version=2.13.0
say() { printf '[setup] %s\n' "$*"; }

mkdir -p "$cache" "$repo/.deps"

# --- 1. System packages ------------------------------------------------------------------------
if ! command -v cargo >/dev/null 2>&1; then
  echo "[setup] cargo not found: install Rust >= 1.91 (https://rustup.rs), then run this again" >&2
  exit 1
fi
missing=()
pkg-config --exists hdf5 2>/dev/null || missing+=(libhdf5-dev pkg-config)
command -v gcc >/dev/null 2>&1 || missing+=(gcc)
command -v python3 >/dev/null 2>&1 || missing+=(python3)
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || missing+=(python3-venv)
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]} with apt-get"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
say "HDF5 $(pkg-config --modversion hdf5) (Debian's libhdf5-dev, linked through pkg-config)"

# --- 2. Python virtual environment ---------------------------------------------------------------
req="$repo/python/requirements.txt"
req_hash=$(sha256sum "$req" | cut -c1-16)
venv="$cache/venv-$req_hash"
if [ "${DTPIPE_SKIP_VENV:-0}" = 1 ]; then
  say "Python venv skipped (DTPIPE_SKIP_VENV=1)"
elif [ -f "$venv/.complete" ]; then
  say "Python venv found in $venv"
else
  say "creating the Python venv in $venv (robosuite, mujoco, h5py, pyarrow, ...)"
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q -r "$req"
  "$venv/bin/python" -m pip install -q --no-deps -e "$repo/python"
  say "warming robosuite's numba cache (one-time, ~10 s)"
  MUJOCO_GL=disable "$venv/bin/python" -m dtpipe_sim.warm
  touch "$venv/.complete"
  say "Python venv ready"
fi
[ -d "$venv" ] && ln -sfn "$venv" "$repo/.venv"

# --- 3. libtorch (CPU) -----------------------------------------------------------------------
torch_dir="$cache/libtorch-$torch_version-cpu"
if [ "${DTPIPE_SKIP_LIBTORCH:-0}" = 1 ]; then
  say "libtorch skipped (DTPIPE_SKIP_LIBTORCH=1)"
elif [ -f "$torch_dir/.complete" ]; then
  say "libtorch $torch_version found in $torch_dir"
else
  say "installing libtorch $torch_version (CPU-only, from the PyPI torch wheel) into $torch_dir"
  rm -rf "$torch_dir.partial"
  # Any pip will do for --target; the venv's avoids the system Python's externally-managed guard.
  bootstrap_python=python3
  [ -x "$repo/.venv/bin/python" ] && bootstrap_python="$repo/.venv/bin/python"
  # The two CUDA runtime libraries are needed by libtorch_cpu.so even on CPU; --target puts them
  # under nvidia/ beside torch/, where libtorch_cpu's RPATH already looks.
  "$bootstrap_python" -m pip install -q --no-deps --target "$torch_dir.partial" \
    "torch==$torch_version" nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
  lib="$torch_dir.partial/torch/lib"
  # torch-sys links libtorch_cuda.so whenever it exists: remove the CUDA side.
  rm -f "$lib"/libtorch_cuda*.so "$lib"/libc10_cuda.so "$lib"/libcaffe2_nvrtc.so "$lib"/libnvrtc*.so*
  # The wheel's libtorch.so needs libtorch_cuda.so; replace it by a shim that links only the CPU side.
  rm -f "$lib/libtorch.so"
  echo 'void dtpipe_libtorch_cpu_shim(void) {}' >"$torch_dir.partial/shim.c"
  gcc -shared -fPIC -o "$lib/libtorch.so" "$torch_dir.partial/shim.c" \
    -Wl,--no-as-needed -L"$lib" -ltorch_cpu -lc10 -Wl,-rpath,'$ORIGIN'
  rm -f "$torch_dir.partial/shim.c"
  touch "$torch_dir.partial/.complete"
  rm -rf "$torch_dir"
  mv "$torch_dir.partial" "$torch_dir"
  say "libtorch installed ($(du -sh "$torch_dir" | cut -f1))"
fi
[ -d "$torch_dir/torch" ] && ln -sfn "$torch_dir/torch" "$repo/.deps/libtorch"

# --- 4. The runtime's Python wheel ------------------------------------------------------------
# Built once per source state of the crates it compiles (kept in $cache/wheel-<hash>, linked as
# .deps/wheels), installed into the venv when the venv lacks that build.
if [ "${DTPIPE_SKIP_WHEEL:-0}" = 1 ] || [ "${DTPIPE_SKIP_VENV:-0}" = 1 ]; then
  say "runtime wheel skipped"
else
  wheel_hash=$(cd "$repo" && find Cargo.toml Cargo.lock crates/dtpipe-py crates/dtpipe-runtime \
      crates/dtpipe-core -type f ! -path '*/target/*' | LC_ALL=C sort | xargs sha256sum \
      | sha256sum | cut -c1-16)
  wheels="$cache/wheel-$wheel_hash"
  if [ -f "$wheels/.complete" ]; then
    say "runtime wheel found in $wheels"
  else
    say "building the runtime's Python wheel (maturin, release; a few minutes once)"
    rm -rf "$wheels.partial"
    (cd "$repo" && "$repo/.venv/bin/maturin" build --release --quiet \
        -m crates/dtpipe-py/Cargo.toml -i "$repo/.venv/bin/python" --out "$wheels.partial")
    touch "$wheels.partial/.complete"
    rm -rf "$wheels"
    mv "$wheels.partial" "$wheels"
  fi
  ln -sfn "$wheels" "$repo/.deps/wheels"
  if [ ! -f "$venv/.wheel-$wheel_hash" ]; then
    "$repo/.venv/bin/python" -m pip install -q --no-deps --force-reinstall "$wheels"/dtpipe_runtime-*.whl
    rm -f "$venv"/.wheel-*
    touch "$venv/.wheel-$wheel_hash"
    say "runtime wheel installed into the venv"
  fi
fi

say "done"
