"""`make bench-gpu` in its CPU form (SMALL=1 / --small), so that the GPU check cannot rot before a GPU is lent."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_small_gpu_check_runs_every_step_on_the_cpu_and_ends_with_one_summary_line(tmp_path):
    """~20 s of CPU time: 3 model tests through the device fixture, bench's timings on a tiny model, one demo
    generated and 4 training steps with validation. --no-install: a test never installs anything."""
    env = {**os.environ, "PYTHON": sys.executable, "TAXPOSE_TEST_DEVICE": ""}
    r = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--small", "--no-install", "--device", "cpu",
                        "--json", str(tmp_path / "gpu.json"), "--out", str(tmp_path / "work")],
                       capture_output=True, text=True, timeout=300, env=env)
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.fullmatch(r"bench-gpu: device=cpu\(not a GPU figure\) tests=3/3 train_step_s=[\d.]+\((fp32|bf16)\) "
                        r"infer_ms=[\d.]+ mug_place=4steps s_per_step=[\d.]+ val_rot_err_deg=[\d.]+ "
                        r"val_trans_err_m=[\d.]+ total_s=\d+ ok", lines[-1]), lines[-1]
    result = json.loads((tmp_path / "gpu.json").read_text())
    assert result["ok"] and result["small"] and result["tests"] == {**result["tests"], "passed": 3, "total": 3}
    for p in ("fp32", "bf16"):
        assert result["timing"][p]["train_step_s"] > 0 and result["timing"][p]["infer_ms"] > 0
    assert result["train"]["steps"] == 4 and (tmp_path / "work" / "run" / "model.pt").exists()


def test_gpu_check_asked_for_cuda_without_one_gives_one_line_and_exit_2():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    r = subprocess.run([sys.executable, "-m", "taxpose_cli.gpu_check", "--device", "cuda"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "cuda" in r.stderr, r.stderr


def test_make_bench_gpu_runs_the_script_and_small_selects_the_cpu_form():
    if shutil.which("make") is None:
        pytest.fail("GNU make is required")
    dry = lambda *a: subprocess.run(["make", "-n", "-C", str(ROOT), "bench-gpu", *a], capture_output=True,  # noqa: E731
                                    text=True, check=True).stdout
    assert "scripts/gpu_check.sh" in dry() and "--small" not in dry()
    assert "scripts/gpu_check.sh --small" in dry("SMALL=1")
