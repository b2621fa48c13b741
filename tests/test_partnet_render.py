"""The reference's camera model for PartNet-Mobility renders (plugin taxpose_partnet)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from taxpose_partnet import render


def test_reference_camera_placement_follows_its_formula():
    rng = np.random.default_rng(0)
    assert render.reference_fov_deg() == pytest.approx(56.14, abs=0.01)  # 2·atan(240 / 450)
    heights = []
    for _ in range(500):
        az = math.radians(rng.uniform(*render.REF_AZIMUTH_DEG))
        el = math.radians(rng.uniform(*render.REF_ELEVATION_DEG))
        eye = np.array(render.reference_eye(az, el))
        assert np.linalg.norm(eye) == pytest.approx(math.sqrt(8))  # on the sphere of radius √8
        assert eye[0] < 0  # always in front of the object (−x)
        heights.append(eye[2])
    # z = r sin(el) sin(az): from r·sin 30°·sin 30° (0.71 m) to r·sin 60° (2.45 m)
    assert min(heights) >= math.sqrt(8) * 0.25 - 1e-9 and max(heights) <= math.sqrt(8) * math.sin(math.radians(60))
    assert max(heights) - min(heights) > 1.0
    assert len(render.camera_rig("random", (0, 0, 0.5), rng)) == 1
    assert len(render.camera_rig("arc", (0, 0, 0.5), rng, n=3, width=64, height=48)) == 3
    with pytest.raises(ValueError, match="unknown camera model"):
        render.camera_rig("orbit", (0, 0, 0.5), rng)


def test_one_random_camera_sees_part_of_the_anchor(tmp_path, monkeypatch):
    monkeypatch.setenv("TAXPOSE_PARTNET_OBJECTS", str(tmp_path))
    from taxpose_partnet.mobility import Library

    scene = render.Scene()
    try:
        anchor = scene.load_anchor(Library().get("microwave_000"))
        lo, hi = scene.anchor_aabb("all")
        clouds = []
        for seed in (0, 1):
            pts, ids = scene.render(render.camera_rig("random", (lo + hi) / 2, np.random.default_rng(seed),
                                                      width=160, height=120))
            pts = pts[ids == anchor.body]
            assert len(pts) > 100
            # unprojected pixels lie on the anchor: inside its box (1 cm of depth quantisation)
            assert np.all(pts >= lo - 0.01) and np.all(pts <= hi + 0.01)
            clouds.append(pts)
        assert abs(clouds[0].mean(axis=0) - clouds[1].mean(axis=0)).max() > 0.01  # another view per draw
    finally:
        scene.close()
