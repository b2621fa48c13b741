"""Benchmark of the TAX-Pose network on this machine: ``python -m taxpose_cli.bench``.

Times, per precision, one training step (forward + ``taxpose_loss`` + backward + fused Adam step;
median of ``--repeats`` after 2 warm-ups) and the single-pair inference latency (eval mode,
``torch.inference_mode()``, batch 1; median of ≥ 20 runs after warm-up), on a realistic pair:
points on the surfaces of two different random shapes and a random ground-truth cross-pose.
Accuracy check: with the same weights and inputs, each precision's T_ab must be within 1° and
5 mm of fp32's. The last line is ``bench: train_step_s=… infer_ms=… peak_rss_mb=…`` for the
fastest precision whose check passes.
"""

from __future__ import annotations

import argparse
import copy
import math
import platform
import resource
import statistics
import time

import torch

from taxpose_cli.losses import LossConfig, taxpose_loss
from taxpose_cli.model.taxpose import ModelConfig, TAXPose, precision_context
from taxpose_cli.se3 import make_transform, random_rotation, rotation_error_deg, transform_points, translation_error

MAX_DEG, MAX_M = 1.0, 0.005


def _surface(kind: str, n: int, size: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """n points (n, 3) on an ellipsoid (``kind="ellipsoid"``) or a box surface of half-sizes ``size``."""
    if kind == "ellipsoid":
        v = torch.randn(n, 3, generator=g)
        return v / v.norm(dim=-1, keepdim=True) * size
    u = torch.rand(n, 3, generator=g) * 2 - 1  # a box: push one random coordinate onto a face
    face = torch.randint(0, 3, (n,), generator=g)
    u[torch.arange(n), face] = torch.sign(u[torch.arange(n), face] + 1e-9)
    return u * size


def make_pairs(batch: int, points: int, seed: int = 0):
    """P_a (action: an ellipsoid, ~0.2 m), P_b (anchor: a box, ~0.5 m), T_gt (B, 4, 4) taking P_a to its goal."""
    g = torch.Generator().manual_seed(seed)
    P_a, P_b, T_gt = [], [], []
    for _ in range(batch):
        a = _surface("ellipsoid", points, 0.05 + 0.07 * torch.rand(3, generator=g), g)
        b = _surface("box", points, 0.1 + 0.15 * torch.rand(3, generator=g), g)
        goal = a + torch.tensor([0.0, 0.0, 0.3])  # the action's goal placement, above the anchor
        T = make_transform(random_rotation(1, generator=g, dtype=torch.float32)[0],
                           (torch.rand(3, generator=g) - 0.5) * 0.6)
        P_a.append(transform_points(torch.linalg.inv(T), goal))  # observed action points
        P_b.append(b)
        T_gt.append(T)
    return torch.stack(P_a), torch.stack(P_b), torch.stack(T_gt)


def time_train(model: TAXPose, precision: str, P_a, P_b, T_gt, repeats: int) -> float:
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)
    cfg = LossConfig()

    def step():
        with precision_context("cpu", precision):
            pred = model(P_a, P_b)
            loss = taxpose_loss(pred, T_gt, P_a, P_b, cfg).total
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    times = []
    for i in range(2 + repeats):
        t0 = time.perf_counter()
        step()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def predict(model: TAXPose, precision: str, P_a, P_b) -> torch.Tensor:
    with torch.inference_mode(), precision_context("cpu", precision):
        return model(P_a, P_b).T_ab


def time_infer(model: TAXPose, precision: str, P_a, P_b, runs: int) -> float:
    model.eval()
    for _ in range(3):
        predict(model, precision, P_a, P_b)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        predict(model, precision, P_a, P_b)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def accuracy(model: TAXPose, precision: str, P_a, P_b) -> tuple[float, float]:
    """Worst rotation (deg) and translation (m) gap over the pairs between this precision's T_ab and fp32's."""
    model.eval()
    ref, got = predict(model, "fp32", P_a, P_b), predict(model, precision, P_a, P_b)
    deg = rotation_error_deg(got[:, :3, :3].double(), ref[:, :3, :3].double()).max().item()
    return deg, translation_error(got[:, :3, 3], ref[:, :3, 3]).max().item()


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taxpose_cli.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="256 points, batch 2, 2 repeats, 20 runs")
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.batch, args.repeats = 256, 2, 2
    precisions = [p.strip() for p in args.precisions.split(",") if p.strip()]
    torch.set_num_threads(args.threads)
    print(f"machine: {cpu_model()}; torch {torch.__version__}; threads {torch.get_num_threads()}; "
          f"points {args.points}, batch {args.batch}, repeats {args.repeats}")

    torch.manual_seed(0)
    model = TAXPose(ModelConfig())
    init = copy.deepcopy(model.state_dict())
    P_a, P_b, T_gt = make_pairs(args.batch, args.points)
    q_a, q_b, _ = make_pairs(4, args.points, seed=1)  # the accuracy-check pairs
    rows = []
    for prec in precisions:
        model.load_state_dict(init)  # same weights for every precision
        deg, m = accuracy(model, prec, q_a, q_b)
        ok = math.isfinite(deg) and deg <= MAX_DEG and m <= MAX_M
        train_s = time_train(model, prec, P_a, P_b, T_gt, args.repeats)
        infer_ms = time_infer(model, prec, P_a[:1], P_b[:1], max(20, args.repeats))
        rows.append((prec, train_s, infer_ms, deg, m, ok, peak_rss_mb()))

    headers = ("precision", "train step (s)", "infer (ms)", "Δrot vs fp32 (°)", "Δt vs fp32 (mm)", "accuracy", "peak RSS (MB)")
    cells = [(p, f"{t:.3f}", f"{i:.1f}", f"{d:.4f}", f"{m * 1e3:.3f}", "ok" if ok else "FAIL", f"{r:.0f}")
             for p, t, i, d, m, ok, r in rows]
    try:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"TAX-Pose, {args.points} points, batch {args.batch}")
        for h in headers:
            table.add_column(h, justify="right")
        for c in cells:
            table.add_row(*c)
        Console().print(table)
    except ImportError:
        for line in (headers, *cells):
            print(" | ".join(f"{c:>16}" for c in line))
    passing = [r for r in rows if r[5]]
    if not passing:
        print("bench: no precision passed the accuracy check")
        return 1
    best = min(passing, key=lambda r: r[1])
    print(f"bench: train_step_s={best[1]:.3f} infer_ms={best[2]:.1f} peak_rss_mb={peak_rss_mb():.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
