"""scripts/partnet_merge.py: per-goal results measured apart merge into the result one evaluation of all the
models would give, and files that score different pairs are refused."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from taxpose_partnet.evaluate import aggregate

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("partnet_merge", ROOT / "scripts" / "partnet_merge.py")
partnet_merge = importlib.util.module_from_spec(spec)
spec.loader.exec_module(partnet_merge)


def _records(rng, goals, n=12):
    cats = ["microwave", "oven", "drawer"]
    return [{"index": i, "anchor_id": f"{cats[i % 3]}/{i}", "action_id": "block", "category": cats[i % 3],
             "goal": goals[i % len(goals)], "rot_err_deg": float(rng.uniform(0, 20)),
             "trans_err_m": float(rng.uniform(0, 0.5)), "transform": np.eye(4).tolist()} for i in range(n)]


def _write(path, records, seed=0):
    path.write_text(json.dumps({"seed": seed, "data": "test.h5", "metrics": {}, "averaging": "",
                                **aggregate(records), "results": records}))
    return path


def test_merged_goals_aggregate_as_one_evaluation_of_the_chosen_records(tmp_path):
    rng = np.random.default_rng(0)
    base = _records(rng, ["in", "on"])
    other = [{**r, "rot_err_deg": r["rot_err_deg"] + 5.0} for r in base]  # another model's errors, same pairs
    a, b = _write(tmp_path / "a.json", base), _write(tmp_path / "b.json", other)
    out = tmp_path / "m.json"
    partnet_merge.main(["in=" + str(a), "on=" + str(b), "-o", str(out)])
    merged = json.loads(out.read_text())
    chosen = [r for r in base if r["goal"] == "in"] + [r for r in other if r["goal"] == "on"]
    expect = aggregate(chosen)
    assert merged["pairs"] == len(base)
    assert merged["average"] == pytest.approx(expect["average"])
    assert merged["per_goal"]["in"]["rot_err_deg"] == pytest.approx(aggregate(base)["per_goal"]["in"]["rot_err_deg"])
    assert merged["per_goal"]["on"]["rot_err_deg"] == pytest.approx(aggregate(base)["per_goal"]["on"]["rot_err_deg"] + 5)


def test_files_that_score_other_pairs_or_lack_the_goal_are_refused(tmp_path):
    rng = np.random.default_rng(1)
    base = _records(rng, ["in", "on"])
    a = _write(tmp_path / "a.json", base)
    moved = _write(tmp_path / "b.json", [{**r, "anchor_id": "oven/99"} if r["index"] == 3 else r for r in base])
    with pytest.raises(SystemExit, match="pair 3"):
        partnet_merge.main(["in=" + str(a), "on=" + str(moved), "-o", str(tmp_path / "m.json")])
    with pytest.raises(SystemExit, match="differ in seed: 0, 1"):
        partnet_merge.main(["in=" + str(a), "on=" + str(_write(tmp_path / "s.json", base, seed=1)),
                            "-o", str(tmp_path / "m.json")])
    with pytest.raises(SystemExit, match="no pair of the goal 'left'"):
        partnet_merge.main(["in=" + str(a), "left=" + str(a), "-o", str(tmp_path / "m.json")])
    with pytest.raises(SystemExit, match="each goal once"):
        partnet_merge.main(["in=" + str(a), "in=" + str(a), "-o", str(tmp_path / "m.json")])
    with pytest.raises(SystemExit, match="missing.json: not a `taxpose eval partnet` result"):
        partnet_merge.main(["in=" + str(a), "on=" + str(tmp_path / "missing.json"), "-o", str(tmp_path / "m.json")])
    assert not (tmp_path / "m.json").exists()
