"""Benchmark of the TAX-Pose network on this machine: ``python -m taxpose_cli.bench``.

Per precision: one training step (forward + ``taxpose_loss`` + backward + fused Adam; median of
``--repeats`` after 2 warm-ups) and single-pair inference latency (eval, ``inference_mode``,
batch 1, the model prepared as ``taxpose predict`` prepares it; median of ≥ 20 runs; the precisions
take turns, so load from other processes hits them alike), on points sampled on two different random shapes with a random ground-truth cross-pose.
Accuracy check: with the same weights and inputs, T_ab must be within
1° and 5 mm of fp32's. A fresh network predicts near-constant correspondences (an ill-posed SVD,
noise), so the check first fits it a few steps on the check pairs and recalibrates BatchNorm
statistics; its error to the ground truth is printed to show the predictions are well-posed.
Kernel floor (``--floor``, on by default): every dense matrix product and fused attention that one
bf16 training step and one prediction run (read off ``torch.profiler``, sparse products left out),
each replayed alone on random contiguous bf16 inputs of its shapes, on warm caches, and summed: what the
step would take if all its other work (normalisation, activations, casts, the k-NN graph, the SVD)
were free, run either one kernel after another on all threads or one thread per kernel with as many at
once as there are threads (the better of the two). It is a lower bound for this network on this
machine with these kernels.
The last line, ``bench: train_step_s=… infer_ms=… peak_rss_mb=…``, is for the fastest precision
(by training step) that passes; peak RSS is the process's ``ru_maxrss``.
"""

from __future__ import annotations

import argparse
import collections
import copy
import math
import os
import platform
import resource
import statistics
import time
from typing import NamedTuple

import torch

from taxpose_cli.losses import LossConfig, taxpose_loss
from taxpose_cli.memory import keep_freed_memory
from taxpose_cli.model.taxpose import ModelConfig, TAXPose, precision_context, prepare_for_inference
from taxpose_cli.se3 import make_transform, random_rotation, transform_points, translation_error

MAX_DEG, MAX_M = 1.0, 0.005


def _surface(kind: str, n: int, size: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """n points (n, 3) on an ellipsoid or a box surface (``kind`` "box") of half-sizes ``size``."""
    if kind == "ellipsoid":
        v = torch.randn(n, 3, generator=g)
        return v / v.norm(dim=-1, keepdim=True) * size
    u, face = torch.rand(n, 3, generator=g) * 2 - 1, torch.randint(0, 3, (n,), generator=g)
    u[torch.arange(n), face] = torch.sign(u[torch.arange(n), face] + 1e-9)  # onto a face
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


def train_step(model: TAXPose, precision: str, P_a, P_b, T_gt):
    """A closure running one training step of ``model`` (its own fused Adam) in ``precision``."""
    opt, cfg = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True), LossConfig()

    def step():
        model.train()
        with precision_context("cpu", precision):
            loss = taxpose_loss(model(P_a, P_b), T_gt, P_a, P_b, cfg).total
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    return step


def interleaved_times(fns: dict, warmup: int, runs: int, sync=lambda: None) -> dict:
    """Seconds per call of each function, the functions taking turns (fair under varying load).

    ``sync`` is called before and after each timed call (``torch.cuda.synchronize`` on a GPU, whose kernels
    run asynchronously)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {k: [] for k in fns}
    for _ in range(runs):
        for k, fn in fns.items():
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times[k].append(time.perf_counter() - t0)
    return times


def predict(model: TAXPose, precision: str, P_a, P_b) -> torch.Tensor:
    with torch.inference_mode(), precision_context("cpu", precision):
        return model(P_a, P_b).T_ab.float()


def rotation_gap_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle (deg) of R1ᵀ R2, in float64 (:func:`taxpose_cli.se3.rotation_error_deg`)."""
    from taxpose_cli.se3 import rotation_error_deg

    return rotation_error_deg(R1.double(), R2.double())


def fit_for_check(model: TAXPose, P_a, P_b, T_gt, steps: int) -> None:
    """A few bf16 training steps on the check pairs, then BatchNorm running statistics recomputed."""
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(steps):
        with precision_context("cpu", "bf16"):
            loss = taxpose_loss(model(P_a, P_b), T_gt, P_a, P_b, LossConfig()).total
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [bn.momentum for bn in bns]
    for bn in bns:
        bn.momentum = 1.0  # running statistics := those of the check pairs
    with torch.no_grad():
        model(P_a, P_b)
    for bn, m in zip(bns, momenta):
        bn.momentum = m
    model.eval()


def inference_model(model: TAXPose, precision: str) -> TAXPose:
    """A copy of ``model`` as ``taxpose predict`` runs it (eval mode, prepared for ``precision``)."""
    return prepare_for_inference(copy.deepcopy(model).eval(), precision)


def accuracy(model: TAXPose, precision: str, P_a, P_b) -> tuple[float, float]:
    """Worst rotation (deg) and translation (m) gap between this precision's T_ab and fp32's."""
    ref = predict(model.eval(), "fp32", P_a, P_b)
    got = predict(inference_model(model, precision), precision, P_a, P_b)
    return (rotation_gap_deg(got[:, :3, :3], ref[:, :3, :3]).max().item(),
            translation_error(got[:, :3, 3], ref[:, :3, 3]).max().item())


_KERNELS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::_scaled_dot_product_flash_attention_for_cpu",
            "aten::_scaled_dot_product_flash_attention_for_cpu_backward")
_SPARSE_MARKS = ("aten::_nnz", "aten::crow_indices", "aten::col_indices")


def _dense_kernel_calls(fn) -> collections.Counter:
    """(op name, input shapes) -> calls, for the outermost dense matmul and flash-attention ops one ``fn()`` runs
    on this thread (an op inside another counted op, e.g. ``mm`` calling ``addmm``, is the same work)."""
    from torch.profiler import profile

    from taxpose_cli.quiet import silenced

    prof = profile(record_shapes=True)
    with silenced(2):  # the profiler's C++ side prints "USDT: ... profiler_start/stop" lines on stderr
        prof.__enter__()
    try:
        fn()
    finally:
        with silenced(2):
            prof.__exit__(None, None, None)

    def below(e):
        for c in e.cpu_children:
            yield c
            yield from below(c)

    calls = collections.Counter()
    for e in prof.events():
        if e.name not in _KERNELS or any(d.name in _SPARSE_MARKS for d in below(e)):
            continue
        parent, nested = e.cpu_parent, False
        while parent is not None and not nested:
            nested, parent = parent.name in _KERNELS, parent.cpu_parent
        if not nested:
            calls[(e.name, tuple(tuple(s) for s in e.input_shapes))] += 1
    return calls


def _replay(name: str, shapes) -> callable:
    """A closure running op ``name`` once on random contiguous bf16 tensors of ``shapes``."""
    flash = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    ts = [torch.randn(*s, dtype=torch.bfloat16) if s else None for s in shapes]
    if name == "aten::mm":
        return lambda: torch.mm(ts[0], ts[1])
    if name == "aten::addmm":
        return lambda: torch.addmm(ts[0], ts[1], ts[2])
    if name == "aten::bmm":
        return lambda: torch.bmm(ts[0], ts[1])
    if name.endswith("_cpu"):
        return lambda: flash(ts[0], ts[1], ts[2])
    g, q, k, v, out = ts[:5]
    lse = flash(q, k, v)[1]
    return lambda: torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward(g, q, k, v, out, lse, 0.0, False)


def _replayed_seconds(calls: collections.Counter, threads: int, repeats: int) -> float:
    """Σ calls × (best of ``repeats`` runs after a warm-up) of each kernel replayed alone on ``threads`` threads."""
    before, total = torch.get_num_threads(), 0.0
    torch.set_num_threads(threads)
    try:
        for (name, shapes), n in calls.items():
            total += n * min(interleaved_times({name: _replay(name, shapes)}, 1, repeats)[name])
    finally:
        torch.set_num_threads(before)
    return total


class KernelFloor(NamedTuple):
    seconds: float  # the floor: the better of the two ways of running the kernels below
    each_on_all_threads: float  # one kernel after another, each on all the threads
    streams_of_one_thread: float  # on one thread each, as many at once as there are threads (sum / threads)
    calls: collections.Counter  # (op, input shapes) -> calls


def kernel_floor(fn, repeats: int = 3) -> KernelFloor:
    """The dense matmuls and fused attentions of one ``fn()``, each replayed alone, summed: a lower bound on
    ``fn``'s time on this machine with these kernels, whether they run one after another on all of torch's
    threads or on one thread each, several at once (as :func:`~taxpose_cli.model.taxpose.run_concurrently`
    does; two streams at once run no faster than each alone, so the sum of one-thread times over the thread
    count bounds them)."""
    calls, threads = _dense_kernel_calls(fn), torch.get_num_threads()
    serial = _replayed_seconds(calls, threads, repeats)
    streams = _replayed_seconds(calls, 1, repeats) / threads
    return KernelFloor(min(serial, streams), serial, streams, calls)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def peak_rss_mb() -> float:  # Linux reports KiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taxpose_cli.bench", description=__doc__.split("\n")[0])
    for name, default in (("--points", 1024), ("--batch", 8), ("--repeats", 5), ("--threads", 2)):
        ap.add_argument(name, type=int, default=default)
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--fit-steps", type=int, default=12, help="training steps before the accuracy check")
    ap.add_argument("--quick", action="store_true", help="256 points, batch 2, 2 repeats, 20 runs")
    ap.add_argument("--floor", action=argparse.BooleanOptionalAction, default=True,
                    help="also report the kernel floor: the matmuls and attentions alone (see the module doc)")
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.batch, args.repeats = 256, 2, 2
    keep_freed_memory()  # as the taxpose command does
    torch.set_num_threads(args.threads)
    print(f"machine: {cpu_model()} ({os.cpu_count()} CPUs); torch {torch.__version__}; "
          f"threads {torch.get_num_threads()}; points {args.points}, batch {args.batch}, repeats {args.repeats}")

    torch.manual_seed(0)
    model = TAXPose(ModelConfig())
    init = copy.deepcopy(model.state_dict())
    P_a, P_b, T_gt = make_pairs(args.batch, args.points)
    q_a, q_b, q_T = make_pairs(2, args.points, seed=1)  # the accuracy-check pairs
    fit_for_check(model, q_a, q_b, q_T, args.fit_steps)
    fitted = copy.deepcopy(model.state_dict())
    T_ref = predict(model, "fp32", q_a, q_b)
    print(f"accuracy check: {args.fit_steps} bf16 fit steps on 2 pairs; fp32 prediction vs ground truth "
          f"{rotation_gap_deg(T_ref[:, :3, :3], q_T[:, :3, :3]).max():.1f}°, "
          f"{translation_error(T_ref[:, :3, 3], q_T[:, :3, 3]).max() * 1e3:.1f} mm (worst pair)")
    precs = [p.strip() for p in args.precisions.split(",") if p.strip()]
    models, rows = {}, []
    for prec in precs:
        model.load_state_dict(fitted)  # same weights for every precision
        rows.append(accuracy(model, prec, q_a, q_b))
        models[prec] = TAXPose(ModelConfig())
        models[prec].load_state_dict(init)
    train = interleaved_times({p: train_step(models[p], p, P_a, P_b, T_gt) for p in precs}, 2, args.repeats)
    ready = {p: inference_model(models[p], p) for p in precs}
    infer = interleaved_times({p: (lambda m=ready[p], p=p: predict(m, p, P_a[:1], P_b[:1]))
                               for p in precs}, 3, max(20, args.repeats))
    rows = [(p, train[p], [t * 1e3 for t in infer[p]], deg, m, math.isfinite(deg) and deg <= MAX_DEG and m <= MAX_M)
            for p, (deg, m) in zip(precs, rows)]
    med = statistics.median
    headers = ("precision", "train step (s)", "infer (ms)", "Δrot vs fp32 (°)", "Δt vs fp32 (mm)", "accuracy")
    cells = [(p, f"{med(t):.3f} (min {min(t):.3f})", f"{med(i):.1f} (min {min(i):.1f})", f"{d:.4f}",
              f"{m * 1e3:.3f}", "ok" if ok else "FAIL") for p, t, i, d, m, ok in rows]
    try:
        from rich.console import Console
        from rich.table import Table
        table = Table(*headers, title=f"TAX-Pose, {args.points} points, batch {args.batch} (train), 1 (infer)")
        for c in cells:
            table.add_row(*c)
        Console(width=max(120, Console().width)).print(table)
    except ImportError:
        for line in (headers, *cells):
            print(" | ".join(f"{c:>16}" for c in line))
    print(f"peak RSS {peak_rss_mb():.0f} MB; medians of the interleaved runs (min in brackets)")
    if args.floor and "bf16" in models:
        serial = ready["bf16"]  # its timing is done
        serial.concurrent_branches = False  # the profiler sees this thread's ops only
        step = kernel_floor(train_step(models["bf16"], "bf16", P_a, P_b, T_gt))
        pred = kernel_floor(lambda: predict(serial, "bf16", P_a[:1], P_b[:1]))
        n = torch.get_num_threads()
        print(f"kernel floor (bf16): train step {step.seconds:.3f} s, prediction {pred.seconds * 1e3:.1f} ms: their "
              f"matmuls and fused attentions alone, each replayed in isolation (each on {n} threads: "
              f"{step.each_on_all_threads:.3f} s, {pred.each_on_all_threads * 1e3:.1f} ms; on 1 thread, {n} at once: "
              f"{step.streams_of_one_thread:.3f} s, {pred.streams_of_one_thread * 1e3:.1f} ms)")
    passing = sorted((r for r in rows if r[5]), key=lambda r: med(r[1]))
    if not passing:
        print("bench: no precision passed the accuracy check")
        return 1
    print(f"bench: train_step_s={med(passing[0][1]):.3f} infer_ms={med(passing[0][2]):.1f} "
          f"peak_rss_mb={peak_rss_mb():.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
