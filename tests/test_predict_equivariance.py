"""Exact translation equivariance of `taxpose predict` (App. B) in the default precision, the translation-
invariant farthest-point sampling under it, and `--ensemble` (K subsets, one batch, combined poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.cli import app
from taxpose_cli.inference import combine_poses, mean_rotation
from taxpose_cli.sampling import farthest_point_sample

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def shift(v):
    T = np.eye(4)
    T[:3, 3] = v
    return T


def rotation(axis, deg):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


@pytest.fixture(scope="module")
def mug_pair(tmp_path_factory):
    """A mug-sized action and a rack-sized anchor, more points than the shipped model samples, written
    as float64 .npy files away from the origin (as a camera frame puts them)."""
    d = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(3)
    a = rng.normal(size=(1400, 3)) * [0.04, 0.04, 0.05] + [0.3, -0.1, 0.9]
    b = rng.normal(size=(1600, 3)) * [0.05, 0.05, 0.2] + [0.5, 0.0, 0.8]
    return d, a, b


def predict_file(d, a, b, name, *extra):
    np.save(d / f"{name}_a.npy", a)
    np.save(d / f"{name}_b.npy", b)
    out = d / f"{name}.json"
    r = invoke("predict", d / f"{name}_a.npy", d / f"{name}_b.npy", "--task", "ndf.mug_place", "-o", out, *extra)
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text())


def test_predict_obeys_trans_b_T_trans_minus_a_in_the_default_precision(mug_pair):
    """Through the CLI, shipped place model, default precision (bf16 on an AMX CPU): moving the action by a
    and the anchor by b gives T' = Trans(b) T Trans(-a) to 1e-4 (before the float64 centring: ~0.6° and 8 mm)."""
    d, a, b = mug_pair
    base = predict_file(d, a, b, "base")
    runs = [([], base)]
    if base["precision"] != "bf16":  # a CPU without fast bf16: bf16 is checked too, asked for by name
        runs.append((["--precision", "bf16"], predict_file(d, a, b, "base16", "--precision", "bf16")))
    rng = np.random.default_rng(11)
    for extra, ref in runs:
        T = np.asarray(ref["transform"])
        for i in range(3):
            va, vb = (rng.normal(size=3) for _ in range(2))
            va *= rng.uniform(0.05, 0.5) / np.linalg.norm(va)
            vb *= rng.uniform(0.05, 0.5) / np.linalg.norm(vb)
            moved = predict_file(d, a + va, b + vb, f"moved{i}", *extra)
            assert moved["precision"] == ref["precision"]
            expected = shift(vb) @ T @ shift(-va)
            T2 = np.asarray(moved["transform"])
            assert np.abs(T2[:3, :3] - expected[:3, :3]).max() < 1e-4, (i, T2, expected)
            assert np.abs(T2[:3, 3] - expected[:3, 3]).max() < 1e-4, (i, T2, expected)


def test_an_ensemble_is_equivariant_too(mug_pair):
    d, a, b = mug_pair
    T = np.asarray(predict_file(d, a, b, "ens", "--ensemble", "3", "--combine", "robust")["transform"])
    va, vb = np.array([0.31, -0.22, 0.17]), np.array([-0.4, 0.05, 0.2])
    T2 = np.asarray(predict_file(d, a + va, b + vb, "ens_moved", "--ensemble", "3", "--combine", "robust")["transform"])
    assert np.abs(T2 - shift(vb) @ T @ shift(-va)).max() < 1e-4


@pytest.mark.parametrize("offset", [0.5, 30.0])
def test_farthest_point_sampling_is_translation_invariant(offset):
    """The same points (by index, in the same order) whatever the cloud's position; the start too."""
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(3000, 3)) * 0.05
    # a regular grid has many equal distances: ties must break the same way wherever the grid is
    grid = np.stack(np.meshgrid(*[np.linspace(-0.05, 0.05, 12)] * 3), -1).reshape(-1, 3)
    v = rng.normal(size=3)
    v *= offset / np.linalg.norm(v)
    for pts in (cloud, grid):
        here = farthest_point_sample([pts], 256, np.random.default_rng(5))[0]
        there = farthest_point_sample([pts + v], 256, np.random.default_rng(5))[0]
        assert np.abs((there.astype(np.float64) - v) - here).max() < 1e-5 * max(1.0, offset)
        start = farthest_point_sample([pts, pts + v], 64, np.random.default_rng(0), start=np.array([7, 7]))
        assert np.allclose(start[0, 0], pts[7], atol=1e-7) and np.abs(start[1] - (start[0] + v)).max() < 1e-5 * offset


def test_chordal_mean_and_robust_combination():
    rng = np.random.default_rng(1)
    R0 = rotation(rng.normal(size=3), 40)
    # symmetric rotations about R0 (±θ about two axes): their chordal mean is R0 exactly
    Rs = [R0 @ rotation(ax, s * 12) for ax in ([1, 0, 0], [0, 1, 1]) for s in (1, -1)]
    assert np.abs(mean_rotation(np.stack(Rs)) - R0).max() < 1e-12
    M = mean_rotation(rng.normal(size=(5, 3, 3)))
    assert np.abs(M @ M.T - np.eye(3)).max() < 1e-12 and np.linalg.det(M) > 0
    pts = rng.normal(size=(200, 3)) * 0.05
    T = np.stack([np.eye(4)] * 5)
    for j in range(5):
        T[j, :3, :3] = Rs[j % 4] if j < 4 else R0
        T[j, :3, 3] = [0.1, 0.2, 0.3]
    out, rms = combine_poses(T, pts)
    assert np.abs(out[:3, :3] - R0).max() < 1e-12 and np.allclose(out[:3, 3], [0.1, 0.2, 0.3])
    assert rms.shape == (5,) and rms[4] < 1e-12 < rms[0]
    outlier = T.copy()
    outlier[2, :3, :3] = rotation([0, 0, 1], 170) @ R0
    outlier[2, :3, 3] += [0.5, 0.0, 0.0]
    plain, _ = combine_poses(outlier, pts)
    robust, rms = combine_poses(outlier, pts, "robust")
    rest = combine_poses(np.delete(outlier, 2, axis=0), pts)[0]
    assert np.abs(robust - rest).max() < 1e-12  # the outlier was the one dropped
    assert np.abs(plain - rest).max() > 0.05 and int(np.argmax(rms)) == 2


def test_ensemble_is_the_combination_of_the_seeds_it_names(mug_pair):
    """--ensemble 3 --seed 4 (one batch of 3) = the mean of the single predictions of seeds 4, 5, 6 (fp32:
    the batch changes nothing but rounding); --ensemble 1 is the single prediction."""
    d, a, b = mug_pair
    singles = [np.asarray(predict_file(d, a, b, f"s{s}", "--seed", s, "--precision", "fp32")["transform"])
               for s in (4, 5, 6)]
    assert max(np.abs(singles[0] - s).max() for s in singles[1:]) > 1e-4  # the subsets do differ
    rec = predict_file(d, a, b, "e3", "--seed", 4, "--ensemble", 3, "--precision", "fp32")
    assert rec["ensemble"]["seeds"] == [4, 5, 6] and len(rec["ensemble"]["member_rms_m"]) == 3
    # combined in the frame centred on the action's mean, as the Predictor does
    c_a, c_b = a.mean(axis=0), b.mean(axis=0)
    centred = np.stack([shift(-c_b) @ T @ shift(c_a) for T in singles])
    expected = shift(c_b) @ combine_poses(centred, a - c_a)[0] @ shift(-c_a)
    assert np.abs(np.asarray(rec["transform"]) - expected).max() < 1e-4
    one = predict_file(d, a, b, "e1", "--seed", 4, "--ensemble", 1, "--precision", "fp32")
    assert "ensemble" not in one and np.abs(np.asarray(one["transform"]) - singles[0]).max() < 1e-12


@pytest.mark.parametrize("args, message", [(["--ensemble", "0"], "--ensemble"), (["--ensemble", "100"], "--ensemble"),
                                           (["--combine", "median"], "--combine")])
def test_bad_ensemble_options_give_one_line_and_exit_2(mug_pair, args, message):
    """A bad --ensemble is one line; a --combine outside its choices is refused by the parser (exit 2, its
    usage block naming the choices)."""
    d, a, b = mug_pair
    np.save(d / "x_a.npy", a)
    np.save(d / "x_b.npy", b)
    r = invoke("predict", d / "x_a.npy", d / "x_b.npy", "--task", "ndf.mug_place", "-o", d / "x.json", *args)
    assert r.exit_code == 2 and message in r.output, r.output
    if message == "--combine":
        assert "'median' is not one of 'mean', 'robust'" in r.output
    else:
        assert len(r.output.strip().splitlines()) == 1, r.output
    assert not (d / "x.json").exists()


def test_bench_ensemble_measures_spread_and_errors_per_k(tmp_path, tiny_dataset):
    """The spread measurement (python -m taxpose_cli.bench_ensemble) on a tiny untrained model: every pair and
    K has its row, single predictions of different seeds do differ, the JSON is written."""
    from conftest import untrained_checkpoint
    from taxpose_cli.bench_ensemble import main, measure

    ckpt = untrained_checkpoint(tmp_path / "m.pt", "test.place")
    res = measure(tiny_dataset, "test.place", ckpt, ks=(1, 3), repeats=3)
    assert [(r["pair"], r["k"]) for r in res["rows"]] == [(i, k) for i in range(3) for k in (1, 3)]
    for r in res["rows"]:
        assert r["spread_deg"] >= 0 and r["spread_m"] >= 0 and r["s_per_prediction"] > 0
        assert r["rot_err_deg"][0] <= r["rot_err_deg"][1] <= r["rot_err_deg"][2]
    assert max(r["spread_deg"] for r in res["rows"] if r["k"] == 1) > 0
    main([str(tiny_dataset), "--task", "test.place", "--model", str(ckpt), "--ks", "1,2", "--repeats", "2",
          "--json", str(tmp_path / "s.json")])
    assert len(json.loads((tmp_path / "s.json").read_text())["rows"]) == 6
