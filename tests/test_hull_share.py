"""scripts/hull_share.py: the share of the action's demo points outside the anchor's convex hull (the targets a
residual-free model cannot reach) and their distance to the anchor, on demos whose answer is known."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from taxpose_cli.dataset import write_dataset
from taxpose_cli.dataset_schema import Demo

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("hull_share", ROOT / "scripts" / "hull_share.py")
hull_share = importlib.util.module_from_spec(spec)
spec.loader.exec_module(hull_share)


def test_inside_and_outside_the_anchors_hull(tmp_path):
    rng = np.random.default_rng(0)
    cube = rng.uniform(-1.0, 1.0, (400, 3)).astype(np.float32)
    cube[:8] = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)
    inside = rng.uniform(-0.5, 0.5, (64, 3)).astype(np.float32)
    # 40 of the 64 action points 3 units above the cube: outside the hull, about 2 units from its nearest point
    part = np.concatenate([inside[:24], inside[24:] * 0.01 + np.float32([0, 0, 3])])
    path = tmp_path / "demos.h5"
    write_dataset(path, [Demo(inside, cube), Demo(part, cube)], task="test.place")
    out = tmp_path / "share.json"
    assert hull_share.main([str(path), "-o", str(out)]) == 0
    report = json.loads(out.read_text())[str(path)]
    assert report["demos"] == 2
    assert report["outside_hull"] == pytest.approx([0.0, 40 / 64])
    assert report["median_nearest_m"][0] < 0.2
    assert report["median_nearest_m"][1] > 1.0


def test_a_missing_dataset_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit, match="error: .*missing.h5"):
        hull_share.main([str(tmp_path / "missing.h5"), "-o", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
