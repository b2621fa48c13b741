"""Benchmark of `taxpose plan` on this machine: ``python -m taxpose_cli.bench_plan``.

Standard scene (metres, z up, the table at z = 0): a peg-rack-like anchor (a base plate, a
post and a horizontal peg) and a mug-sized action cloud (an open cup: a cylinder wall and a
bottom, 8 cm across, 9 cm tall) on the table beside it. Each query moves the mug to the far
side of the post, 1.5 cm above the plate, turned about z, with its own seed; the straight line
runs into the plate's edge (and the post).

Reports the meshing time, then per query the planning time (search + re-check + shortcutting,
meshes excluded), its checks and status; the last line is
``bench_plan: plan_ms=<median ms per query> checks_per_s=<all checks / all planning time>``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np


def box_surface(n: int, size, centre, rng: np.random.Generator) -> np.ndarray:
    """n points (n, 3) on the surface of an axis-aligned box, faces sampled by area."""
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = rng.choice(3, n, p=areas / areas.sum())
    p = rng.uniform(-0.5, 0.5, (n, 3))
    p[np.arange(n), face] = rng.choice([-0.5, 0.5], n)
    return p * size + np.asarray(centre)


def cup_surface(n: int, radius: float, height: float, centre, rng: np.random.Generator) -> np.ndarray:
    """n points (n, 3) on an open cup (wall + bottom disk) standing on z = centre[2]."""
    wall = 2 * math.pi * radius * height
    bottom = math.pi * radius**2
    k = int(n * wall / (wall + bottom))
    a = rng.uniform(0, 2 * math.pi, k)
    side = np.stack([radius * np.cos(a), radius * np.sin(a), rng.uniform(0, height, k)], axis=1)
    r = radius * np.sqrt(rng.uniform(0, 1, n - k))
    b = rng.uniform(0, 2 * math.pi, n - k)
    disk = np.stack([r * np.cos(b), r * np.sin(b), np.zeros(n - k)], axis=1)
    return np.concatenate([side, disk]) + np.asarray(centre)


def make_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(action (K, 3), anchor (M, 3)) of the standard scene."""
    rng = np.random.default_rng(seed)
    anchor = np.concatenate([
        box_surface(3000, [0.30, 0.30, 0.02], [0.0, 0.0, 0.01], rng),  # base plate
        box_surface(3000, [0.03, 0.03, 0.30], [0.0, 0.0, 0.17], rng),  # post
        box_surface(1000, [0.12, 0.015, 0.015], [0.075, 0.0, 0.25], rng),  # peg
    ])
    action = cup_surface(2000, 0.04, 0.09, [-0.25, 0.0, 0.0], rng)
    return action, anchor


def goal_pose(k: int) -> np.ndarray:
    """Query k's goal: the mug just above the base plate across the post, turned by 30°·k about z
    (the straight line runs into the plate's edge and, for most k, the post)."""
    yaw = math.radians(30.0 * k)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([-0.25, 0.0, 0.0])
    target = np.array([0.09, -0.04 + 0.04 * (k % 3), 0.035])  # 1.5 cm above the plate, across the post
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, target - R @ centre
    return T


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--voxel", type=float, default=0.005)
    parser.add_argument("--planner", default="RRTConnect")
    parser.add_argument("--max-checks", type=int, default=50_000)
    args = parser.parse_args(argv)

    from taxpose_cli.planning.collision import CollisionChecker, table_height
    from taxpose_cli.planning.meshing import reconstruct
    from taxpose_cli.planning.planner import PlanSettings, plan_path

    action, anchor = make_scene()
    t0 = time.perf_counter()
    rec_a, rec_b = reconstruct(action, args.voxel), reconstruct(anchor, args.voxel)
    mesh_s = time.perf_counter() - t0
    table_z = table_height([action, anchor], [rec_a, rec_b])
    checker = CollisionChecker(rec_b, rec_a, table_z)
    print(f"scene: action {len(action)} points -> {len(rec_a.mesh.faces)} faces, anchor {len(anchor)} points -> "
          f"{len(rec_b.mesh.faces)} faces at voxel {args.voxel} m, meshing {mesh_s * 1000:.0f} ms, table z {table_z:.4f}")
    times, checks = [], []
    for k in range(args.queries):
        settings = PlanSettings(planner=args.planner, seed=k, max_checks=args.max_checks)
        t = time.perf_counter()
        result = plan_path(checker, action, anchor, goal_pose(k), settings)
        dt = time.perf_counter() - t
        times.append(dt)
        checks.append(result.checks)
        print(f"query {k}: {result.status}, {dt * 1000:.0f} ms, {result.checks} checks "
              f"({result.search_checks} in search), {len(result.poses)} poses, {result.path_length:.3f} m")
    plan_ms = statistics.median(times) * 1000
    print(f"bench_plan: plan_ms={plan_ms:.0f} checks_per_s={sum(checks) / sum(times):.0f}")


if __name__ == "__main__":
    main()
