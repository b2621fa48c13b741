"""The NDF benchmark: per trial a test instance, its clouds, the grasp model's pose (executed), the place
model's pose (teleported), and the metrics of ``../shared/notes/ndf-protocol.md``.

Trial ``i`` draws everything from ``default_rng([seed, i, attempt])`` and rebuilds its scene, so a trial is
the same whatever the number of workers or the trials around it. ``attempt`` > 0 only when the object's
cloud had fewer than 1024 points (the trial is re-drawn and the re-draw counted).
Frames: for grasp the action is the gripper (parked at a known hand pose H0) and the anchor the object, so
the hand goes to T_grasp · H0; for place the action is the object (pose T0) and the hand is out of the way,
so the object is teleported to T_place · T0.
With ``settings["executed"]`` (the CLI's default; off when the key is absent) a grasped object is also
carried along a planned path to T_place · T0 and released (:mod:`taxpose_ndf.execute`): the simulation is
saved right after the grasp's lift, the teleported place runs as before, then the saved state is restored
for the executed place, so the teleport's figures do not depend on the option.
With ``settings["replay"]`` (a results.json of the same scenes) each trial's recorded predictions stand in
for the models: the simulation and the executed place run again on fixed poses. With ``settings["oracle"]``
the demos' own targets (``demos.grasp_target``, ``demos.place_target``) stand in for the two models' predictions (no checkpoints are loaded): a check of the frames and of the benchmark's
physics, whose figures are the ceiling a model can reach.
``settings["protocol"]`` (default ``ndf-original-v1``, see :mod:`taxpose_ndf.checks` and :mod:`taxpose_ndf.scene`)
picks the starts, the grasp check and the slab; ``taxpose-v0-easy`` is the earlier, easier benchmark.
``settings["fingers"]`` (default ``ndf``, the original's) is the Panda fingers' collision model for the whole
trial, grasp and carry (:mod:`taxpose_cli.planning.panda`); ``franka`` is the manufacturer's flat rubber tips.
With ``settings["grasp_twins"]`` the predicted hand pose or one of its twins is grasped, whichever the arm
reaches better (:func:`taxpose_ndf.execute.choose_grasp_twin`; recorded per trial): its turn by 180° about the
approach axis and, for a bottle, both spun about the bottle's axis as fitted to the cameras' cloud of it
(``settings["grasp_spins"]`` steps, default SPINS; 0 or 1: no spins).
Each trial records ``start_tilt_deg``, the angle between the object's own up axis and world +z at the start;
the summary gives success by 30° start-tilt bins (``by_start_tilt``).
Sensor realism: ``settings["depth_noise"]`` (the fields of :class:`taxpose_cli.sensor.DepthNoise`) corrupts every
camera's depth image, from the trial's own stream NOISE_STREAM; ``settings["unsegmented"]`` gives the models
not the simulator's masks but the cameras' whole scene (less the robot) split by :func:`segment_trial`, the
rule fixed for the task, and records the split's point precision and recall against the masks per trial.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import numpy as np

from taxpose_cli.geometry import apply_transform

from taxpose_ndf.checks import TILT_BINS, run_grasp, run_place, sample_start, start_object, start_tilt_deg, tilt_bin
from taxpose_ndf.demos import ANCHOR
from taxpose_ndf.execute import EXECUTED_KINDS, ExecuteSettings
from taxpose_ndf.scene import CLOUD_POINTS, DEFAULT_PROTOCOL, sample_cloud

THRESHOLDS = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05)
GRASP_DEFINITION = {
    "ndf-original-v1": "close (force 50, 0.2 s), remove the mid-air hold, wait 0.8 s, turn the object-table "
                       "collisions off, wait 0.8 s: a finger pad within 2 mm of the object (the fingers alone "
                       "hold it)",
    "taxpose-v0-easy": "a finger pad within 2 mm of the object 0.8 s after closing (force 50), while the hold "
                       "or the table may still carry it",
}
MAX_REDRAWS = 20
PLACE_KINDS = ("penetrates", "falls", "misses")
ORACLE_STREAM, PLAN_STREAM, NOISE_STREAM = 1, 2, 3  # extra words of a trial's seed sequence (its own rng is left as it was)
_state: dict = {}


def load_predictor(path: Path, task: str, device: str = "auto", precision: str = "auto", seed: int = 0,
                   ensemble: int = 1):
    """A :class:`taxpose_cli.inference.Predictor` for ``task``; any other task is refused."""
    from taxpose_cli.inference import Predictor
    from taxpose_cli.errors import TaxposeError

    pred = Predictor(Path(path), device, precision, seed, task, ensemble)
    if pred.model_info["task"] != task:
        raise TaxposeError(path, f"checkpoint is for task {pred.model_info['task'] or '(none)'!r}, not {task!r}")
    if pred.cfg.model.num_goals:
        raise TaxposeError(path, "a goal-conditioned model; the NDF tasks have no goals")
    return pred


def _init(settings: dict) -> None:
    import torch

    from taxpose_ndf.objects import ObjectLibrary
    from taxpose_ndf.scene import Scene

    if settings["workers"] > 1:
        torch.set_num_threads(1)
    c = settings["object"]
    _state.clear()
    scene = Scene(ANCHOR[c], settings["width"], settings["height"], settings.get("protocol", DEFAULT_PROTOCOL),
                  settings.get("fingers", "ndf"))
    _state.update(settings=settings, scene=scene,
                  library=ObjectLibrary(c, settings["objects"]))
    if settings.get("replay"):
        path = Path(settings["replay"])
        _state["replay"] = {r["trial"]: r for r in check_replay(load_replay(path), path, settings)}
    elif not settings.get("oracle"):
        k = settings.get("ensemble", 1)
        _state.update(grasp=load_predictor(settings["grasp_model"], f"ndf.{c}_grasp", settings["device"],
                                           settings["precision"], model_seed(settings), k),
                      place=load_predictor(settings["place_model"], f"ndf.{c}_place", settings["device"],
                                           settings["precision"], model_seed(settings), k))


REPLAY_MATCH = ("object", "pose", "split", "seed", "protocol", "width", "height", "objects")
EXECUTE_KEYS = ("hold", "carry_grip", "guarded", "carry_mass", "arm", "release_table")  # settings -> ExecuteSettings


def execute_settings(settings: dict) -> dict:
    """The executed place's ExecuteSettings fields from an eval's ``settings``: those it names, else the defaults
    (results made before an option have no key for it)."""
    return {k: settings.get(k, getattr(ExecuteSettings, k)) for k in EXECUTE_KEYS}


def load_replay(path: Path) -> dict:
    """An earlier results.json of `taxpose eval ndf`, for ``--replay``; a clear error names a file that is not one."""
    import json

    from taxpose_cli.errors import TaxposeError

    try:
        old = json.loads(Path(path).read_text())
        old["per_trial"], old["settings"]["grasp_model"], old["settings"]["place_model"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise TaxposeError(path, f"not a results.json of `taxpose eval ndf` ({err})") from None
    return old


def check_replay(old: dict, path: Path, settings: dict) -> list[dict]:
    """The trials of the replayed results ``old`` (read from ``path``): it must have been run with the same
    object, pose, split, seed, protocol, cameras and objects, on at least as many trials, so that each trial
    draws the same scene. A clear error names the file otherwise."""
    from taxpose_cli.errors import TaxposeError

    for key in REPLAY_MATCH:
        if old["settings"].get(key) != settings.get(key):
            raise TaxposeError(path, f"was run with {key} {old['settings'].get(key)!r}, this replay with "
                                     f"{settings.get(key)!r}: its trials are other scenes")
    if len(old["per_trial"]) < settings["trials"]:
        raise TaxposeError(path, f"has {len(old['per_trial'])} trials, fewer than --trials {settings['trials']}")
    return old["per_trial"]


def replay_poses(rec: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The replayed file's predicted (T_grasp, T_place) for the trial ``rec`` just drawn; an error if that
    file's trial was another scene (instance, scale or start)."""
    from taxpose_cli.errors import TaxposeError

    old = _state["replay"].get(rec["trial"])
    same = (old is not None and old["instance"] == rec["instance"] and old["attempts"] == rec["attempts"]
            and np.allclose(old["start"], rec["start"], atol=1e-9) and abs(old["scale"] - rec["scale"]) < 1e-12)
    if not same:
        raise TaxposeError(_state["settings"]["replay"], f"trial {rec['trial']} is another scene there "
                                                         f"({old and old['instance']}, not {rec['instance']})")
    pose = lambda k: None if old[k] is None else np.asarray(old[k], dtype=np.float64)  # noqa: E731
    predicted = (old.get("grasp_twin") or {}).get("predicted")  # a twin was grasped: the model's own grasp
    return (pose("T_grasp") if predicted is None else np.asarray(predicted, dtype=np.float64)), pose("T_place")


def model_seed(settings: dict) -> int:
    """The seed of the models' farthest-point sampling: ``settings["model_seed"]``, else the trials' seed."""
    return int(settings.get("model_seed", settings["seed"]))


def _predict(pred, action: np.ndarray, anchor: np.ndarray) -> np.ndarray | None:
    T = pred.pose(action, anchor, None, "action cloud", "anchor cloud")
    return T if np.isfinite(T).all() else None


def stream_sequence(seed: int, index: int, attempt: int, stream: int) -> np.random.SeedSequence:
    """The seed sequence of one more random stream of trial ``index`` (draw ``attempt``), independent of the
    trial's own rng (``default_rng([seed, index, attempt])``)."""
    return np.random.SeedSequence([seed, index, attempt, stream])


def trial_seed(rec: dict, stream: int) -> int:
    """A seed (< 2**31) for one more random stream of the trial ``rec`` (:func:`stream_sequence`)."""
    words = stream_sequence(_state["settings"]["seed"], rec["trial"], rec["attempts"] - 1, stream)
    return int(words.generate_state(1)[0] & 0x7FFFFFFF)


def oracle_poses(rec: dict, T_obj: np.ndarray, H0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The demos' targets as the two 'predictions': (T_grasp, T_place), in the models' frames (module doc)."""
    from taxpose_ndf.demos import estimate_geometry, grasp_target, place_target

    asset = _state["library"].get(rec["instance"])
    geometry = asset.geometry or estimate_geometry(asset)
    rng = np.random.default_rng(trial_seed(rec, ORACLE_STREAM))
    T_grasp = grasp_target(asset, geometry, rec["scale"], T_obj) @ np.linalg.inv(H0)
    T_place = place_target(asset, geometry, rec["scale"], rng, _state["scene"].protocol) @ np.linalg.inv(T_obj)
    return T_grasp, T_place


def depth_noise(settings: dict):
    """The trial's :class:`taxpose_cli.sensor.DepthNoise`, or None (no ``depth_noise`` setting)."""
    from taxpose_cli.sensor import DepthNoise

    d = settings.get("depth_noise")
    return DepthNoise(**d) if d else None


def capture(scene, settings: dict, index: int, attempt: int) -> dict:
    """The cameras' clouds of trial ``index`` (draw ``attempt``), with the depth noise of the settings, drawn from
    the trial's NOISE_STREAM (the trial's own rng is not touched), and the whole scene when unsegmented."""
    noise = depth_noise(settings)
    rng = None if noise is None else np.random.default_rng(stream_sequence(settings["seed"], index, attempt,
                                                                           NOISE_STREAM))
    return scene.capture(noise, rng, full=bool(settings.get("unsegmented") or settings.get("save_scenes")))


def segment_trial(clouds: dict, category: str, where: str):
    """Split the scene the cameras saw (``capture(full=True)``) by the task's fixed rule: the table's box
    above its top, the table plane removed, the object the cluster nearest the middle of the start region
    (5 cm above the table), the anchor everything else. Returns (object points, anchor points, record).
    The gripper's cloud is the robot's mask, cleaned (:func:`gripper_from_kinematics`)."""
    from taxpose_cli.segmentation import Selection, SegmentSettings, precision_recall, segment_scene
    from taxpose_ndf.checks import START
    from taxpose_ndf.scene import SCENE_LABELS, TABLE_TOP, TABLE_X, TABLE_Y

    (x0, x1), (y0, y1), _ = START[category]
    near = ((x0 + x1) / 2, (y0 + y1) / 2, TABLE_TOP + 0.05)
    settings = SegmentSettings(crop=((TABLE_X[0], TABLE_Y[0], TABLE_TOP - 0.02), (TABLE_X[1], TABLE_Y[1], TABLE_TOP + 0.8)))
    seg = segment_scene(clouds["scene"], settings, Selection(action="near", action_point=near), where)
    labels = clouds["scene_labels"]
    record = {"object": precision_recall(seg.action, labels == SCENE_LABELS["object"]),
              "anchor": precision_recall(seg.anchor, labels == SCENE_LABELS["anchor"]),
              "clusters": len(seg.report["clusters"])}
    return clouds["scene"][seg.action], clouds["scene"][seg.anchor], record


GRIPPER_RADIUS, GRIPPER_CENTRE = 0.15, 0.06  # m: a ball around the hand, GRIPPER_CENTRE along its approach axis


def gripper_from_kinematics(points: np.ndarray, H_hand: np.ndarray) -> np.ndarray:
    """The gripper's cloud as a real system takes it from the robot's mask without the simulator's help: the
    masked points within GRIPPER_RADIUS of the hand (its pose known from the kinematics), then statistical
    outlier removal, which drops the flying pixels that the mask's edge carries into the air."""
    from taxpose_cli.segmentation import statistical_inliers

    centre = H_hand[:3, 3] + GRIPPER_CENTRE * H_hand[:3, 2]
    near = points[np.linalg.norm(points - centre, axis=1) <= GRIPPER_RADIUS]
    return near[statistical_inliers(near)] if len(near) > 20 else near


def draw_trial(index: int):
    """The trial's scene, drawn until the object's cloud has enough points: (rng, record, clouds, hold)."""
    s, scene, library = _state["settings"], _state["scene"], _state["library"]
    ids = library.ids(s.get("split", "test"))
    for attempt in range(MAX_REDRAWS):
        rng = np.random.default_rng([s["seed"], index, attempt])
        instance = ids[rng.integers(len(ids))]
        start = sample_start(s["object"], s["pose"], rng, scene.protocol)
        scene.reset()
        hold = start_object(scene, library.get(instance), start)
        clouds = capture(scene, s, index, attempt)
        if len(clouds["object"]) >= CLOUD_POINTS:
            record = {"trial": index, "attempts": attempt + 1, "instance": instance, "scale": start.scale,
                      "start": start.T.tolist(), "start_tilt_deg": start_tilt_deg(scene.object_pose()),
                      "points": {k: len(v) for k, v in clouds.items()}}
            return rng, record, clouds, hold
    from taxpose_cli.errors import TaxposeError

    raise TaxposeError(None, f"trial {index}: the object's cloud had fewer than {CLOUD_POINTS} points in "
                             f"{MAX_REDRAWS} draws (cameras at {s['width']}x{s['height']})")


def run_trial(index: int) -> dict:
    from taxpose_ndf.execute import resume_after_grasp, run_executed_place

    t0 = time.perf_counter()
    s, scene = _state["settings"], _state["scene"]
    rng, rec, clouds, hold = draw_trial(index)
    if s.get("save_scenes"):  # what the cameras saw, less the robot: `taxpose segment`'s input
        from taxpose_cli.cloud_io import write_cloud

        write_cloud(Path(s["save_scenes"]) / f"trial_{index:03d}_scene.ply", clouds["scene"])
    usable = True
    if s.get("unsegmented"):
        from taxpose_cli.errors import TaxposeError

        try:
            seen_obj, seen_anchor, rec["segmentation"] = segment_trial(clouds, s["object"], f"trial {index}")
        except TaxposeError as err:  # the split refused the scene: the models get nothing to act on
            rec["segmentation"] = {"error": str(err)}
            usable = False
        if usable and min(len(seen_obj), len(seen_anchor)) < 3:
            rec["segmentation"]["error"] = "a cluster with fewer than 3 points"
            usable = False
        if usable:
            clouds = {**clouds, "object": seen_obj, "anchor": seen_anchor,
                      "gripper": gripper_from_kinematics(clouds["gripper"], scene.robot.hand_pose())}
    obj, anchor, gripper = (sample_cloud(clouds[k], CLOUD_POINTS, rng) if usable or k == "gripper" else None
                            for k in ("object", "anchor", "gripper"))
    T_obj, H0 = scene.object_pose(), scene.robot.hand_pose()
    given = oracle_poses(rec, T_obj, H0) if s.get("oracle") else (replay_poses(rec) if s.get("replay") else None)
    T_g = given[0] if given else (_predict(_state["grasp"], gripper, obj) if usable else None)
    T_p = given[1] if given else (_predict(_state["place"], obj, anchor) if usable else None)
    if T_g is not None and s.get("grasp_twins"):
        from taxpose_ndf.execute import (AXIS_RESIDUAL, REVOLUTION, SPINS, axis_of_revolution, choose_grasp_twin,
                                         chooser_arm, twin_checker)

        axis, spins = None, s.get("grasp_spins", SPINS)
        if s["object"] in REVOLUTION and spins > 1 and usable:  # the axis from what the cameras saw, not the simulator
            axis = axis_of_revolution(clouds["object"], REVOLUTION[s["object"]])
            if axis["residual"] > AXIS_RESIDUAL:
                rec["grasp_axis_refused"], axis = axis["residual"], None
        fingers = scene.robot.fingers
        H, rec["grasp_twin"] = choose_grasp_twin(chooser_arm(scene.robot.joints(), fingers), T_g @ H0, T_p,
                                                 scene.anchor, checker=twin_checker(fingers)
                                                 if s.get("arm") == "planned" else None,
                                                 axis=axis, spins=spins)
        if rec["grasp_twin"]["chosen"]:  # the prediction kept exactly: a grasp's physics tells 1e-16 apart
            rec["grasp_twin"]["predicted"] = T_g.tolist()  # T_grasp is the twin grasped; a replay starts from this
            T_g = H @ np.linalg.inv(H0)
    if T_g is None:
        grasp = {"grasp": False, "lift": False, "ik_error": float("nan")}
    else:
        grasp = run_grasp(scene, T_g @ H0, hold).to_dict()
    if hold is not None and T_g is None:
        scene.p.removeConstraint(hold, physicsClientId=scene.cid)
    executed = s.get("executed", False)
    saved = scene.p.saveState(physicsClientId=scene.cid) if executed and grasp["grasp"] else None
    if T_p is None:
        place = {"place": False, "strict": False, "penetration": 0.0, "touched": False}
        kind = "misses"
    else:
        result = run_place(scene, T_p @ T_obj, s["object"])
        place, kind = result.to_dict(), result.kind()
    if executed:
        t1 = time.perf_counter()
        if saved is None:
            mp = {"place": False, "kind": "no_grasp"}
        elif T_p is None:
            mp = {"place": False, "kind": "misses"}
        else:  # back to the moment after the grasp's lift, then carry the object there
            scene.p.restoreState(saved, physicsClientId=scene.cid)
            resume_after_grasp(scene)
            axis = None
            if s.get("place_turns") and scene.anchor == "rack":  # the peg's axis from the rack's cloud
                from taxpose_ndf.execute import contact_cylinder

                axis = contact_cylinder(clouds["anchor"], apply_transform(T_p, clouds["object"]))
            elif s.get("slab_turns") and scene.anchor == "slab":  # the slab's normal from its cloud
                from taxpose_ndf.execute import contact_plane

                axis = contact_plane(clouds["anchor"], apply_transform(T_p, clouds["object"]))
            how = ExecuteSettings(**execute_settings(s))
            mp = run_executed_place(scene, s["object"], T_p @ T_obj, clouds["object"], T_obj, clouds["anchor"],
                                    trial_seed(rec, PLAN_STREAM), how, axis).to_dict()
        if saved is not None:
            scene.p.removeState(saved, physicsClientId=scene.cid)
        mp["seconds"] = time.perf_counter() - t1
    if s["render"]:
        from taxpose_cli.render import render_cross_pose

        folder = Path(s["render"])
        if T_g is not None:
            render_cross_pose(folder / f"trial_{index:03d}_grasp.png", obj, gripper,
                              apply_transform(T_g, gripper), title=f"trial {index}: grasp")
        if T_p is not None:
            render_cross_pose(folder / f"trial_{index:03d}_place.png", anchor, obj,
                              apply_transform(T_p, obj), title=f"trial {index}: place")
    outcome = "success" if grasp["grasp"] and place["place"] else ("no_grasp" if not grasp["grasp"] else kind)
    rec.update(grasp=grasp["grasp"], lift=grasp["lift"], ik_error=grasp["ik_error"], place=place["place"],
               place_strict=place["strict"], penetration=place["penetration"], place_kind=kind, outcome=outcome,
               T_grasp=None if T_g is None else T_g.tolist(), T_place=None if T_p is None else T_p.tolist())
    if executed:
        rec.update(place_mp=mp["place"], place_mp_kind=mp["kind"], executed=mp,
                   outcome_mp="success" if grasp["grasp"] and mp["place"] else mp["kind"])
    rec["seconds"] = time.perf_counter() - t0
    return rec


def summarize(records: list[dict], settings: dict) -> dict:
    """The metrics: Grasp, Place, Overall (+ lift and strict figures), Place@t / Overall@t, failure counts."""
    n = len(records)
    col = lambda k: np.array([bool(r[k]) for r in records])  # noqa: E731
    g, lift, pl, strict = col("grasp"), col("lift"), col("place"), col("place_strict")
    pen = np.array([r["penetration"] for r in records])
    mean = lambda a: float(a.mean()) if n else 0.0  # noqa: E731
    outcomes = Counter(r["outcome"] for r in records)
    c = settings["object"]
    bins = [tilt_bin(r["start_tilt_deg"]) for r in records]
    by_tilt = {}
    for lo, hi in zip(TILT_BINS, TILT_BINS[1:]):
        name = f"{lo}-{hi}"
        m = np.array([b == name for b in bins], dtype=bool)
        k = int(m.sum())
        by_tilt[name] = {"trials": k, **({key: float(a[m].mean()) for key, a in
                                         (("grasp", g), ("place", pl), ("overall", g & pl))} if k else
                                        {"grasp": None, "place": None, "overall": None})}
    out = {
        "protocol": settings.get("protocol", DEFAULT_PROTOCOL), "fingers": settings.get("fingers", "ndf"),
        "task": f"ndf.{c}", "tasks": {"grasp": f"ndf.{c}_grasp", "place": f"ndf.{c}_place"}, "object": c,
        "pose": settings["pose"], "split": settings.get("split", "test"), "trials": n, "seed": settings["seed"],
        "grasp": mean(g), "place": mean(pl), "overall": mean(g & pl),
        "lift": mean(lift), "overall_lift": mean(lift & pl),
        "place_strict": mean(strict), "overall_strict": mean(g & strict),
        "place_at": {f"{t:.2f}": mean(pl & (pen <= t)) for t in THRESHOLDS},
        "overall_at": {f"{t:.2f}": mean(g & pl & (pen <= t)) for t in THRESHOLDS},
        "outcomes": {k: outcomes.get(k, 0) for k in ("success", "no_grasp", *PLACE_KINDS)},
        "failures": {k: outcomes.get(k, 0) for k in ("no_grasp", *PLACE_KINDS)},
        "place_outcomes": {k: sum(r["place_kind"] == k for r in records) for k in ("success", *PLACE_KINDS)},
        "redrawn": int(sum(r["attempts"] - 1 for r in records)),
        "start_tilt_deg": {"mean": float(np.mean([r["start_tilt_deg"] for r in records])) if n else None,
                           "min": float(min(r["start_tilt_deg"] for r in records)) if n else None,
                           "max": float(max(r["start_tilt_deg"] for r in records)) if n else None},
        "by_start_tilt": by_tilt,
        "definitions": {
            "protocol": "ndf-original-v1: the original NDF benchmark's starts, grasp check and slab; "
                        "taxpose-v0-easy: this project's earlier, easier one (see the plugin README)",
            "fingers": "the Panda fingers' collision model, grasp and carry: ndf (pybullet_data's finger.obj, the "
                       "original benchmark's) or franka (franka_description's boxes, a flat rubber tip)",
            "grasp": GRASP_DEFINITION[settings.get("protocol", DEFAULT_PROTOCOL)],
            "lift": "grasp, then after a 0.15 m lift the object rose more than 0.075 m and a pad is still within "
                    "2 mm (the hand's motion, not only gravity, must not shake it out)",
            "start_tilt_deg": "per trial: the angle between the object's own up axis and world +z at the start; "
                              "by_start_tilt: grasp, place, overall over the trials in each 30-degree bin",
            "place": "the object touches the rack/slab 480 steps after the teleport (table collisions off)",
            "place_strict": "mug: touching the peg; bowl/bottle: upright on the slab, off the table and floor",
            "place_at": "place and penetration at the teleport <= t (m)",
            "outcomes": "one per trial: success (grasp and place), no_grasp, or the place failure: penetrates "
                        "(began >= 1 cm inside the anchor), falls (touched it, then fell), misses (never touched "
                        "it: for a mug, the handle missed the peg)",
            "redrawn": "trials re-drawn because the object's cloud had fewer than 1024 points",
        },
    }
    out["depth_noise"] = settings.get("depth_noise")
    if settings.get("unsegmented"):
        segs = [r["segmentation"] for r in records]
        done = [g for g in segs if "error" not in g]
        avg = lambda role, k: float(np.mean([g[role][k] for g in done])) if done else None  # noqa: E731
        out["segmentation"] = {"trials": len(segs), "refused": len(segs) - len(done),
                               **{role: {k: avg(role, k) for k in ("precision", "recall")}
                                  for role in ("object", "anchor")}}
        out["definitions"]["segmentation"] = (
            "unsegmented: the cameras' scene (less the robot) split by `taxpose segment`'s pipeline with the "
            "task's rule (segment_trial); precision and recall of the object's and the anchor's points against "
            "the simulator's masks, means over the trials it did not refuse; a refused trial fails")
    if settings.get("depth_noise"):
        out["definitions"]["depth_noise"] = (
            "per camera pixel: Gaussian depth error of sigma (m) at 1 m growing with depth squared, a fraction "
            "dropout of pixels dropped, and at depth edges (a jump over edge m) a fraction flying of pixels "
            "blended toward the neighbour's depth (taxpose_cli.sensor)")
    out.update(place_mp=None, overall_mp=None)
    if settings.get("executed"):
        tried = [r for r in records if r["place_mp_kind"] != "no_grasp"]
        mp = col("place_mp")
        outcomes_mp = Counter(r["outcome_mp"] for r in records)
        seconds = [r["executed"]["seconds"] for r in tried]
        out.update(
            place_mp=float(np.mean([r["place_mp"] for r in tried])) if tried else 0.0,
            overall_mp=mean(g & mp),
            overall_mp_strict=mean(g & np.array([bool(r["place_mp"] and r["executed"]["strict"]) for r in records])),
            outcomes_mp={k: outcomes_mp.get(k, 0) for k in ("success", "no_grasp", *EXECUTED_KINDS)},
            failures_mp={k: outcomes_mp.get(k, 0) for k in ("no_grasp", *EXECUTED_KINDS)},
            executed={"attempted": len(tried), **execute_settings(settings),
                      "seconds_mean": float(np.mean(seconds)) if seconds else 0.0,
                      "steps_mean": float(np.mean([r["executed"].get("steps", 0) for r in tried])) if tried else 0.0})
        if settings.get("guarded"):  # how often the guarded approach stopped short of the prediction
            short = [(r["executed"].get("plan") or {}).get("guarded") or 0.0 for r in tried]
            out["executed"]["guarded_trials"] = sum(d > 0 for d in short)
        if settings.get("place_turns") or settings.get("slab_turns"):  # how often a turn about the peg (or the
            # slab's normal) was carried instead of the prediction
            turned = [r["executed"].get("place_turn") or {} for r in tried]
            out["executed"]["place_turns"] = {
                "turned": sum(t.get("chosen_deg") not in (None, 0.0) for t in turned),
                "axis_refused": sum("refused" in t.get("axis", {}) for t in turned),
                "tries_mean": float(np.mean([len(t.get("tried", [])) for t in turned])) if turned else 0.0}
        out["definitions"].update(
            place_mp="executed place, over the trials with a grasp: the object carried along a planned path (OMPL "
                     "RRTConnect + FCL on meshes from the dense clouds, to a pre-place pose, then a straight "
                     "approach) to the predicted pose (or, with place_turns, a turn of it about the peg; with "
                     "slab_turns, about the slab's normal), released, "
                     "960 steps; success if it touches the rack/slab and not the floor (release_table off, as the "
                     "original: the table's collisions with the object off through the wait; solid: and not the "
                     "table)",
            overall_mp="grasp and executed place, over all trials (overall_mp_strict: and the strict place check)",
            outcomes_mp="one per trial: success, no_grasp, a planner status (start_in_collision, "
                        "goal_in_collision: the goal > 1 cm inside the reconstructions or no free pre-place pose, "
                        "no_path), unreachable (no continuous IK solution for the arm, or none at the goal), "
                        "dropped (not in the fingers at the end of the carry), falls (touched the anchor after "
                        "the release, then left it or touched the floor, or with release_table solid the table), "
                        "misses (never touched it)",
            executed="attempted: trials with a grasp; hold: friction (the fingers alone) or constraint (a fixed "
                     "hand-object joint while carried); carry_grip: N each finger squeezes with while carried; "
                     "carry_mass: kg the object weighs from the carry's start (null: its own); "
                     "guarded: the final approach stops on contact where the goal is inside the reconstructions "
                     "(plan.guarded: how far short, m); "
                     "seconds_mean, steps_mean: per attempted trial; "
                     "place_turns: trials carried to a turn of the prediction about the peg (or the slab's normal), "
                     "axes refused, tries "
                     "per trial")
    return out


def run_eval(settings: dict, progress=None) -> dict:
    """Run ``settings["trials"]`` trials (in worker processes when ``workers`` > 1) and summarize them."""
    t0 = time.perf_counter()
    n, workers = settings["trials"], settings["workers"]
    if workers == 1 or n == 1:
        _init(settings)
        try:
            records = []
            for i in range(n):
                records.append(run_trial(i))
                if progress:
                    progress(i + 1, n)
        finally:
            _state.pop("scene").close()
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, n), _init, (settings,)) as pool:
            records = []
            for rec in pool.imap(run_trial, range(n)):
                records.append(rec)
                if progress:
                    progress(len(records), n)
    out = summarize(records, settings)
    elapsed = time.perf_counter() - t0
    out.update(models=settings.get("model_info", {}),
               settings={k: (str(v) if isinstance(v, Path) else v) for k, v in settings.items() if k != "model_info"},
               timing={"seconds": elapsed, "seconds_per_trial": elapsed / max(n, 1),
                       "trial_seconds_mean": float(np.mean([r["seconds"] for r in records])) if records else 0.0},
               per_trial=records)
    return out
