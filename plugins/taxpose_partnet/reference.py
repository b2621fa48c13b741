"""Two reference figures beside Table 9 (`python -m taxpose_partnet.reference`, a make rule):

- **not moving**: the errors of T = I on the test pairs, in Table 9's averaging (how far each action starts from
  its goal), the score of a policy that never moves;
- **rollout lengths**: how many steps each step policy's rollout takes on every 28th test pair (at most
  ``policy.max_steps``; fewer where a step falls under ``policy.stop_m`` and ``policy.stop_deg``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def not_moving(data: Path) -> dict:
    import numpy as np
    import torch

    from taxpose_cli import se3
    from taxpose_cli.dataset import Dataset
    from taxpose_partnet.evaluate import aggregate

    ds = Dataset(data)
    records = []
    for d in ds:
        T = torch.as_tensor(np.asarray(d.transform))
        I = torch.eye(4, dtype=T.dtype)
        records.append({"goal": ds.info.goal_names[d.goal], "category": d.anchor_id.split("/", 1)[0],
                        "rot_err_deg": float(se3.rotation_error_deg(I[:3, :3], T[:3, :3])),
                        "trans_err_m": float(se3.translation_error(I[:3, 3], T[:3, 3]))})
    a = aggregate(records)
    return {"average": a["average"], "per_goal": {g: {k: v[k] for k in ("rot_err_deg", "trans_err_m")}
                                                  for g, v in a["per_goal"].items()}}


def rollout_lengths(model: Path, data: Path, every: int = 28) -> dict:
    from taxpose_cli.dataset import Dataset
    from taxpose_cli.inference import Predictor

    pr = Predictor(model, "cpu", "auto", 0)
    ds = Dataset(data)
    steps = []
    for i in range(0, len(ds), every):
        d, visited = ds[i], []
        pr.rollout(pr.check(d.action_points, "action"), pr.check(d.anchor_points, "anchor"),
                   pr.goal_index(ds.info.goal_names[d.goal]), visited)
        steps.append(len(visited))
    return {"model": str(model), "pairs": list(range(0, len(ds), every)), "steps": steps,
            "max_steps": pr.cfg.policy.max_steps}


def main(argv: list[str]) -> None:
    """main OUT DATA [STEP_POLICY ...]"""
    from taxpose_cli.errors import atomic_write

    out, data, models = Path(argv[0]), Path(argv[1]), [Path(m) for m in argv[2:]]
    result = {"data": str(data), "not_moving": not_moving(data),
              "rollout_lengths": [rollout_lengths(m, data) for m in models]}
    with atomic_write(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
