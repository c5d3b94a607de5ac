#!/usr/bin/env bash
# Idempotent set-up of the bench-only Python venv with PyTorch 2.13.0 (CPU use), for
# python/bench/torch_train_step.py. Prints the venv's python path on stdout (progress on stderr):
#
#   py=$(scripts/setup_bench_torch.sh) && "$py" python/bench/torch_train_step.py
#
# Kept apart from the project venv (.venv, python/requirements.txt), which is for robosuite and
# must not get torch, and from the libtorch copy of scripts/setup.sh, whose CUDA side is removed
# so Python cannot import it.
#
# Why not plain `pip install torch==2.13.0`: PyPI's Linux wheel is the CUDA 13 build, and its
# requirements pull the whole CUDA stack (cuda-toolkit[...], cudnn, cusparselt, nccl, nvshmem,
# triton, cuda-bindings); PyTorch's own CPU index is not reachable here. So torch goes in with
# --no-deps, plus only the nvidia wheels whose libraries torch/lib/*.so need, directly or
# transitively, as DT_NEEDED (readelf -d):
#   libtorch_cpu.so       -> libcudart, libcupti
#   libtorch_python.so    -> libtorch_cuda, libc10_cuda, libcudnn, libcufile, libnccl
#   libtorch_cuda.so      -> libtorch_nvshmem (-> libnvshmem_host), libcusparse (-> libnvJitLink),
#                            libcufft, libcufile, libcusparseLt, libnccl, libcurand, libcublas,
#                            libcublasLt, libcudnn, libnvrtc
# That is most of the stack: the loader fails on any missing DT_NEEDED library, and Python loads
# torch._C with RTLD_NOW, so empty stub libraries would not do either. Left out: nvidia-cusolver
# (only libtorch_cuda_linalg.so uses it, and that is dlopen'ed on first GPU linalg call),
# nvidia-nvtx, triton and cuda-bindings (Python packages imported only by GPU or torch.compile
# paths) and the cuda-toolkit meta package. Versions are the ones torch 2.13.0 pins (through
# cuda-toolkit==13.0.3). pip reports the left-out requirements as conflicts; that is expected.
# Result: 3.8 GB on disk (torch 1.2 GB, nvidia 2.5 GB), about 75 s to download and install;
# `import torch` works without a GPU or libcuda (torch.cuda.is_available() is False).
set -euo pipefail

torch_version=2.13.0
cache=${DTPIPE_CACHE:-$HOME/.cache/dtpipe}
venv="$cache/bench-torch-$torch_version"
say() { printf '[setup-bench-torch] %s\n' "$*" >&2; }

if [ -f "$venv/.complete" ]; then
  say "found $venv"
else
  say "creating $venv (torch $torch_version, CUDA build used on CPU; several minutes)"
  mkdir -p "$cache"
  rm -rf "$venv"
  python3 -m venv "$venv"
  pip=("$venv/bin/python" -m pip install -q --disable-pip-version-check)
  # torch's own pure-Python requirements, and numpy for the bench.
  "${pip[@]}" filelock 'typing-extensions>=4.10.0' 'setuptools>=77.0.3' 'sympy>=1.13.3' \
    'networkx>=2.5.1' jinja2 'fsspec>=0.8.5' 'numpy>=1.26,<3'
  log="$venv/pip-torch.log"
  if ! "${pip[@]}" --no-deps "torch==$torch_version" \
    nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 nvidia-cuda-nvrtc==13.0.88 \
    nvidia-cublas==13.1.1.3 nvidia-cufft==12.0.0.61 nvidia-curand==10.4.0.35 \
    nvidia-cusparse==12.6.3.3 nvidia-nvjitlink==13.0.88 nvidia-cufile==1.15.1.6 \
    nvidia-cudnn-cu13==9.20.0.48 nvidia-cusparselt-cu13==0.8.1 nvidia-nccl-cu13==2.29.7 \
    nvidia-nvshmem-cu13==3.4.5 >"$log" 2>&1; then
    cat "$log" >&2
    exit 1
  fi
  # The left-out requirements show up as resolver conflicts: expected, so not repeated.
  grep -v -e 'requires cuda-toolkit' -e 'requires triton' -e 'requires cuda-bindings' \
    -e 'dependency resolver does not currently' "$log" >&2 || true
  rm -f "$log"
  "$venv/bin/python" -c 'import torch, numpy; torch.ones(2).sum().item()' >&2
  touch "$venv/.complete"
  say "ready ($(du -sh "$venv" | cut -f1))"
fi
echo "$venv/bin/python"
