"""NDF plugin: the benchmark's protocol is the original's (ndf-original-v1, issue 13): its arbitrary starts, its
grasp check (the fingers alone must hold the object once the hold is released and the table turned off), its
slab (table_shelf.urdf), and results.json naming the protocol with each trial's start tilt."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import ks_2samp
from typer.testing import CliRunner

from taxpose_ndf.checks import run_grasp, sample_start, start_object
from taxpose_ndf.demos import grasp_target
from taxpose_ndf.objects import UPRIGHT_R, ObjectLibrary
from taxpose_ndf.scene import TABLE_TOP, Scene

SMALL = ["--image-size", "320x240"]


pytestmark = pytest.mark.usefixtures("ndf_objects")


# -- arbitrary starts --------------------------------------------------------------------------------------
def _original_tilts(category: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """The original's formula (evaluate_ndf.py, any_pose), sampled here on its own: rpy ~ U(-pi/3, pi/3) (bowl,
    bottle: yaw 0) through airobot's euler2quat (scipy's extrinsic 'xyz'), a world yaw on the left; the mesh
    file is y-up (ShapeNet), so the object's up axis is the file's +y."""
    tilts = []
    for _ in range(n):
        rpy = rng.random(3) * (2 * np.pi / 3) - np.pi / 3
        if category != "mug":
            rpy[2] = 0.0
        R = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix() @ Rotation.from_euler("xyz", rpy).as_matrix()
        tilts.append(np.degrees(np.arccos(np.clip((R @ [0.0, 1.0, 0.0])[2], -1, 1))))
    return np.array(tilts)


def _our_tilts(category: str, n: int, protocol: str) -> np.ndarray:
    """The tilt of the file's +y axis of 1000 sampled starts, in the orientation the scene gives the mesh file."""
    out = []
    for i in range(n):
        T = sample_start(category, "arbitrary", np.random.default_rng([0, i]), protocol).T
        assert abs(T[2, 3] - 1.15) < 1e-9  # held mid-air at z = 1.15
        R_file = T[:3, :3] @ UPRIGHT_R  # what Scene.add_object hands PyBullet
        out.append(np.degrees(np.arccos(np.clip((R_file @ [0.0, 1.0, 0.0])[2], -1, 1))))
    return np.array(out)


@pytest.mark.parametrize("category", ["mug", "bowl"])
def test_the_start_tilt_of_1000_arbitrary_starts_is_the_originals(category):
    ours = _our_tilts(category, 1000, "ndf-original-v1")
    ref = _original_tilts(category, 4000, np.random.default_rng(1))
    # analytically cos(tilt) = sin(roll) cos(pitch): tilt in [30, 150] deg, symmetric about 90
    assert 30.0 - 1e-6 <= ours.min() < 34.0 and 146.0 < ours.max() <= 150.0 + 1e-6
    assert abs(ours.mean() - 90.0) < 2.5 and abs(ours.mean() - ref.mean()) < 2.5
    assert abs(ours.std() - ref.std()) < 2.5
    assert ks_2samp(ours, ref).pvalue > 1e-3
    # the earlier protocol's starts (tilt on the upright frame, 0-75 deg) are told apart by the same test
    old = _our_tilts(category, 1000, "taxpose-v0-easy")
    assert old.max() < 80.0 and ks_2samp(old, ref).pvalue < 1e-6


# -- the grasp check ---------------------------------------------------------------------------------------
def _held_mug(protocol: str):
    """Trial 0 of seed 0 of the arbitrary mug benchmark: a mug held mid-air (tilted ~67 deg)."""
    scene, library = Scene("rack", 320, 240, protocol), ObjectLibrary("mug")
    rng = np.random.default_rng([0, 0, 0])
    ids = library.ids("test")
    asset = library.get(ids[rng.integers(len(ids))])
    start = sample_start("mug", "arbitrary", rng, protocol)
    scene.reset()
    hold = start_object(scene, asset, start)
    assert hold is not None
    return scene, asset, start, hold


def test_an_oracle_grasp_held_by_the_fingers_passes():
    scene, asset, start, hold = _held_mug("ndf-original-v1")
    try:
        T_hand = grasp_target(asset, asset.geometry, start.scale, scene.object_pose())
        result = run_grasp(scene, T_hand, hold)
        assert result.grasp and result.lift, result
        p, cid = scene.p, scene.cid
        left = [p.getConstraintUniqueId(i, physicsClientId=cid) for i in range(p.getNumConstraints(physicsClientId=cid))]
        assert hold not in left  # the hold was released; what remains is the fingers' gear
        assert [p.getConstraintInfo(c, physicsClientId=cid)[4] for c in left] == [p.JOINT_GEAR]
        assert scene.object_pose()[2, 3] > TABLE_TOP + 0.1  # carried by the fingers, not lying on anything
    finally:
        scene.close()


def _touching_hand(scene) -> np.ndarray:
    """A hand pointing down over the object, its closed fingertips 0.5-1.5 mm above it: a touch, no grasp."""
    p = scene.p
    lo, hi = p.getAABB(scene.object, physicsClientId=scene.cid)
    centre = (np.array(lo) + np.array(hi)) / 2
    R = np.diag([1.0, -1.0, -1.0])

    def gap(z: float) -> float:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [centre[0], centre[1], z]
        scene.robot.teleport(T, fingers=0.0)
        pts = [q for f in (9, 10) for q in p.getClosestPoints(scene.robot.body, scene.object, 0.3, linkIndexA=f,
                                                                  physicsClientId=scene.cid)]
        return min(q[8] for q in pts)

    a, b = hi[2], hi[2] + 0.3  # gap(a) < 0 < gap(b)
    for _ in range(40):
        m = (a + b) / 2
        g = gap(m)
        if 0.0005 <= g <= 0.0015:
            break
        a, b = (m, b) if g < 0.0005 else (a, m)
    assert 0.0005 <= g <= 0.0015, g
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [centre[0], centre[1], m]
    scene.robot.park()
    return T


@pytest.mark.parametrize("protocol", ["ndf-original-v1", "taxpose-v0-easy"])
def test_a_grasp_that_only_touches_the_mug_fails_once_the_hold_is_released(protocol):
    """The closed fingertips resting 1 mm above the held mug: the earlier check (a pad within 2 mm right after
    closing, the hold still on) passed it; the original's (hold released, table off, 1.6 s) fails it."""
    scene, asset, start, hold = _held_mug(protocol)
    try:
        result = run_grasp(scene, _touching_hand(scene), hold)
        if protocol == "ndf-original-v1":
            assert not result.grasp and not result.lift
            assert scene.object_pose()[2, 3] < TABLE_TOP  # it fell through the table once that was turned off
        else:
            assert result.grasp and not result.lift
    finally:
        scene.close()


# -- the slab ----------------------------------------------------------------------------------------------
def test_the_slab_is_table_shelf_urdfs():
    """Physics: a 0.27 x 0.10 m plate (collision scale 1.0 x 0.75 x 0.5 of the 0.30 x 0.15 mesh, times the
    table's 0.9), friction 0.2, on a solid hull; the cameras see only the visual (0.2025 m wide)."""
    scene = Scene("slab", 320, 240)
    p, c, body = scene.p, scene.cid, None
    try:
        body = scene.table
        lo, hi = np.array(p.getAABB(body, 0, physicsClientId=c))
        size = hi - lo
        assert abs(size[0] - 0.27) < 0.006 and abs(size[1] - 0.10125) < 0.006 and abs(hi[2] - 1.06375) < 0.003
        assert p.getDynamicsInfo(body, 0, physicsClientId=c)[1] == pytest.approx(0.2)
        assert p.getDynamicsInfo(body, -1, physicsClientId=c)[1] == pytest.approx(1.0)
        cloud = scene.capture()["anchor"]
        top = cloud[cloud[:, 2] > 1.06375 - 0.002]
        assert 0.19 < np.ptp(top[:, 0]) < 0.215 and abs(top[:, 0].mean() - 0.3875) < 0.01
        sphere = p.createCollisionShape(p.GEOM_SPHERE, radius=0.003, physicsClientId=c)

        def holds(x, y, z) -> bool:
            probe = p.createMultiBody(0, sphere, -1, [x, y, z], physicsClientId=c)
            hit = bool(p.getClosestPoints(probe, body, 0.001, linkIndexB=0, physicsClientId=c))
            p.removeBody(probe, physicsClientId=c)
            return hit

        assert holds(0.3875 + 0.125, -0.40, 1.06375 + 0.003)  # beyond what the cameras see, on the plate
        assert not holds(0.3875 + 0.145, -0.40, 1.06375 + 0.003)  # beyond the collision plate
        assert holds(0.3875, -0.436, 1.0525)  # under the plate by the wall: inside the convex hull
    finally:
        scene.close()


@pytest.mark.parametrize("category", ["bowl", "bottle"])
def test_place_demos_stand_on_the_new_slab_and_pass_their_check(category):
    """Demo generation stays valid: a bowl's or bottle's place demo stands on the plate the physics holds (it
    passed the strict check, penetration < 1 mm), inside the part of it the cameras see."""
    from taxpose_ndf.demos import demo_seed, make_demo

    scene = Scene("slab", 320, 240)
    try:
        made = [make_demo(scene, ObjectLibrary(category), "place", demo_seed(0, i, 0)) for i in range(3)]
    finally:
        scene.close()
    demos = [d for d, _ in made if d is not None]
    assert len(demos) == 3, [why for _, why in made]
    for demo in demos:
        obj, slab = demo.action_points, demo.anchor_points
        # resting on the plate's (physics) top, seen from above: the cameras look down 25°, so a rounded bowl's
        # underside (ndf-families-v2) hides its lowest centimetre or so behind its belly
        assert -0.002 < obj[:, 2].min() - 1.06475 < 0.008 + 0.15 * np.ptp(obj[:, 2])
        assert abs(obj[:, 0].mean() - 0.3875) < 0.05 and -0.46 < obj[:, 1].mean() < -0.35
        assert np.ptp(slab[:, 0]) < 0.215  # the anchor cloud is the visual slab, not the 0.27 m collision plate


# -- results.json ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def models(ndf_mug_models):
    return ndf_mug_models


def _eval(models, out, *extra):
    from taxpose_cli.cli import app

    return CliRunner().invoke(app, ["eval", "ndf", "--object", "mug", "--pose", "arbitrary", "--trials", "1",
                                    "--grasp-model", str(models["ndf.mug_grasp"]), "--place-model",
                                    str(models["ndf.mug_place"]), "-o", str(out), "--device", "cpu",
                                    "--precision", "fp32", "--no-executed", *SMALL, *extra])


def test_results_name_the_protocol_and_each_trials_start_tilt(models, tmp_path):
    out = tmp_path / "r.json"
    result = _eval(models, out)
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["protocol"] == "ndf-original-v1" and r["settings"]["protocol"] == "ndf-original-v1"
    trial = r["per_trial"][0]
    T = np.array(trial["start"])
    tilt = np.degrees(np.arccos((T[:3, :3] @ UPRIGHT_R @ [0.0, 1.0, 0.0])[2]))  # the file's +y: its up
    assert 30.0 <= trial["start_tilt_deg"] <= 150.0 and abs(trial["start_tilt_deg"] - tilt) < 1e-6
    bins = r["by_start_tilt"]
    assert list(bins) == ["0-30", "30-60", "60-90", "90-120", "120-150", "150-180"]
    assert sum(b["trials"] for b in bins.values()) == r["trials"] == 1
    assert "by start tilt" in result.output


def test_the_earlier_protocol_is_behind_a_flag_and_a_bad_one_is_refused(models, tmp_path):
    out = tmp_path / "r.json"
    result = _eval(models, out, "--protocol", "taxpose-v0-easy")
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["protocol"] == "taxpose-v0-easy" and r["per_trial"][0]["start_tilt_deg"] <= 75.0 + 1e-6
    bad = tmp_path / "bad.json"
    result = _eval(models, bad, "--protocol", "easy")
    assert result.exit_code == 2 and "--protocol" in result.output and not bad.exists()
