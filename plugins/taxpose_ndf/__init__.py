"""The NDF task plugin: grasp and place a mug, a bowl or a bottle in PyBullet (TAX-Pose App. F.1).

Tasks ``ndf.<object>_grasp`` (action: the Panda's gripper, anchor: the object) and ``ndf.<object>_place``
(action: the object, anchor: the rack for a mug, the slab for a bowl or bottle). Hooks: ``generate``
(``taxpose data generate ndf``), ``eval`` (``taxpose eval ndf``) and ``objects`` (``taxpose data objects ndf``:
the object families and each split's distance from training). The benchmark's facts are in
``../shared/notes/ndf-protocol.md``; modules: shapes/objects (procedural meshes, ShapeNet layout), scene and
robot (PyBullet), checks (grasp and place tests), demos/generate (datasets), execute (the executed place:
planned carry and release), evaluate (the benchmark).

Importing this package is cheap: PyBullet, trimesh and torch load only when a hook runs.
"""

from __future__ import annotations

from taxpose_cli.plugins import Task, TaskPlugin
from taxpose_ndf.categories import categories
from taxpose_ndf.commands import evaluate, generate, objects_info

__version__ = "0.1.0"
OBJECTS = ("mug", "bowl", "bottle")
ANCHORS = {"mug": "rack", "bowl": "slab", "bottle": "slab"}


SYMMETRIC = ("bowl", "bottle")  # bodies of revolution: a yaw about their axis is invisible in their cloud
# grasp models that see their anchor leaning any way up to 150°: ndf-original-v1's arbitrary starts lean
# 30°-150° (mean 90°, on their sides, some upside down), and the upright demos alone never show a rim tipped.
# A bowl or bottle is never spun ("tilt"); a mug is spun to any heading first, as its yawed anchor always was
# ("yaw_tilt"). (Up to 75° was the earlier benchmark's, taxpose-v0-easy: its starts leaned up to ~78°.)
TILTED_GRASP = {"bowl": "tilt", "bottle": "tilt", "mug": "yaw_tilt"}
GRASP_MAX_TILT_DEG = 150.0
# The training recipe (issue 20, README "Time to a trained model"): one-cycle Adam, a rise to 5e-4 over the
# first 30 % of the steps, cosine down to 1e-5, gradients clipped at norm 1, 512 points per object, 1500 steps.
# On mug place it reached in 38 min the val Place of the 72-minute constant-1e-4 recipe (0.82 against 0.56 for
# constant 1e-4 at the same wall-clock time).
RECIPE = {"sample.num_points": 512, "train.lr": 5e-4, "train.lr_schedule": "onecycle", "train.min_lr": 1e-5,
          "train.grad_clip": 1.0, "train.batch_size": 8, "train.steps": 1500, "train.val_every": 100,
          "train.checkpoint_every": 100, "train.val_samples": 16}
# The Panda hand looks the same turned 180° about its approach axis (robot.py: the hand frame's z), so the
# validation errors of a grasp model count both as one grasp: that axis in the demo frame (world) is vertical
# for the rim grasps from above (mug, bowl) and world y for the bottle's side grasp (demos.BOTTLE_APPROACH).
GRASP_FLIP = {"mug": "flip_z", "bowl": "flip_z", "bottle": "flip_y"}


def _defaults(phase: str, obj: str = "mug") -> dict:
    """The authors' NDF sampling (../shared/notes/reference-model.md): action rotated up to 180° about any
    axis, anchor yaw only, translations up to 0.5 m, occlusion of the object's cloud (the action for place,
    the anchor for grasp); importance weights softmax(sigmoid/0.1) for grasp, L1-normalised sigmoid for
    place. The optimisation is :data:`RECIPE` (the authors': 1024 points, constant Adam 1e-4, batch 8, 15 K
    steps).

    Grasping a symmetric object (bowl, bottle), the anchor is not yawed: the demos take the rim or the body
    from the robot's side (world −x / −y), a side the object's own cloud cannot show, so a yawed anchor
    would carry the grasp to a side the network cannot see and its targets would average over the rim.
    Unyawed, the world frame names the side, as it does in the demos and at test time. Placing one, the
    object's spin about its own axis is as invisible and as irrelevant: its demos stand it at any yaw, so
    each sample's ground truth is the least rotation that stands it there (``sample.action_symmetry``).
    The grasp models also see their anchor tilted up to 150° (``sample.anchor_rotation`` "tilt", the mug's
    after a yaw: "yaw_tilt"), the hand's target tilting with it, so that they have seen the object at the
    leans of the arbitrary starts. A grasp's validation errors count the hand turned 180° about its approach
    axis as the same grasp (``train.val_symmetry``, :data:`GRASP_FLIP`)."""
    d = {**RECIPE, "sample.action_rotation": "so3", "sample.action_max_angle_deg": 180.0,
         "sample.anchor_rotation": "yaw", "sample.action_max_translation": 0.5,
         "sample.anchor_max_translation": 0.5}
    if phase == "grasp":
        d.update({"model.weights": "softmax", "model.weight_temperature": 0.1, "sample.occlude_anchor": True,
                  "train.val_symmetry": GRASP_FLIP[obj]})
        d.update({"sample.anchor_rotation": TILTED_GRASP[obj], "sample.anchor_max_angle_deg": GRASP_MAX_TILT_DEG})
    else:
        d.update({"model.weights": "l1_sigmoid", "sample.occlude_action": True})
        if obj in SYMMETRIC:
            d["sample.action_symmetry"] = "z"
    return d


def _tasks() -> list[Task]:
    tasks = []
    for obj in OBJECTS:
        tasks.append(Task(f"ndf.{obj}_grasp", f"grasp a {obj} (the open gripper around its "
                          f"{'side' if obj == 'bottle' else 'rim'})", "gripper", obj, _defaults("grasp", obj)))
        where = "hang a mug on the rack's peg" if obj == "mug" else f"stand a {obj} on the slab"
        tasks.append(Task(f"ndf.{obj}_place", where, obj, ANCHORS[obj], _defaults("place", obj)))
    return tasks


plugin = TaskPlugin(
    name="ndf",
    version=__version__,
    description="NDF benchmark (PyBullet): mug hanging, bowl and bottle placing, with grasps; procedural objects",
    tasks=_tasks(),
    categories=categories(),
    hooks={"generate": generate, "eval": evaluate, "objects": objects_info},
)
