"""The plugin's hooks as Typer commands: ``taxpose data generate ndf`` and ``taxpose eval ndf``.

Only typer is imported here; PyBullet, trimesh and torch load when a command runs.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from taxpose_cli.options import (Device, Precision, device_option, hidden_alias, image_size_option, parse_image_size,
                                 precision_option)


# The choices, as Enums so that --help lists them and a wrong one is refused before anything loads
# (tests/test_cli_choices.py checks them against objects.CATEGORIES, scene.PROTOCOLS, demos.GRIPPER_VIEWS, ...).
class NDFObject(str, Enum):
    mug = "mug"
    bowl = "bowl"
    bottle = "bottle"


class Phase(str, Enum):
    grasp = "grasp"
    place = "place"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class EvalSplit(str, Enum):  # evaluation never draws from the training instances
    test = "test"
    val = "val"


class GripperView(str, Enum):
    parked = "parked"
    grasp = "grasp"


class Pose(str, Enum):
    upright = "upright"
    arbitrary = "arbitrary"


class Hold(str, Enum):
    constraint = "constraint"
    friction = "friction"


class ReleaseTable(str, Enum):
    off = "off"
    solid = "solid"


class ArmPlanning(str, Enum):
    planned = "planned"
    follow = "follow"


class Fingers(str, Enum):
    ndf = "ndf"
    franka = "franka"


class Protocol(str, Enum):
    ndf_original_v1 = "ndf-original-v1"
    taxpose_v0_easy = "taxpose-v0-easy"


def _image_size(image_size: str, width: int | None, height: int | None) -> tuple[int, int]:
    """--image-size WxH, or the old spellings --width and --height (hidden): one or the other."""
    w, h = parse_image_size(image_size)
    if width is None and height is None:
        return w, h
    if image_size != "640x480":
        from taxpose_cli.errors import TaxposeError

        raise TaxposeError("--width" if width is not None else "--height",
                           "is the old spelling of --image-size: give one of them")
    return width or w, height or h


def generate(
    object: NDFObject = typer.Option(..., "--object", help="The object."),
    phase: Phase = typer.Option(..., "--phase", help="grasp (gripper around the object) or place (on the rack/slab)."),
    n: int = typer.Option(10, "-n", "--num-demos", help="Demos in the whole dataset (all shards)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="HDF5 file [data/ndf/<object>_<phase>.h5, "
                                       "data/ndf/<object>_<phase>_<split>.h5 for val and test]."),
    split: Split = typer.Option(Split.train, "--split", help="Object instances (disjoint regions of the object "
                                "families: `taxpose data objects ndf`)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed; each demo stores its own seed."),
    workers: int = typer.Option(1, "--workers", help="Worker processes (results do not depend on it)."),
    shard: str = typer.Option("0/1", "--shard", help="I/N: make only demos i with i % N == I."),
    objects: Optional[Path] = typer.Option(None, "--objects", help="Folder of <id>/models/model_normalized.obj "
                                           "(e.g. ShapeNet) instead of the procedural objects."),
    image_size: str = image_size_option("640x480"),
    width: Optional[int] = hidden_alias("--image-size", "--width"),
    height: Optional[int] = hidden_alias("--image-size", "--height"),
    restart: bool = typer.Option(False, "--restart", help="Start over instead of resuming <out>.partial."),
    gripper_view: GripperView = typer.Option(GripperView.parked, "--gripper-view",
                                             help="Grasp demos: see the gripper parked (as the evaluation does) "
                                                  "and move its cloud to the grasp, or see it at the grasp pose."),
):
    """Make demonstrations of an NDF task in PyBullet, each checked by the evaluation's physics test.

    Clouds (4 depth cameras, 1024 points each) are in world frame in the task pose (cross-pose = identity).
    A killed run resumes where it stopped. Examples:
      taxpose data generate ndf --object mug --phase place -n 10 -o data/ndf/mug_place.h5
      taxpose data generate ndf --object mug --phase grasp -n 10 --workers 2
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from taxpose_ndf.generate import generate_dataset

    object, phase, split, gripper_view = object.value, phase.value, split.value, gripper_view.value
    width, height = _image_size(image_size, width, height)
    out = out or Path(f"data/ndf/{object}_{phase}{'' if split == 'train' else '_' + split}.h5")
    console = Console(stderr=True)
    with Progress(TextColumn(f"ndf.{object}_{phase}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[attempts]}"), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("demos", total=None, attempts="")

        def progress(done: int, total: int, attempts: int) -> None:
            bar.update(task, completed=done, total=total, attempts=f"{attempts} tries" if attempts else "")

        summary = generate_dataset(object, phase, n, out, split=split, seed=seed, workers=workers, shard=shard,
                                   objects=objects, width=width, height=height, resume=not restart,
                                   gripper_view=gripper_view,
                                   progress=progress)
    console.print(f"wrote {summary['path']}: {summary['demos']} demos ({summary['made']} made, "
                  f"{summary['attempts']} tries, {summary['seconds_per_demo']:.1f} s per demo)")


def evaluate(
    object: NDFObject = typer.Option(..., "--object", help="The object."),
    pose: Pose = typer.Option(Pose.upright, "--pose", help="upright (on the table) or arbitrary (held mid-air)."),
    trials: int = typer.Option(100, "--trials", help="Trials (each a random instance of --split)."),
    split: EvalSplit = typer.Option(EvalSplit.test, "--split", help="The instances the trials draw from: test (the "
                                    "benchmark) or val (for choosing recipes, step counts and checkpoints; never "
                                    "test)."),
    seed: int = typer.Option(0, "--seed", help="Seed; trial i is the same for the same seed."),
    model_seed: Optional[int] = typer.Option(None, "--model-seed", help="Seed of the models' farthest-point "
                                             "sampling, for the same trials with other subsets [--seed]."),
    grasp_model: Optional[Path] = typer.Option(None, "--grasp-model", help="[data/models/ndf_<object>_grasp.pt]"),
    place_model: Optional[Path] = typer.Option(None, "--place-model", help="[data/models/ndf_<object>_place.pt]"),
    out: str = typer.Option("results.json", "-o", "--out", help="Results JSON, or - for stdout."),
    workers: int = typer.Option(1, "--workers", help="Worker processes (results do not depend on it)."),
    render: Optional[Path] = typer.Option(None, "--render", help="Folder for a PNG of each trial's predictions."),
    objects: Optional[Path] = typer.Option(None, "--objects", help="Folder of <id>/models/model_normalized.obj."),
    image_size: str = image_size_option("640x480"),
    width: Optional[int] = hidden_alias("--image-size", "--width"),
    height: Optional[int] = hidden_alias("--image-size", "--height"),
    device: Device = device_option(),
    precision: Precision = precision_option(),
    executed: bool = typer.Option(True, "--executed/--no-executed",
                                  help="Also carry each grasped object along a planned path to the predicted pose "
                                       "and release it (Overall_mp); costs ~3 s a trial."),
    ensemble: int = typer.Option(1, "--ensemble", help="Each prediction combines K farthest-point subsets "
                                 "(as `taxpose predict --ensemble`)."),
    hold: Hold = typer.Option(Hold.friction, "--hold", help="How the hand holds the object while carrying it: "
                              "friction (the fingers alone) or constraint (a fixed joint, as NDF)."),
    carry_grip: float = typer.Option(50.0, "--carry-grip", help="N each finger squeezes with while the object is "
                                     "carried (the grasp's 50, the original's, unless set)."),
    carry_mass: Optional[float] = typer.Option(None, "--carry-mass", help="kg the object weighs from the carry's "
                                               "start (a diagnostic of the fingers' hold; its own 10 g, the "
                                               "original's, unless set)."),
    guarded_place: bool = typer.Option(True, "--guarded-place/--no-guarded-place", help="Where the predicted "
                                       "place is inside the anchor or table as reconstructed, come down the "
                                       "place's approach and stop on contact instead of failing it "
                                       "(goal_in_collision; --no-guarded-place: fail it)."),
    release_table: ReleaseTable = typer.Option(ReleaseTable.off, "--release-table", help="After the executed "
                                               "place's release: off (as the original: the object's collisions with "
                                               "the table and the robot off through the wait; success if it touches "
                                               "the rack/slab and not the floor) or solid (the earlier, stricter "
                                               "check: touching the table fails)."),
    arm: ArmPlanning = typer.Option(ArmPlanning.planned, "--arm", help="The executed place's arm motion: planned "
                                    "(OMPL in the Panda's joint space, every link and the object collision-checked) "
                                    "or follow (the hand follows the object's SE(3) path by IK, the arm unchecked)."),
    fingers: Fingers = typer.Option(Fingers.ndf, "--fingers", help="The Panda fingers' collision model, for the "
                                    "grasp and the carry: ndf (pybullet_data's finger.obj, the original "
                                    "benchmark's: the pad rounds off at the tip) or franka (the manufacturer's "
                                    "franka_description boxes: a flat rubber tip, square to its end)."),
    protocol: Protocol = typer.Option(Protocol.ndf_original_v1, "--protocol",
                                      help="ndf-original-v1 (the original NDF benchmark's starts, grasp check and "
                                           "slab) or taxpose-v0-easy (this project's earlier, easier benchmark)."),
    depth_noise: float = typer.Option(0.0, "--depth-noise", help="Depth noise of the cameras: the standard "
                                      "deviation (m) at 1 m, growing with depth squared (0.002: 2 mm at 1 m)."),
    depth_dropout: float = typer.Option(0.0, "--depth-dropout", help="Fraction of camera pixels dropped at random."),
    flying_pixels: float = typer.Option(0.0, "--flying-pixels", help="Fraction of depth-edge pixels that fly: their "
                                        "depth blended toward the neighbour's across the edge."),
    grasp_twins: bool = typer.Option(True, "--grasp-twins/--no-grasp-twins", help="Grasp the predicted hand "
                                     "pose or a twin (turned 180° about the approach axis; a bottle's also spun "
                                     "about its axis), whichever the arm reaches better at pre-grasp, grasp, "
                                     "lift, pre-place and place (--no-grasp-twins: the prediction as it is)."),
    grasp_spins: Optional[int] = typer.Option(None, "--grasp-spins", min=0, help="With --grasp-twins, a bottle's "
                                              "grasp is spun about the bottle's axis (fitted to its cloud) in this "
                                              "many equal steps (default 8: every 45°; 0 or 1: the flip only)."),
    place_turns: bool = typer.Option(True, "--place-turns/--no-place-turns", help="Where the arm cannot carry a "
                                     "mug to its predicted hanging pose, try the pose turned about the peg's axis "
                                     "(fitted to the rack's cloud), 15° to 180° both ways, smaller first: the "
                                     "handle stays on the peg. Executed place only; the teleported place is the "
                                     "prediction's, and a trial whose prediction the arm can carry to is not "
                                     "changed."),
    slab_turns: bool = typer.Option(True, "--slab-turns/--no-slab-turns", help="The same for a bowl or bottle on "
                                    "the slab: where the arm cannot carry it to its predicted place, try the place "
                                    "turned about the slab's normal (fitted to the slab's cloud) through where it "
                                    "stands, 15° to 180° both ways: it rests on the slab the same."),
    save_scenes: Optional[Path] = typer.Option(None, "--save-scenes", help="Folder for each trial's scene cloud "
                                               "(trial_NNN_scene.ply: what the cameras saw, less the robot)."),
    unsegmented: bool = typer.Option(False, "--unsegmented", help="Give the models the cameras' whole scene (less "
                                     "the robot) split by `taxpose segment`'s pipeline with the task's rule, not "
                                     "the simulator's masks; records the split's precision and recall."),
    replay: Optional[Path] = typer.Option(None, "--replay", help="Take each trial's grasp and place from this "
                                          "earlier results.json (same object, pose, split, seed) instead of the "
                                          "models: the simulation and the executed place run again on fixed "
                                          "predictions, e.g. to compare pipelines."),
):
    """Evaluate a grasp model and a place model on the NDF benchmark (grasp, place, overall, overall_mp).

    Grasp (ndf-original-v1): the predicted hand pose, pre-grasp 0.10 m back, approach, close, release the
    mid-air hold, turn the table off; success if a finger pad is still within 2 mm of the object (a lift test
    is a second figure). Place: the object teleported to the
    predicted pose; success if it touches the rack/slab after 2 s. Executed place (with --executed, the
    default): the grasped object carried along a planned path (OMPL + FCL on meshes from the clouds) to the
    predicted pose (a mug's turned about the peg where the arm cannot carry it there) and released; success if
    after 4 s it touches the rack/slab and not the floor (the table's collisions off, as the original).
    Examples:
      taxpose eval ndf --object mug --pose upright --trials 100 -o results.json
      taxpose eval ndf --object bowl --pose arbitrary --grasp-model g.pt --place-model p.pt --workers 2
    """
    import json

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from taxpose_cli.checkpoint import shipped_model
    from taxpose_cli.errors import TaxposeError, atomic_write, check_writable
    from taxpose_ndf.evaluate import check_replay, load_predictor, load_replay, run_eval
    from taxpose_ndf.objects import ObjectLibrary

    object, pose, split, hold, protocol = object.value, pose.value, split.value, hold.value, protocol.value
    device, precision = device.value, precision.value
    width, height = _image_size(image_size, width, height)
    if trials < 1 or workers < 1:
        raise TaxposeError("--trials" if trials < 1 else "--workers", "expected at least 1")
    from taxpose_ndf.execute import ExecuteSettings

    for option, given in (("--carry-grip", {"carry_grip": carry_grip}), ("--carry-mass", {"carry_mass": carry_mass})):
        try:  # ExecuteSettings's check, now, not in the workers
            ExecuteSettings(**given)
        except ValueError as err:
            raise TaxposeError(option, str(err)) from None
    if out != "-":
        check_writable(out)  # now, not after the trials
    ObjectLibrary(object, objects).ids(split)  # a bad --object / --objects / --split fails before any model loads
    models_given = grasp_model is not None or place_model is not None
    if replay is not None:
        replayed = load_replay(replay)
        grasp_model, place_model = replayed["settings"]["grasp_model"], replayed["settings"]["place_model"]
        info = replayed.get("models", {})
    else:
        grasp_model = grasp_model or shipped_model(f"ndf.{object}_grasp")
        place_model = place_model or shipped_model(f"ndf.{object}_place")
        info = {k: load_predictor(path, f"ndf.{object}_{k}", device, precision, seed, ensemble).model_info
                for k, path in (("grasp", grasp_model), ("place", place_model))}
    settings = {"object": object, "pose": pose, "split": split, "trials": trials, "seed": seed,
                "grasp_model": str(grasp_model),
                "place_model": str(place_model), "workers": workers, "render": str(render) if render else None,
                "objects": str(objects) if objects else None, "width": width, "height": height,
                "device": device, "precision": precision, "executed": executed, "hold": hold, "arm": arm.value,
                "fingers": fingers.value, "carry_grip": carry_grip,
                "release_table": release_table.value,
                "protocol": protocol,
                "model_info": info}
    if ensemble != 1:  # absent = 1: results.json of single predictions keep their settings as they were
        settings["ensemble"] = ensemble
    try:
        from taxpose_cli.sensor import DepthNoise

        noise = DepthNoise(sigma=depth_noise, dropout=depth_dropout, flying=flying_pixels)
    except ValueError as err:
        raise TaxposeError("--depth-noise", str(err)) from None
    if noise.active:  # absent when off, as ensemble
        settings["depth_noise"] = {"sigma": noise.sigma, "dropout": noise.dropout, "flying": noise.flying,
                                   "edge": noise.edge}
    if model_seed is not None:  # absent: the trials' seed, as before the option
        settings["model_seed"] = model_seed
    if replay is not None:  # absent otherwise
        if models_given or ensemble != 1 or unsegmented or noise.active:
            raise TaxposeError("--replay", "replays the recorded predictions: no models, ensemble, noise or "
                                           "--unsegmented with it")
        settings["replay"] = str(replay)
        check_replay(replayed, replay, settings)  # a mismatch fails now, before any trial
    if grasp_twins:
        settings["grasp_twins"] = True
        if grasp_spins is not None:
            settings["grasp_spins"] = grasp_spins
    settings["place_turns"] = place_turns  # absent in results made before the option: no turns
    if slab_turns and executed:  # absent when off: turns about the peg only, as before the option
        settings["slab_turns"] = True
    if guarded_place and executed:  # absent when off (and in results made before the option), as ensemble
        settings["guarded"] = True
    if carry_mass is not None:  # absent: the object's own mass
        settings["carry_mass"] = carry_mass
    if unsegmented:
        settings["unsegmented"] = True
    if save_scenes:
        save_scenes.mkdir(parents=True, exist_ok=True)
        settings["save_scenes"] = str(save_scenes)
    if render:
        render.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=True)
    with Progress(TextColumn(f"ndf.{object} {pose}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console) as bar:
        task = bar.add_task("trials", total=trials)
        results = run_eval(settings, lambda done, total: bar.update(task, completed=done))
    _table(console, results)  # the summary on stderr: stdout carries only the results (-o -)
    text = json.dumps(results, indent=1) + "\n"
    if out == "-":
        typer.echo(text, nl=False)
        return
    with atomic_write(out) as tmp:
        tmp.write_text(text)
    console.print(f"wrote {out}")


def _table(console, r: dict) -> None:
    from rich.table import Table

    t = Table(title=f"{r['task']} ({r['pose']}, {r['trials']} trials, seed {r['seed']}, {r['protocol']})")
    for col in ("metric", "value"):
        t.add_column(col)
    mp = r.get("overall_mp") is not None
    for key in ("grasp", "lift", "place", "place_strict", "overall", "overall_lift", "overall_strict"):
        value = f"{r[key]:.2f}"
        if key == "overall":  # the executed place beside the teleported one
            value += f"   overall_mp: {r['overall_mp']:.2f}" if mp else "   overall_mp: - (--no-executed)"
        t.add_row(key, value)
    if mp:
        t.add_row("place_mp (of grasped)", f"{r['place_mp']:.2f}   strict overall_mp: {r['overall_mp_strict']:.2f}")
        t.add_row("outcomes_mp", ", ".join(f"{k} {v}" for k, v in r["outcomes_mp"].items() if v))
    t.add_row("place@t (m)", "  ".join(f"{k}: {v:.2f}" for k, v in r["place_at"].items()))
    t.add_row("overall@t (m)", "  ".join(f"{k}: {v:.2f}" for k, v in r["overall_at"].items()))
    t.add_row("outcomes", ", ".join(f"{k} {v}" for k, v in r["outcomes"].items()))
    t.add_row("re-drawn trials", str(r["redrawn"]))
    if r.get("segmentation"):
        g = r["segmentation"]
        cells = [f"{role} P {g[role]['precision']:.3f} R {g[role]['recall']:.3f}" for role in ("object", "anchor")
                 if g[role]["precision"] is not None]
        t.add_row("segmentation", ", ".join(cells + [f"refused {g['refused']}"]))
    extra = f" (executed place {r['executed']['seconds_mean']:.1f} s of it)" if mp else ""
    t.add_row("time per trial", f"{r['timing']['seconds_per_trial']:.1f} s{extra}")
    console.print(t)
    s = r["start_tilt_deg"]
    tilt = Table(title=f"by start tilt (deg; mean {s['mean']:.0f}, range {s['min']:.0f}-{s['max']:.0f})")
    for col in ("start tilt", "trials", "grasp", "place", "overall"):
        tilt.add_column(col)
    for name, b in r["by_start_tilt"].items():
        cells = ["-" if b[k] is None else f"{b[k]:.2f}" for k in ("grasp", "place", "overall")]
        tilt.add_row(name, str(b["trials"]), *cells)
    console.print(tilt)


def objects_info(
    object: Optional[list[NDFObject]] = typer.Option(None, "--object", help="The object (repeatable) [all]."),
    as_json: Optional[Path] = typer.Option(None, "--json", help="Also write the reports (a list) as JSON here."),
    chamfer: bool = typer.Option(True, "--chamfer/--no-chamfer", help="The shape (Chamfer) distance: ~1 min for "
                                                                     "the bottles."),
    instances: bool = typer.Option(True, "--instances/--summary", help="List the val and test instances."),
):
    """The procedural object families (ndf-families-v2) and how far each split is from training.

    Per split, each instance's distance to its nearest training instance (a training instance: to the nearest
    other one): in the two split axes the regions are cut from, in the normalised parameter space, and the
    Chamfer distance between the normalised surfaces. Test is farther than val, val than train. Example:
      taxpose data objects ndf --object mug --json results/ndf_objects.json
    """
    import json

    from taxpose_ndf.objects import CATEGORIES, neighbour_report, print_report

    reports = []
    for c in [o.value for o in object] if object else CATEGORIES:
        reports.append(neighbour_report(c, chamfer=chamfer))
        print_report(reports[-1], instances=instances)
    if as_json:
        from taxpose_cli.errors import atomic_write

        with atomic_write(as_json) as tmp:
            tmp.write_text(json.dumps(reports, indent=1) + "\n")
