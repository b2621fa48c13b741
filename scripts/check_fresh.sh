#!/usr/bin/env bash
# The fresh-machine check (`make check-fresh`; CI runs it): what a new user does, in throw-away folders.
#  1. clone this repository (its committed HEAD) and make a fresh virtual environment;
#  2. `make demo` there (it installs everything, the system package included, then runs the main job);
#  3. `taxpose predict` on PLY, PCD and XYZ files this script writes, and a two-step `taxpose train`;
#  4. build the wheel, install it into a second fresh environment, and from a folder outside the clone
#     run `taxpose eval ndf --trials 1` and `taxpose predict --task ndf.mug_place` on the shipped models.
# Prints one line per stage and `check-fresh: ok` at the end; any failure stops it with a non-zero exit.
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/taxpose-fresh.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
stage() { echo "check-fresh: $*" >&2; }
export PIP_DISABLE_PIP_VERSION_CHECK=1 OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
unset TAXPOSE_MODELS PYTHONPATH

stage "clone into $WORK/clone"
git clone -q "$REPO" "$WORK/clone"
"$PYTHON" -m venv "$WORK/env"
ENV_PATH="$WORK/env/bin:$PATH"

stage "make demo (fresh venv)"
( cd "$WORK/clone" && PATH="$ENV_PATH" make demo PYTHON="$WORK/env/bin/python" ) > "$WORK/demo.log" 2>&1 \
    || { tail -40 "$WORK/demo.log" >&2; exit 1; }
grep -q '"protocol"\|"overall"\|"grasp"' "$WORK/clone/runs/demo/results.json"

stage "predict on PLY, PCD and XYZ files"
( cd "$WORK/clone" && PATH="$ENV_PATH" python - <<'PY'
import h5py
from taxpose_cli.cloud_io import write_cloud
with h5py.File("runs/demo/mug_place.h5") as f:
    demo = f["demos"]["000000"]
    action, anchor = demo["action_points"][()], demo["anchor_points"][()]
for ext in ("ply", "pcd", "xyz"):
    write_cloud(f"runs/fresh_action.{ext}", action)
    write_cloud(f"runs/fresh_anchor.{ext}", anchor)
PY
)
for ext in ply pcd xyz; do
    ( cd "$WORK/clone" && PATH="$ENV_PATH" taxpose predict "runs/fresh_action.$ext" "runs/fresh_anchor.$ext" \
        --task ndf.mug_place -o "runs/pose_$ext.json" )
    test -s "$WORK/clone/runs/pose_$ext.json"
done

stage "a two-step train on the demo's file"
( cd "$WORK/clone" && PATH="$ENV_PATH" taxpose train runs/demo/mug_place.h5 -o runs/fresh_train \
    --set train.steps=2 --set train.batch_size=2 --set sample.num_points=128 --set model.emb_dims=32 \
    --set model.ff_dims=64 --set train.checkpoint_every=1 ) > "$WORK/train.log" 2>&1 \
    || { tail -20 "$WORK/train.log" >&2; exit 1; }
test -s "$WORK/clone/runs/fresh_train/model.pt"

stage "build the wheel, install it into a second fresh venv"
( cd "$WORK/clone" && "$WORK/env/bin/python" -m pip wheel -q --no-deps -w "$WORK/wheels" . ) > "$WORK/wheel.log" 2>&1 \
    || { tail -20 "$WORK/wheel.log" >&2; exit 1; }
"$PYTHON" -m venv "$WORK/env2"
( "$WORK/env2/bin/python" -m pip install -q torch==2.13.0 \
  && "$WORK/env2/bin/python" -m pip install -q "$WORK"/wheels/taxpose-*.whl ) > "$WORK/wheel_install.log" 2>&1 \
    || { tail -20 "$WORK/wheel_install.log" >&2; exit 1; }

stage "the wheel's shipped models, from a folder outside the clone"
mkdir -p "$WORK/outside"
cp "$WORK/clone/runs/fresh_action.ply" "$WORK/clone/runs/fresh_anchor.ply" "$WORK/outside/"
( cd "$WORK/outside" && PATH="$WORK/env2/bin:$PATH" taxpose eval ndf --object mug --pose upright --trials 1 -o results.json \
  && PATH="$WORK/env2/bin:$PATH" taxpose predict fresh_action.ply fresh_anchor.ply --task ndf.mug_place -o pose.json ) \
    > "$WORK/outside.log" 2>&1 || { tail -20 "$WORK/outside.log" >&2; exit 1; }
test -s "$WORK/outside/results.json" && test -s "$WORK/outside/pose.json"
case "$("$WORK/env2/bin/python" -c 'import taxpose_models; print(taxpose_models.__file__)')" in
    "$WORK/env2/"*) ;;
    *) echo "check-fresh: the wheel's models are not in its own environment" >&2; exit 1 ;;
esac
echo "check-fresh: ok"
