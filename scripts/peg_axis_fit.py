"""How well execute.contact_cylinder finds the rack's peg from the cameras' cloud: for the first N test trials of
a mug cell (seed 0), the mug placed where the recorded prediction puts it (results/ndf_mug_<pose>.json), the
angle and the offset between the fitted axis and the peg's (the scene's, which the fit never sees), the fitted
radius (the peg's is 8.6 mm), and the fit's share, cover and residual; a summary line ends each cell.

    python scripts/peg_axis_fit.py upright 40 >> results/executed/peg_axis_fit.txt
"""

from __future__ import annotations

import importlib
import sys

import numpy as np


def main(pose: str, trials: int) -> None:
    ev = importlib.import_module("taxpose_ndf.evaluate")
    from taxpose_cli.geometry import apply_transform
    from taxpose_ndf.execute import contact_cylinder
    from taxpose_ndf.scene import PEG_BASE, PEG_DIR

    replay = f"results/ndf_mug_{pose}.json"
    settings = dict(object="mug", pose=pose, split="test", trials=trials, seed=0, workers=1, width=640, height=480,
                    objects=None, protocol="ndf-original-v1", replay=replay, render=None)
    ev._init(settings)
    print(f"# mug, {pose}, test, seed 0; placed by {replay}")
    angles, offsets, refused = [], [], 0
    for i in range(trials):
        _, rec, clouds, _ = ev.draw_trial(i)
        _, T_place = ev.replay_poses(ev._state["replay"][i])
        fit = contact_cylinder(clouds["anchor"], apply_transform(T_place, clouds["object"]))
        if "point" not in fit:
            print(f"trial {i} {rec['instance']}: refused, {fit['refused']}")
            refused += 1
            continue
        angle = np.degrees(np.arccos(min(1.0, abs(float(fit["direction"] @ PEG_DIR)))))
        off = fit["point"] - PEG_BASE
        off = np.linalg.norm(off - (off @ PEG_DIR) * PEG_DIR)
        refused += "refused" in fit
        angles.append(angle)
        offsets.append(off)
        print(f"trial {i} {rec['instance']}: angle {angle:.2f} deg, offset {off * 1000:.2f} mm, radius "
              f"{fit['radius'] * 1000:.1f} mm, share {fit['share']:.2f}, cover {fit['cover']:.2f}, residual "
              f"{fit['residual'] * 1000:.2f} mm" + (f"; refused: {fit['refused']}" if "refused" in fit else ""))
    print(f"# {pose}: {trials} trials, {refused} refused; angle max {max(angles):.2f} deg, offset max "
          f"{max(offsets) * 1000:.2f} mm")
    ev._state.pop("scene").close()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
