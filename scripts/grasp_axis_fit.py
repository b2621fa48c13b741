"""How well execute.axis_of_revolution finds a body of revolution's axis from the cameras' cloud: for the first N
arbitrary test trials of a category (seed 0), the angle and the offset between the fitted axis and the object's
own up axis (the simulator's, which the fit never sees), and the fit's residual.

    python scripts/grasp_axis_fit.py bottle 8 >> results/executed/grasp_axis_fit.txt
"""

from __future__ import annotations

import importlib
import sys

import numpy as np


def main(category: str, trials: int) -> None:
    ev = importlib.import_module("taxpose_ndf.evaluate")
    from taxpose_ndf.demos import estimate_geometry
    from taxpose_ndf.execute import axis_of_revolution

    spread = {"bottle": "most", "bowl": "least"}[category]
    settings = dict(object=category, pose="arbitrary", split="test", seed=0, workers=1, width=640, height=480,
                    objects=None, protocol="ndf-original-v1", oracle=True, render=None)
    ev._init(settings)
    library = ev._state["library"]
    print(f"# {category}, arbitrary, test, seed 0; axis from the cloud's {spread}-spread principal axis")
    for i in range(trials):
        _, rec, clouds, _ = ev.draw_trial(i)
        T = ev._state["scene"].object_pose()
        g = estimate_geometry(library.get(rec["instance"]))
        true_point = T[:3, :3] @ (rec["scale"] * np.r_[g["axis_xy"], 0.0]) + T[:3, 3]
        true_dir = T[:3, 2]
        fit = axis_of_revolution(clouds["object"], spread)
        angle = np.degrees(np.arccos(min(1.0, abs(float(fit["direction"] @ true_dir)))))
        off = true_point - fit["point"]
        off = off - (off @ true_dir) * true_dir
        print(f"trial {i} {rec['instance']} points {len(clouds['object'])}: angle {angle:.2f} deg, "
              f"offset {np.linalg.norm(off) * 1000:.1f} mm, residual {fit['residual'] * 1000:.2f} mm")
    ev._state.pop("scene").close()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
