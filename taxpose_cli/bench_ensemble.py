"""Run-to-run spread of a model's prediction under resampling, and what ``--ensemble K`` does to it:
``python -m taxpose_cli.bench_ensemble PAIRS.h5 --task ndf.mug_place``.

For each pair of PAIRS.h5 (action at its goal, as ``taxpose data generate`` writes them) the action is moved
by a random yaw about its centroid's vertical axis and a random horizontal shift (``--yaw-deg``, ``--shift``),
so the ground truth is the inverse move. Then, per K of ``--ks``, ``--repeats`` predictions with disjoint
seed ranges (repeat r uses seeds r·K … r·K + K − 1; K = 1 is the single prediction of seed r), through
:class:`taxpose_cli.inference.Predictor` as ``taxpose predict`` runs it. Printed per pair and K:
the largest pairwise rotation (deg) and translation gap (m, between where they put the action's centroid:
free of the frame's lever arm) among the repeats, the errors against the ground
truth (rotation, and the distance between where the prediction and the ground truth put the action's
centroid), and the median seconds per prediction (sampling included; the Ks take turns). The last line averages over pairs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

from taxpose_cli.geometry import apply_transform


def _angle_deg(R1, R2) -> float:
    R = R1.T @ R2
    cos = (np.trace(R) - 1) / 2
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return float(np.degrees(np.arctan2(sin, cos)))


def _yaw_shift(rng, yaw_deg: float, shift: float, centre) -> np.ndarray:
    a = np.radians(rng.uniform(-yaw_deg, yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = centre - T[:3, :3] @ centre + [*rng.uniform(-shift, shift, 2), 0.0]
    return T


def measure(pairs, task: str, model=None, ks=(1, 4, 8), repeats: int = 10, combine: str = "mean",
            precision: str = "auto", yaw_deg: float = 180.0, shift: float = 0.15, seed: int = 0) -> dict:
    from taxpose_cli.checkpoint import shipped_model
    from taxpose_cli.inference import Predictor
    from taxpose_cli.dataset import Dataset

    model = model or shipped_model(task)
    rng = np.random.default_rng(seed)
    out = {"task": task, "model": str(model), "pairs": str(pairs), "combine": combine, "repeats": repeats, "rows": []}
    predictors = {k: Predictor(model, "cpu", precision, 0, task, k, combine) for k in ks}
    out["precision"] = predictors[ks[0]].precision
    for i, demo in enumerate(Dataset(pairs)):
        goal_pts = np.asarray(demo.action_points, dtype=np.float64)
        move = _yaw_shift(rng, yaw_deg, shift, goal_pts.mean(axis=0))
        start = apply_transform(move, goal_pts)
        T_gt = np.linalg.inv(move)
        c = start.mean(axis=0)
        runs = {k: ([], []) for k in ks}  # poses, seconds
        for r in range(repeats):  # the Ks take turns, so load from other processes hits them alike
            for k, pr in predictors.items():
                pr.seed = r * k
                t0 = time.perf_counter()
                runs[k][0].append(pr.pose(start, demo.anchor_points, None))
                runs[k][1].append(time.perf_counter() - t0)
        for k, (poses, times) in runs.items():
            rot_gap = max(_angle_deg(a[:3, :3], b[:3, :3]) for a, b in itertools.combinations(poses, 2))
            placed = [T[:3, :3] @ c + T[:3, 3] for T in poses]  # where each puts the action's centroid
            trans_gap = max(float(np.linalg.norm(a - b)) for a, b in itertools.combinations(placed, 2))
            rot_err = [_angle_deg(T[:3, :3], T_gt[:3, :3]) for T in poses]
            cen_err = [float(np.linalg.norm(T[:3, :3] @ c + T[:3, 3] - T_gt[:3, :3] @ c - T_gt[:3, 3])) for T in poses]
            out["rows"].append({"pair": i, "k": k, "spread_deg": rot_gap, "spread_m": trans_gap,
                                "rot_err_deg": [min(rot_err), float(np.mean(rot_err)), max(rot_err)],
                                "centroid_err_m": [min(cen_err), float(np.mean(cen_err)), max(cen_err)],
                                "s_per_prediction": float(np.median(times))})
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("pairs")
    p.add_argument("--task", required=True)
    p.add_argument("--model")
    p.add_argument("--ks", default="1,4,8")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--combine", default="mean")
    p.add_argument("--precision", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    a = p.parse_args(argv)
    ks = tuple(int(k) for k in a.ks.split(","))
    res = measure(a.pairs, a.task, a.model, ks, a.repeats, a.combine, a.precision, seed=a.seed)
    for r in res["rows"]:
        print(f"pair {r['pair']} K={r['k']}: spread {r['spread_deg']:.2f} deg {r['spread_m'] * 1000:.1f} mm; "
              f"rot err {r['rot_err_deg'][0]:.1f}-{r['rot_err_deg'][2]:.1f} (mean {r['rot_err_deg'][1]:.1f}) deg, "
              f"centroid err {r['centroid_err_m'][0] * 1000:.1f}-{r['centroid_err_m'][2] * 1000:.1f} "
              f"(mean {r['centroid_err_m'][1] * 1000:.1f}) mm; {r['s_per_prediction'] * 1000:.0f} ms")
    for k in ks:
        rows = [r for r in res["rows"] if r["k"] == k]
        print(f"{res['task']} {res['precision']} K={k} ({res['combine']}): mean over {len(rows)} pairs: "
              f"spread {np.mean([r['spread_deg'] for r in rows]):.2f} deg {np.mean([r['spread_m'] for r in rows]) * 1000:.1f} mm, "
              f"rot err {np.mean([r['rot_err_deg'][1] for r in rows]):.2f} deg, "
              f"centroid err {np.mean([r['centroid_err_m'][1] for r in rows]) * 1000:.1f} mm, "
              f"{np.mean([r['s_per_prediction'] for r in rows]) * 1000:.0f} ms/prediction")
    if a.json:
        from taxpose_cli.errors import atomic_write

        with atomic_write(a.json) as tmp:
            tmp.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
