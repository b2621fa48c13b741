"""How far a task's demonstrated goal puts the action's points from the anchor's: the room the residuals are for.

    python scripts/hull_share.py data/ndf/mug_grasp.h5 data/ndf/mug_place.h5 -o results/ablations/hull_share.json

Without residuals (`model.residuals=false`) every predicted correspondence is a convex combination of anchor
points (Eq. 11), so it lies inside the anchor's convex hull. For each demo (stored at its goal pose) this reports
the share of action points outside the anchor's hull and the median distance from an action point to its nearest
anchor point (metres): the targets a residual-free model cannot reach, as the paper's Table 6 ablation explains.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from taxpose_cli.dataset import Dataset
from taxpose_cli.errors import TaxposeError, atomic_write


def measure(path: Path) -> dict:
    outside, nearest = [], []
    for demo in Dataset(path):
        a, b = np.asarray(demo.action_points, np.float64), np.asarray(demo.anchor_points, np.float64)
        outside.append(float((Delaunay(b).find_simplex(a) < 0).mean()))
        nearest.append(float(np.median(cKDTree(b).query(a)[0])))
    return {"demos": len(outside), "outside_hull": outside, "median_nearest_m": nearest,
            "outside_hull_mean": float(np.mean(outside)), "median_nearest_m_mean": float(np.mean(nearest))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("datasets", type=Path, nargs="+", help="taxpose HDF5 datasets (demos at their goal poses)")
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        report = {str(p): measure(p) for p in args.datasets}
        with atomic_write(args.output) as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
    except TaxposeError as err:
        raise SystemExit(f"error: {err}") from None
    for name, r in report.items():
        print(f"{name}: {r['outside_hull_mean']:.2f} of the action's points outside the anchor's hull, "
              f"median nearest anchor point {r['median_nearest_m_mean'] * 100:.1f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
