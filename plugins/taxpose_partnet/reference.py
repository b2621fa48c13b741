"""Two reference figures beside Table 9 (`python -m taxpose_partnet.reference`, a make rule):

- **not moving**: the errors of T = I on the test pairs, in Table 9's averaging (how far each action starts from
  its goal), the score of a policy that never moves;
- **rollout lengths**: how many steps each step policy's rollout takes on every 28th test pair (at most
  ``policy.max_steps``; fewer where a step falls under ``policy.stop_m`` and ``policy.stop_deg``), and how far
  each of its steps turns and moves the action's centroid, on average;
- **the expert's steps** (with ``--steps FILE``, e.g. the validation steps): how far its steps turn, and how much
  its paths turn in all against the turn from start to goal (a planner's path can wander in rotation: the part
  of a step's turn that a policy cannot predict from the clouds).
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


def _turn_deg(R) -> float:
    """The angle (degrees) that rotation matrix R turns."""
    import math

    import numpy as np

    from taxpose_cli.geometry import rotation_angle

    return math.degrees(rotation_angle(np.eye(3), R))


def rollout_lengths(model: Path, data: Path, every: int = 28) -> dict:
    import numpy as np

    from taxpose_cli.dataset import Dataset
    from taxpose_cli.inference import Predictor

    pr = Predictor(model, "cpu", "auto", 0)
    ds = Dataset(data)
    steps, turns, moves = [], [], []
    for i in range(0, len(ds), every):
        d, visited = ds[i], [np.eye(4)]
        pr.rollout(pr.check(d.action_points, "action"), pr.check(d.anchor_points, "anchor"),
                   pr.goal_index(ds.info.goal_names[d.goal]), visited)
        c = np.asarray(d.action_points, np.float64).mean(axis=0)
        steps.append(len(visited) - 1)
        for A, B in zip(visited[:-1], visited[1:]):  # the step B A^-1, and where it takes the centroid
            turns.append(_turn_deg(B[:3, :3] @ A[:3, :3].T))
            moves.append(float(np.linalg.norm((B[:3, :3] - A[:3, :3]) @ c + B[:3, 3] - A[:3, 3])))
    return {"model": str(model), "pairs": list(range(0, len(ds), every)), "steps": steps,
            "max_steps": pr.cfg.policy.max_steps, "mean_turn_deg_per_step": float(np.mean(turns)),
            "mean_move_m_per_step": float(np.mean(moves))}


def identity_step(demos, cfg) -> dict:
    """The errors of a step policy that never moves (every step the identity) on the validation batches a
    training run with ``cfg`` draws from ``demos`` (the same fixed samples its validations score)."""
    import torch

    from taxpose_cli.training import pose_errors, validation_batches

    rot, trans = [], []
    for b in validation_batches(demos, cfg):
        identity = torch.eye(4, dtype=torch.float64).expand(len(b.T_gt), 4, 4)
        r, t = pose_errors(identity, b.T_gt.double(), b.T_alpha)
        rot.append(r)
        trans.append(t)
    r, t = torch.cat(rot), torch.cat(trans)
    return {"samples": len(r), "rot_err_deg": float(r.mean()), "trans_err_m": float(t.mean())}


def expert_turns(steps_file: Path, cfg=None) -> dict:
    """How the expert's steps turn: per step, and per path (its demos grouped by the pair they came from, the
    demo's seed) in all against the net turn of the path's steps composed; with a policy's ``cfg``, the errors
    of the identity step on that policy's validation samples of these steps (:func:`identity_step`)."""
    import numpy as np

    from taxpose_cli.dataset import Dataset

    ds = Dataset(steps_file)
    per_step, paths = [], {}
    for d in ds:
        R = np.asarray(d.transform, np.float64)[:3, :3]
        per_step.append(_turn_deg(R))
        total, net = paths.get(d.seed, (0.0, np.eye(3)))
        paths[d.seed] = (total + per_step[-1], R @ net)
    total = np.array([t for t, _ in paths.values()])
    net = np.array([_turn_deg(R) for _, R in paths.values()])
    a = np.array(per_step)
    return {"data": str(steps_file), "steps": len(a), "paths": len(paths),
            "turn_deg_per_step": {"mean": float(a.mean()), "median": float(np.median(a)),
                                  "p90": float(np.percentile(a, 90))},
            "path_turn_deg": {"mean": float(total.mean()), "median": float(np.median(total))},
            "path_net_turn_deg": {"mean": float(net.mean()), "median": float(np.median(net))},
            "paths_within_1deg_of_net": int(np.sum(total - net < 1.0)),
            **({"identity_step_on_validation": identity_step(list(ds), cfg)} if cfg is not None else {})}


def main(argv: list[str]) -> None:
    """main OUT DATA [--steps STEPS_FILE] [STEP_POLICY ...]"""
    import argparse

    from taxpose_cli.errors import atomic_write

    parser = argparse.ArgumentParser(prog="python -m taxpose_partnet.reference")
    parser.add_argument("out", type=Path)
    parser.add_argument("data", type=Path)
    parser.add_argument("models", type=Path, nargs="*", metavar="STEP_POLICY")
    parser.add_argument("--steps", type=Path, default=None, metavar="STEPS_FILE")
    args = parser.parse_intermixed_args(argv)
    out, data, models, steps_file = args.out, args.data, args.models, args.steps
    cfg = None
    if models:  # the validation samples of the first policy's training (the step policies share them)
        from taxpose_cli.inference import Predictor

        cfg = Predictor(models[0], "cpu", "auto", 0).cfg
    result = {"data": str(data), "not_moving": not_moving(data),
              "rollout_lengths": [rollout_lengths(m, data) for m in models],
              **({"expert": expert_turns(steps_file, cfg)} if steps_file is not None else {})}
    with atomic_write(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
