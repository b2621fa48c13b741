#!/usr/bin/env bash
# `make bench-gpu`: on a bare GPU machine, install what is missing, then run `python -m taxpose_cli.gpu_check`
# (the model tests on cuda, bench's training-step and prediction timings, mug place trained for 500 steps;
# one summary line last). Arguments go to gpu_check (--small: the CI form for a CPU), except --no-install
# (check only: a missing package is an error, nothing is installed).
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
install=1
args=()
for a in "$@"; do
    if [ "$a" = "--no-install" ]; then install=0; else args+=("$a"); fi
done
has() { "$PY" -c "import $1" >/dev/null 2>&1; }
missing=()
for m in torch numpy h5py typer rich pytest pybullet open3d; do has "$m" || missing+=("$m"); done
if [ ${#missing[@]} -gt 0 ]; then
    if [ $install = 0 ]; then
        echo "bench-gpu: missing ${missing[*]} (--no-install) FAILED"; exit 2
    fi
    # PyPI's Linux torch wheel is the CUDA build (the README's `pip install torch==2.13.0` index is CPU-only)
    has torch || "$PY" -m pip install -q torch || echo "gpu_check.sh: pip install torch failed" >&2
    "$PY" -m pip install -q -e ".[test]" || echo "gpu_check.sh: pip install -e .[test] failed" >&2
fi
if command -v nvidia-smi >/dev/null 2>&1 && ! "$PY" -c "import torch, sys; sys.exit(not torch.cuda.is_available())" 2>/dev/null; then
    echo "gpu_check.sh: nvidia-smi sees a GPU but torch.cuda.is_available() is False:" \
         "$("$PY" -c 'import torch; print("torch", torch.__version__, "CUDA build", torch.version.cuda)' 2>&1)" >&2
    if [ $install = 1 ]; then
        "$PY" -m pip install -q --force-reinstall torch || echo "gpu_check.sh: reinstalling torch failed" >&2
    fi
fi
exec "$PY" -m taxpose_cli.gpu_check "${args[@]+"${args[@]}"}"
