"""Goal sites of the placement task and the action objects (plugin taxpose_partnet)."""

from __future__ import annotations

import numpy as np
import pytest

from taxpose_partnet import action_objects as ao
from taxpose_partnet import furniture
from taxpose_partnet.goals import DEFINED, GOALS, SIDE_OFFSET, find_sites, fits, place
from taxpose_partnet.mobility import Library
from taxpose_partnet.render import Scene


@pytest.fixture(scope="module")
def scene_lib(tmp_path_factory):
    root = tmp_path_factory.mktemp("pm")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TAXPOSE_PARTNET_OBJECTS", str(root))
        scene = Scene()
        yield scene, Library()
        scene.close()


def test_defined_pairs_follow_the_paper():
    # Tables 11 – 14 have 8, 6, 6 and 5 categories
    assert [sum(g in gs for gs in DEFINED.values()) for g in GOALS] == [8, 6, 6, 5]
    assert set(DEFINED) == set(furniture.CATEGORIES)
    assert "on" not in DEFINED["table"] and "right" not in DEFINED["fridge"]


@pytest.mark.parametrize("category", furniture.CATEGORIES)
def test_goal_sites_are_collision_free_and_in_their_region(scene_lib, category):
    scene, lib = scene_lib
    for inst_id in furniture.instance_ids(category, "train")[:2] + furniture.instance_ids(category, "test")[:1]:
        inst = lib.get(inst_id)
        scene.load_anchor(inst)
        sites = find_sites(scene)
        assert {g for g, s in sites.items() if s is not None} == set(DEFINED[category]), inst_id
        static_lo, static_hi = scene.anchor_aabb("static")
        all_lo, all_hi = scene.anchor_aabb("all")
        for goal, site in sites.items():
            if site is None:
                continue
            pos = fits(scene, site, "block", 3.0)
            assert pos is not None, f"{inst_id} {goal}: a block collides at the goal"
            body = scene.add_action("block", 3.0, pos)  # an independent check: no contact within 1 mm
            try:
                assert not scene.p.getClosestPoints(body, scene.anchor.body, 0.001, physicsClientId=scene.client)
            finally:
                scene.remove(body)
            bottom = pos[2] + ao.bounds("block")[0][2] * 3.0
            if goal == "in":
                lo, hi = (np.asarray(v) for v in inst.procedural["cavity"])
                assert np.all(site.support >= lo - 0.011) and np.all(site.support <= hi + 0.011), inst_id
            elif goal == "on":  # on a top surface: standing on the anchor, nothing of it overhead
                assert bottom >= 0.5 * static_hi[2], inst_id
                assert np.all(site.support[:2] > static_lo[:2]) and np.all(site.support[:2] < static_hi[:2])
                grid = np.stack(np.meshgrid(np.linspace(-0.02, 0.02, 3), np.linspace(-0.02, 0.02, 3)), -1).reshape(-1, 2)
                tops = np.column_stack([site.support[:2] + grid, np.full(len(grid), bottom + 0.2)])
                up, _, _ = scene.rays(tops, tops + [0, 0, 3.0])
                assert not (up == scene.anchor.body).any(), f"{inst_id}: the anchor is above its 'on' site"
                down, _, hit = scene.rays(tops - [0, 0, 0.15], tops - [0, 0, 3.0])
                assert (down == scene.anchor.body).all() and np.allclose(hit[:, 2], site.support[2], atol=0.03)
            else:
                side = site.support[1] - all_hi[1] if goal == "left" else all_lo[1] - site.support[1]
                assert side == pytest.approx(SIDE_OFFSET) and bottom == pytest.approx(0.0, abs=0.01), inst_id


def test_place_drops_the_footprint_on_the_surface(scene_lib):
    scene, lib = scene_lib
    scene.load_anchor(lib.get("oven_000"))
    site = find_sites(scene, ("on",))["on"]
    for name in ("ell", "suctiontip", "disk2"):
        pos = place(scene, site, name, 2.5)
        lo, hi = ao.bounds(name)
        assert pos[2] + lo[2] * 2.5 >= site.support[2] - 1e-6
        assert np.allclose(pos[:2] + (lo[:2] + hi[:2]) / 2 * 2.5, site.support[:2])


def test_big_objects_do_not_fit_a_small_cavity(scene_lib):
    scene, lib = scene_lib
    scene.load_anchor(lib.get("table_000"))
    site = find_sites(scene, ("in",))["in"]
    assert fits(scene, site, "block", 2.0) is not None
    assert fits(scene, site, "block", 30.0) is None


@pytest.mark.parametrize("name", ao.ACTION_OBJECTS)
def test_action_meshes_match_the_clouds(name):
    cloud = ao.cloud(name)
    lo, hi = ao.bounds(name)
    ext, cext = hi - lo, cloud.max(0) - cloud.min(0)
    assert np.all(np.abs(ext / cext - 1) < 0.1), (name, ext, cext)
    assert np.all(np.abs(lo - cloud.min(0)) < 0.1 * cext)
    assert cloud.shape == (ao.CLOUD_POINTS, 3)
    low, high = ao.ACTION_OBJECTS[name].scale
    assert 2.0 <= low < high <= 4.0
    # scale 1 is ~2 – 12 cm: the clouds' size
    assert 0.005 < cext.max() < 0.15


def test_action_urdfs_load_at_scale(tmp_path):
    scene = Scene()
    try:
        for name in ao.ACTION_OBJECTS:
            urdf = ao.urdf_path(name, tmp_path)
            body = scene.p.loadURDF(str(urdf), globalScaling=3.0, physicsClientId=scene.client)
            lo, hi = scene.p.getAABB(body, -1, physicsClientId=scene.client)
            mlo, mhi = ao.bounds(name)
            assert np.allclose(np.subtract(hi, lo), (mhi - mlo) * 3.0, atol=0.01), name
    finally:
        scene.close()


def test_goal_sites_do_not_depend_on_other_pybullet_clients(scene_lib):
    """Every PyBullet call goes to the scene's own client: a scene created while other clients are open (PyBullet's
    default client 0 holding another world) finds the same goal sites."""
    import pybullet as p

    scene, lib = scene_lib
    inst = lib.get(furniture.instance_ids("drawer", "train")[0])
    scene.load_anchor(inst)
    alone = {g for g, s in find_sites(scene).items() if s is not None}
    scene.load_anchor(lib.get(furniture.instance_ids("table", "train")[0]))  # another world in this client
    other = p.connect(p.DIRECT)
    second = Scene()
    try:
        second.load_anchor(inst)
        beside = {g for g, s in find_sites(second).items() if s is not None}
    finally:
        second.close()
        p.disconnect(other)
    assert alone == beside == set(DEFINED["drawer"])


@pytest.mark.parametrize("category", ["microwave", "fridge", "drawer", "washingmachine"])
def test_drawn_sites_stay_in_their_region(scene_lib, category):
    scene, lib = scene_lib
    inst_id = furniture.instance_ids(category, "train")[1]
    inst = lib.get(inst_id)
    scene.load_anchor(inst)
    sites = find_sites(scene)
    rng = np.random.default_rng(0)
    lo, hi = (np.asarray(v) for v in inst.procedural["cavity"])
    static_lo, static_hi = scene.anchor_aabb("static")
    for goal, site in sites.items():
        if site is None:
            continue
        drawn = [site.draw(rng) for _ in range(30)]
        supports = np.array([d.support for d in drawn])
        assert len(np.unique(supports.round(3), axis=0)) > 3, f"{inst_id} {goal}: the site does not vary"
        if goal == "in":
            assert np.all(supports >= lo - 0.011) and np.all(supports <= hi + 0.011), inst_id
        elif goal == "on":
            assert np.all(supports[:, :2] > static_lo[:2]) and np.all(supports[:, :2] < static_hi[:2])
            assert np.ptp(supports[:, 2]) < 0.03 + 1e-9  # one surface level
        else:
            _, all_hi = scene.anchor_aabb("all")
            all_lo, _ = scene.anchor_aabb("all")
            side = supports[:, 1] - all_hi[1] if goal == "left" else all_lo[1] - supports[:, 1]
            assert np.all(side >= SIDE_OFFSET - 1e-9) and np.all(side <= SIDE_OFFSET + 0.1 + 1e-9)
        placed = [fits(scene, d, "block", 2.0) for d in drawn[:6]]
        assert any(p is not None for p in placed), f"{inst_id} {goal}: no drawn site takes a small block"


def test_labelled_sites_are_one_per_instance_near_the_middle(scene_lib):
    """``--site labelled``: the label depends on the instance's key and goal only, differs from instance to
    instance by a labeller's scatter of a few cm about the middle site, and stays in the region."""
    from taxpose_partnet.goals import LABEL_SPREAD

    scene, lib = scene_lib
    offsets = []
    for inst_id in furniture.instance_ids("microwave", "train")[:3] + furniture.instance_ids("oven", "train")[:3]:
        inst = lib.get(inst_id)
        scene.load_anchor(inst)
        for goal, site in find_sites(scene).items():
            if site is None:
                continue
            a, b = site.label(inst.key), site.label(inst.key)
            assert np.array_equal(a.support, b.support) and a.ceiling == b.ceiling
            assert not np.array_equal(a.support, site.label(inst.key + "x").support), f"{inst_id} {goal}"
            lo, hi = site.region[:, :2].min(axis=0), site.region[:, :2].max(axis=0)
            assert np.all(a.support[:2] >= lo) and np.all(a.support[:2] <= hi), f"{inst_id} {goal}"
            assert np.any(np.isclose(site.region[:, 2], a.support[2])), f"{inst_id} {goal}: not on a region floor"
            offsets.append(np.linalg.norm(a.support[:2] - site.support[:2]))
            assert site.label(inst.key, spread=0.0) is site
    offsets = np.array(offsets)
    assert len(offsets) >= 20
    assert (offsets > 1e-6).mean() > 0.8, "most labels move off the middle site"
    assert 0.3 * LABEL_SPREAD < offsets.mean() < 2.5 * LABEL_SPREAD, offsets.mean()
    assert offsets.max() < 5 * LABEL_SPREAD


def test_fits_refuses_a_footprint_hanging_over_an_edge(scene_lib):
    scene, lib = scene_lib
    scene.load_anchor(lib.get("oven_000"))
    site = find_sites(scene, ("on",))["on"]
    from taxpose_partnet.goals import GoalSite

    assert fits(scene, site, "block", 2.0) is not None
    static_lo, _ = scene.anchor_aabb("static")
    edge = GoalSite("on", np.array([static_lo[0], site.support[1], site.support[2]]), site.ceiling)
    assert fits(scene, edge, "block", 2.0) is None  # half its footprint over the front edge
