"""The GPU check of `make bench-gpu` (scripts/gpu_check.sh installs what is missing, then runs this):
``python -m taxpose_cli.gpu_check [--small] [--device auto|cuda|cpu]``.

In order, each step timed, within ~10 minutes on one H100/H200:

1. the device: torch's version, ``torch.cuda.is_available()``, the card;
2. the model tests (tests/test_model.py) on that device (TAXPOSE_TEST_DEVICE, honoured by the ``device``
   fixture of tests/conftest.py);
3. a training step and a prediction timed as ``make bench`` times them (its pairs: 1024 points, batch 8;
   fp32 and bf16; medians, the precisions taking turns; CUDA synchronised around each call);
4. mug place trained for ``--steps`` (500) steps from the shipped demos' generator (10 demos, seed 0;
   validation on 8 unseen test mugs, seed 1; the README's NDF budget settings, from scratch): seconds per
   step and the validation errors (``--small``: one demo, validated on itself).

The last line is the summary: ``bench-gpu: device=… tests=passed/total train_step_s=… infer_ms=…
mug_place=…steps s_per_step=… val_rot_err_deg=… val_trans_err_m=… total_s=…``; exit 0 only when every
step ran and every test passed. ``--small`` is the CI form for a CPU (a few model tests, 128 points, a tiny
model, 1 demo each, 4 steps: well under a minute): it keeps the script from rotting; its figures are not
GPU figures.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NDF_SET = ["sample.num_points=512", "train.checkpoint_every=100", "train.val_every=250", "train.val_samples=16"]
TINY_SET = ["model.emb_dims=32", "model.ff_dims=64", "model.k=8", "sample.num_points=96", "train.batch_size=2",
            "train.val_samples=2", "train.log_every=1", "train.val_every=4", "train.checkpoint_every=4"]
SMALL_TESTS = "test_translation_equivariance and cfg0 or test_outputs_shapes or test_goal_conditioning"


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_tests(device, small: bool, timeout: float) -> tuple[int, int, str]:
    """(passed, total, last line) of the model tests on ``device``."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_model.py")]
    if small:
        cmd += ["-k", SMALL_TESTS]
    env = {**os.environ, "TAXPOSE_TEST_DEVICE": str(device)}
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout)
    except subprocess.TimeoutExpired:
        return 0, -1, f"timed out after {timeout:.0f} s"
    tail = (r.stdout.strip().splitlines() or [""])[-1]
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|error|errors)", tail)}
    passed = counts.get("passed", 0)
    total = passed + counts.get("failed", 0) + counts.get("error", 0) + counts.get("errors", 0)
    return passed, total if total else -1, tail


def time_model(device, small: bool, repeats: int) -> dict:
    """Median training-step seconds and prediction milliseconds per precision, as ``make bench`` measures
    them (bench's pairs and model; fused Adam; the prediction model prepared as ``taxpose predict`` does)."""
    import torch

    from taxpose_cli.bench import interleaved_times, make_pairs
    from taxpose_cli.losses import LossConfig, taxpose_loss
    from taxpose_cli.model.taxpose import ModelConfig, TAXPose, precision_context, prepare_for_inference

    points, batch = (128, 2) if small else (1024, 8)
    cfg = ModelConfig(emb_dims=32, ff_dims=64, k=8) if small else ModelConfig()
    P_a, P_b, T_gt = (x.to(device) for x in make_pairs(batch, points))
    precs = ("fp32", "bf16")
    steps, preds = {}, {}
    for p in precs:
        torch.manual_seed(0)
        model = TAXPose(cfg).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)

        def step(model=model, opt=opt, p=p):
            model.train()
            with precision_context(device, p):
                loss = taxpose_loss(model(P_a, P_b), T_gt, P_a, P_b, LossConfig()).total
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)

        steps[p] = step
        ready = prepare_for_inference(TAXPose(cfg).to(device).eval(), p)

        def predict(m=ready, p=p):
            with torch.inference_mode(), precision_context(device, p):
                return m(P_a[:1], P_b[:1]).T_ab.float()

        preds[p] = predict

    def timed(fns: dict, warmup: int, runs: int) -> dict:
        times = interleaved_times(fns, warmup, runs, sync=lambda: _sync(device))
        return {k: statistics.median(v) for k, v in times.items()}

    train = timed(steps, 2, repeats)
    infer = timed(preds, 3, max(20, repeats) if not small else 5)
    return {p: {"train_step_s": train[p], "infer_ms": infer[p] * 1e3} for p in precs}


def taxpose(*args, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "taxpose_cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def train_mug_place(device, small: bool, steps: int, out: Path, timeout: float) -> dict:
    """Demos from the generator, a training run of ``steps`` steps; its s/step and last validation."""
    data, val, run = out / "mug_place.h5", out / "mug_place_val.h5", out / "run"
    sets = [(data, ["-n", 10, "--seed", 0]), (val, ["--split", "test", "-n", 8, "--seed", 1])]
    if small:  # one demo, validated on itself: the pipeline runs, its figures mean nothing
        data = val = out / "mug_place_small.h5"
        sets = [(data, ["-n", 1, "--seed", 0])]
    t0 = time.perf_counter()
    for path, extra in sets:
        if not path.exists():
            r = taxpose("data", "generate", "ndf", "--object", "mug", "--phase", "place", *extra, "-o", path,
                        timeout=timeout)
            if r.returncode:
                raise RuntimeError(f"data generate: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    t_data = time.perf_counter() - t0
    sets = [x for s in (TINY_SET if small else NDF_SET) + [f"train.steps={steps}"] for x in ("--set", s)]
    t1 = time.perf_counter()
    r = taxpose("train", data, "--val", val, "-o", run, "--device", device.type, *sets, timeout=timeout)
    t_train = time.perf_counter() - t1
    if r.returncode:
        raise RuntimeError(f"train: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    rates = [x["steps_per_s"] for x in lines if "steps_per_s" in x]
    vals = [x for x in lines if "val_rot_err_deg" in x]
    if not vals:
        raise RuntimeError("train: no validation line in metrics.jsonl")
    return {"steps": steps, "s_per_step": 1 / statistics.median(rates) if rates else t_train / steps,
            "val_rot_err_deg": vals[-1]["val_rot_err_deg"], "val_trans_err_m": vals[-1]["val_trans_err_m"],
            "data_s": t_data, "train_s": t_train}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taxpose_cli.gpu_check", description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", action="store_true", help="the CI form for a CPU: seconds, not minutes")
    ap.add_argument("--device", default="auto", help="auto (cuda if available), cuda or cpu")
    ap.add_argument("--steps", type=int, default=None, help="mug place training steps [500; --small 4]")
    ap.add_argument("--repeats", type=int, default=None, help="timed training steps [10; --small 2]")
    ap.add_argument("--out", type=Path, default=None, help="working folder for the demos and the run [a temp dir]")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    steps = args.steps if args.steps is not None else (4 if args.small else 500)
    repeats = args.repeats if args.repeats is not None else (2 if args.small else 10)
    t_start = time.perf_counter()

    import torch

    cuda = torch.cuda.is_available()
    if args.device not in ("auto", "cuda", "cpu"):
        print(f"error: --device: {args.device!r}; expected auto, cuda or cpu", file=sys.stderr)
        return 2
    if args.device == "cuda" and not cuda:
        print("error: --device cuda: torch.cuda.is_available() is False "
              f"(torch {torch.__version__}, built for CUDA {torch.version.cuda or 'none'})", file=sys.stderr)
        return 2
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and cuda) else "cpu")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"device: {card}; torch {torch.__version__} (CUDA build {torch.version.cuda or 'none'}); "
          f"cuda available: {cuda}", flush=True)
    result: dict = {"device": card, "torch": torch.__version__, "cuda_available": cuda, "small": args.small}
    ok = True

    t0 = time.perf_counter()
    passed, total, tail = run_tests(device, args.small, timeout=60 if args.small else 240)
    result["tests"] = {"passed": passed, "total": total, "s": time.perf_counter() - t0}
    ok &= total > 0 and passed == total
    print(f"model tests on {device}: {tail} ({result['tests']['s']:.0f} s)", flush=True)

    t0 = time.perf_counter()
    try:
        result["timing"] = time_model(device, args.small, repeats)
        for p, v in result["timing"].items():
            print(f"{p}: train step {v['train_step_s']:.3f} s, prediction {v['infer_ms']:.1f} ms", flush=True)
    except Exception as e:  # a device path that crashes is the finding, reported on the summary line
        ok, result["timing"] = False, {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}
        print(f"timing failed: {result['timing']['error']}", flush=True)
    print(f"(timing {time.perf_counter() - t0:.0f} s)", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        try:
            result["train"] = train_mug_place(device, args.small, steps, out, timeout=120 if args.small else 420)
            tr = result["train"]
            print(f"mug place, {steps} steps: {tr['s_per_step']:.3f} s/step, validation "
                  f"{tr['val_rot_err_deg']:.1f} deg {tr['val_trans_err_m'] * 1000:.1f} mm "
                  f"(demos {tr['data_s']:.0f} s, training {tr['train_s']:.0f} s)", flush=True)
        except (RuntimeError, subprocess.TimeoutExpired, OSError, ValueError, KeyError) as e:
            ok, result["train"] = False, {"error": str(e).splitlines()[0] if str(e) else type(e).__name__}
            print(f"training failed: {result['train']['error']}", flush=True)

    result["total_s"], result["ok"] = time.perf_counter() - t_start, ok
    if args.json:
        from taxpose_cli.errors import atomic_write

        with atomic_write(args.json) as tmp_path:
            tmp_path.write_text(json.dumps(result, indent=1) + "\n")
    timing, tr = result["timing"], result["train"]
    best = min((p for p in timing if p in ("fp32", "bf16")), key=lambda p: timing[p]["train_step_s"], default=None)
    parts = [f"bench-gpu: device={device.type}" + ("" if device.type == "cuda" else "(not a GPU figure)"),
             f"tests={passed}/{total}",
             f"train_step_s={timing[best]['train_step_s']:.3f}({best})" if best else "train_step_s=failed",
             f"infer_ms={timing[best]['infer_ms']:.1f}" if best else "infer_ms=failed",
             (f"mug_place={tr['steps']}steps s_per_step={tr['s_per_step']:.3f} val_rot_err_deg={tr['val_rot_err_deg']:.2f} "
              f"val_trans_err_m={tr['val_trans_err_m']:.4f}") if "error" not in tr else "mug_place=failed",
             f"total_s={result['total_s']:.0f}", "ok" if ok else "FAILED"]
    print(" ".join(parts), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
