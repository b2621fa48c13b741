"""The executed place (Overall_mp): carry the grasped object along a planned path to the predicted pose,
release it, wait 960 steps (4 s); success if it touches the rack/slab and not the floor (the table's collisions
with the object off through the wait, as ndf_robot's evaluate_ndf.py has them).

Frames: world, z up, metres. Object poses are 4x4 world transforms of its upright frame; hand poses those of
``panda_hand`` (column vectors, p' = R p + t; on a row array P @ R.T + t). The planner's poses are *motions*
in world frame of the object as it is held now: ``moved_T_held`` takes the held object (and its cloud) to a
pose along the path, so the object is at ``moved_T_held · T_held`` and the hand, rigidly with it, at
``moved_T_held · H_held`` (hand pose = object pose · object_T_hand, object_T_hand fixed as measured after
the grasp).

Plan (:func:`plan_place`): meshes are reconstructed (``taxpose_cli.planning.meshing.reconstruct``) from the
*dense* observed clouds (all the cameras' segmented pixels, not the model's 1024 points) of the object,
moved to where it is held, and of the anchor; the table top is the support plane. The goal touches the
anchor by design (a mug's handle resting on the peg, a bowl 1 mm above the slab) and the reconstructions are
about a slab's half-thickness (~4 mm) fatter than the surfaces, so, as in NDF's own executed place, the
carry (the arm's joint-space plan, or with ``arm="follow"`` the object's own SE(3) plan: OMPL RRTConnect +
FCL, seeded, bounded by collision checks) goes to a *pre-place* pose
backed off from the goal along a fixed retreat (rack: up the peg's axis, past its tip; slab: straight up),
and a straight final approach joins it to the goal. The goal and the approach's poses may penetrate the
reconstructed anchor or the table by at most ``tolerance`` (1 cm). Statuses are the planner's:
start_in_collision (the held object), goal_in_collision (the goal penetrates more than the tolerance, or no
pre-place pose is free; with ``guarded`` the final approach instead stops on contact, :func:`guarded_stop`),
no_path (no path within the check budget, or the final approach penetrates more than the tolerance).

Arm (:func:`plan_arm`, ``arm="planned"``, the default): the arm's motion is planned in its joint space
(``taxpose_cli.planning.joint_planner``): the goal's IK configurations are followed back along the final
approach to the pre-place pose, and one whose approach keeps every link off the reconstructed anchor, the
table and the arm's own shoulder is the carry's goal; OMPL plans the carry from the configuration after
the lift to it, every link and the object (moved with the hand: against the anchor, the table and the
arm's own links and base) checked every 0.02 rad. Outcome kinds:
unreachable (no IK at the goal or along the approach), arm_collision (every approach touches with a
link), arm_no_path (no carry within the check budget, or the arm starts in collision). With
``arm="follow"`` (the earlier pipeline, :func:`arm_motion`) the hand follows the object's SE(3) path by IK,
or a straight joint-space line where no IK solution is continuous along it, and the arm itself is not
collision-checked: the simulation then finds the arm's collisions with the table and the rack.

Execute (:func:`run_executed_place`): joint position control, step-based speeds, the fingers closing with
velocity control and force 50 throughout (``carry_grip`` sets the force while carried); with
``hold="friction"`` (the default) the fingers alone hold the object while it is carried;
``hold="constraint"`` (as NDF does) adds a fixed hand-object constraint, kept for comparison. Then release (drop any constraint, open the fingers), move the hand 0.10 m back
along its approach axis with the robot-object collisions off (as NDF does), turn the object-table collisions
off too (as NDF does: ``release_table="off"``, the default) and simulate 960 steps; success if the object
touches the anchor and not the floor. With ``release_table="solid"`` (the earlier check) the robot and the
table stay solid and touching the table fails. Outcome kinds: success, the three planner statuses, the arm's
three, dropped (not in the fingers at the end of the carry), falls (touched the anchor after the release, then
left it or touched the floor, or with "solid" the table), misses (never touched it).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from taxpose_cli.geometry import apply_transform, rotation_angle

from taxpose_ndf.scene import PEG_DIR, TABLE_TOP

PLAN_KINDS = ("start_in_collision", "goal_in_collision", "no_path")
ARM_KINDS = ("unreachable", "arm_collision", "arm_no_path")  # the arm's (arm="planned"; "follow": unreachable)
PHYSICS_KINDS = ("dropped", "falls", "misses")
EXECUTED_KINDS = (*PLAN_KINDS, *ARM_KINDS, *PHYSICS_KINDS)
RETREAT = {"rack": PEG_DIR, "slab": np.array([0.0, 0.0, 1.0])}  # world directions from the goal to pre-place
PREPLACE = {"rack": (0.12, 0.16, 0.20), "slab": (0.08, 0.12, 0.16)}  # metres tried in order (first free)
EXTRA_SEEDS = 12  # random (fixed) IK seeds for the goal's configurations, beyond the robot's own (Robot.configurations)
JOINT_STEP = 0.02  # rad: the spacing of the collision checks along a joint-space carry
GUARD_STEP = 0.005  # m: the guarded approach's steps down the retreat axis (ExecuteSettings.guarded)


@dataclass
class ExecuteSettings:
    voxel: float = 0.004  # reconstruction grid (m): 4 mm keeps a mug's handle hole (>= 21 mm) open
    max_checks: int = 20_000  # collision checks for OMPL's search (the bound; no wall clock)
    simplify_checks: int = 2_000  # collision checks for the path shortcutting
    planner: str = "RRTConnect"
    tolerance: float = 0.01  # how deep (m) the goal and the final approach may be in the reconstructions (as
    # the teleport's "penetrates"): a contact goal is ~4-5 mm in them (their slabs are ~4 mm thick a side)
    reach: float = 0.01  # the largest IK error (m + 0.1 rad) along the path before it counts as unreachable
    jump: float = 0.5  # the most any joint may move (rad) between consecutive path poses
    hold: str = "friction"  # friction (the gear-coupled fingers alone, force 50) or constraint (a fixed
    # hand-object joint while carried, as NDF: it cannot slip or be knocked out, kept for comparison)
    carry_grip: float = 50.0  # N each finger's motor squeezes with while carrying (closing at 0.1 m/s): the
    # grasp's force (robot.CLOSE_FORCE, the original's) unless set; the original welds its carry, so has none
    carry_mass: float | None = None  # kg of the object from the carry's start to the end of the trial (None: its
    # own, the original's 10 g); a diagnostic of the solver's creep (slip_diagnosis items 5, 9), not the benchmark's
    guarded: bool = False  # where the goal penetrates the reconstructions by more than the tolerance, stop the
    # final approach on contact instead (a guarded move down the retreat axis: the last pose before the first that
    # penetrates); off, such a goal fails as goal_in_collision. `taxpose eval ndf` turns it on unless told not to
    # (--no-guarded-place); off here, as in results made before the option, which have no "guarded" key
    carry_speed: float = 0.2  # m/s of the hand along the planned path
    approach_speed: float = 0.1  # m/s along the final approach
    turn_speed: float = 1.0  # rad/s at most
    settle_steps: int = 60  # after the carry and after the approach, for the arm to catch up
    release_steps: int = 48  # opening the fingers (0.2 s)
    retreat: float = 0.10  # hand back along its approach axis after the release (m) ...
    retreat_steps: int = 120  # ... in this many steps
    wait_steps: int = 960  # 4 s, the protocol's wait
    arm: str = "planned"  # planned (joint space, every link checked: plan_arm) or follow (the hand follows the
    # object's SE(3) path by IK, the arm unchecked: arm_motion, the earlier pipeline)
    joint_speed: float = 0.5  # rad/s of the fastest joint along a planned carry
    release_table: str = "off"  # after the release: "off" (as ndf_robot's evaluate_ndf.py: the object's collisions
    # with the robot and the table off through the wait, success if it touches the anchor and not the floor) or
    # "solid" (this project's earlier check until 2026-12-16: both solid, and touching the table fails)

    def __post_init__(self):
        if self.hold not in ("friction", "constraint"):
            raise ValueError(f"hold must be friction or constraint, got {self.hold!r}")
        if self.release_table not in ("off", "solid"):
            raise ValueError(f"release_table must be off or solid, got {self.release_table!r}")
        if self.arm not in ("planned", "follow"):
            raise ValueError(f"arm must be planned or follow, got {self.arm!r}")
        if not (math.isfinite(self.carry_grip) and self.carry_grip > 0):
            raise ValueError(f"carry_grip must be a force > 0 N, got {self.carry_grip!r}")
        if self.carry_mass is not None and not (math.isfinite(self.carry_mass) and self.carry_mass > 0):
            raise ValueError(f"carry_mass must be a mass > 0 kg, got {self.carry_mass!r}")
        if not (self.voxel > 0 and self.tolerance >= 0 and self.max_checks >= 1):
            raise ValueError(f"bad settings: voxel {self.voxel}, tolerance {self.tolerance}, "
                             f"max_checks {self.max_checks}")


@dataclass
class PlacePlan:
    status: str  # success or one of PLAN_KINDS
    detail: str
    poses: list = field(default_factory=list)  # moved_T_held (4, 4), held -> pre-place -> goal
    approach_from: int = 0  # index of the pre-place pose: poses[approach_from:] are the final approach
    preplace: float | None = None  # the retreat used (m)
    checks: int = 0  # collision checks: the planner's and the approach's
    goal_depth: float = 0.0  # penetration (m) of the goal in the reconstructions
    approach_depth: float = 0.0  # deepest penetration (m) along the final approach
    path_length: float = 0.0  # centroid travel (m), carry + approach
    guarded: float = 0.0  # how far (m) the guarded approach stopped short of the predicted goal (0: it did not)
    checker: object = field(default=None, repr=False)  # the CollisionChecker (action = the held object)

    def summary(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("poses", "checker")}
        d["num_poses"] = len(self.poses)
        return d


def _translation(v) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = v
    return T


def place_checker(held_points: np.ndarray, anchor_points: np.ndarray, settings: ExecuteSettings | None = None):
    """The place's CollisionChecker: meshes reconstructed from the held object's dense cloud (K, 3), where it is
    held, and the anchor's (M, 3); the table top as the support plane."""
    from taxpose_cli.planning.collision import CollisionChecker, table_height
    from taxpose_cli.planning.meshing import reconstruct

    s = settings or ExecuteSettings()
    held_points = np.asarray(held_points, dtype=np.float64)
    anchor_points = np.asarray(anchor_points, dtype=np.float64)
    rec_held = reconstruct(held_points, s.voxel, where="object cloud")
    rec_anchor = reconstruct(anchor_points, s.voxel, where="anchor cloud")
    table_z = table_height([held_points, anchor_points], [rec_held, rec_anchor], TABLE_TOP)
    return CollisionChecker(rec_anchor, rec_held, table_z)


def plan_place(held_points: np.ndarray, anchor_points: np.ndarray, goal_T_held: np.ndarray, anchor: str,
               seed: int, settings: ExecuteSettings | None = None, search: bool = True,
               checker=None) -> PlacePlan:
    """Plan the held object (its dense cloud (K, 3) where it is held, world) to ``goal_T_held`` (4, 4: the
    motion that takes it to the goal), past the anchor's cloud (M, 3) and above the table.

    The planner (``taxpose_cli.planning.planner.plan_path``) goes to the first collision-free pre-place pose
    (the goal moved by PREPLACE[anchor] along RETREAT[anchor]); a straight final approach at the planner's
    step size joins it to the goal, each of its poses (goal included) checked with the tolerance. Without
    ``search`` the object's own path to the pre-place pose is left to the arm's joint-space planner: the
    poses are the start, the pre-place pose and the approach (the start checked as the planner would).
    A ``checker`` (:func:`place_checker` of the same clouds) saves reconstructing the meshes again.
    """
    from taxpose_cli.planning.planner import PlanSettings, plan_path

    s = settings or ExecuteSettings()
    held_points = np.asarray(held_points, dtype=np.float64)
    anchor_points = np.asarray(anchor_points, dtype=np.float64)
    checker = checker if checker is not None else place_checker(held_points, anchor_points, s)
    plan = PlanSettings(planner=s.planner, seed=seed, max_checks=s.max_checks, simplify_checks=s.simplify_checks)

    def depth(T: np.ndarray) -> float:
        return checker.penetration_depth(T) if checker.in_collision(T) else 0.0

    goal_depth, short = depth(goal_T_held), 0.0
    if goal_depth > s.tolerance and s.guarded:
        short = guarded_stop(lambda M: depth(M @ goal_T_held), anchor, s.tolerance, GUARD_STEP)
        if short is not None:
            goal_T_held = _translation(short * RETREAT[anchor]) @ goal_T_held
            goal_depth = depth(goal_T_held)
    if goal_depth > s.tolerance:  # also where the guard found no stop (short None: the goal unmoved)
        return PlacePlan("goal_in_collision", f"the goal penetrates by {goal_depth * 1000:.1f} mm"
                         + (", and so does the approach's first pose" if short is None else ""),
                         checks=checker.checks, goal_depth=goal_depth)
    for retreat in PREPLACE[anchor]:
        pre_T_held = _translation(retreat * RETREAT[anchor]) @ goal_T_held
        if not checker.in_collision(pre_T_held):
            break
    else:
        return PlacePlan("goal_in_collision", f"no free pre-place pose {PREPLACE[anchor]} m from the goal",
                         checks=checker.checks, goal_depth=goal_depth)
    if not search:
        if checker.in_collision(np.eye(4)):
            depth = checker.penetration_depth(np.eye(4))
            return PlacePlan("start_in_collision", f"start pose penetrates by {depth * 1000:.1f} mm",
                             checks=checker.checks, goal_depth=goal_depth, preplace=retreat)
        from types import SimpleNamespace

        moved = float(np.linalg.norm(pre_T_held[:3, :3] @ held_points.mean(axis=0) + pre_T_held[:3, 3]
                                     - held_points.mean(axis=0)))
        result = SimpleNamespace(status="success", poses=[np.eye(4), pre_T_held], path_length=moved,
                                 message="the arm plans the carry")
    else:
        result = plan_path(checker, held_points, anchor_points, pre_T_held, plan)
    if result.status != "success":
        return PlacePlan(result.status, f"to the pre-place pose: {result.message}", checks=checker.checks,
                         goal_depth=goal_depth, preplace=retreat)
    # the final approach: pre-place -> goal in a straight line, at most step_m apart
    n = max(1, math.ceil(retreat / plan.step_m))
    approach = [_translation((1 - k / n) * retreat * RETREAT[anchor]) @ goal_T_held for k in range(1, n + 1)]
    deepest = max([goal_depth] + [depth(T) for T in approach[:-1]])
    length = result.path_length + retreat
    if deepest > s.tolerance:
        return PlacePlan("no_path", f"the final approach penetrates by {deepest * 1000:.1f} mm",
                         checks=checker.checks, goal_depth=goal_depth, approach_depth=deepest, preplace=retreat)
    poses = list(result.poses) + approach
    return PlacePlan("success", f"{result.message}; approach {retreat:.2f} m", poses, len(result.poses) - 1,
                     retreat, checker.checks, goal_depth, deepest, length, short, checker)


def guarded_stop(depth, anchor: str, tolerance: float, step: float) -> float | None:
    """Where a guarded final approach stops: coming down the retreat axis (RETREAT[anchor]) from the farthest
    pre-place pose (PREPLACE[anchor]) toward the goal, at most ``step`` (m) at a time, the last pose before
    the first that penetrates the reconstructions by more than ``tolerance``, as its distance (m) back from
    the goal; ``depth(M)`` is the penetration of the goal moved by M (4, 4). None if the first pose already
    does."""
    top = max(PREPLACE[anchor])
    n = max(1, math.ceil(top / step))
    heights = [top * (1 - k / n) for k in range(n + 1)]  # top ... 0 (the goal)
    if depth(_translation(top * RETREAT[anchor])) > tolerance:
        return None
    for above, h in zip(heights, heights[1:]):
        if depth(_translation(h * RETREAT[anchor])) > tolerance:
            return above
    return 0.0


# -- grasp choice with the arm in mind ------------------------------------------------------------------------
HAND_FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # the hand turned 180° about its approach axis: the same grasp
TWIN_POSES = ("pre_grasp", "grasp", "lift", "pre_place", "place")
TIE_RAD = 0.05  # margins closer than this are a tie
SAFE_MARGIN = 0.2  # rad: a twin reaching every pose with this much joint-limit margin is taken as it is
SPINS = 8  # a body of revolution's grasp spun about its axis in SPINS equal steps (every 45°), each also flipped
REVOLUTION = {"bottle": "most"}  # bodies of revolution whose grasps are spun: the axis starts as the cloud's axis of
# most spread (a bottle: taller than wide), refined by circles fitted to slices. Bowls are bodies of revolution
# too, but their axis from the cameras' cloud was 0.8-11.7° off (8 arbitrary test trials; the bottle's: <= 0.3°
# and 2 mm; results/executed/grasp_axis_fit.txt), and a spun rim grasp 5 mm off the rim misses: a bowl's grasp gets the flip only
AXIS_SLICES = 12  # slices along the axis, each fitted with a circle
AXIS_RESIDUAL = 0.004  # m: a cloud whose points lie farther than this (RMS) from their slices' circles is not
# a body of revolution, and its grasp is not spun


def _across(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) across the unit ``axis``, with (u, v, axis) right-handed."""
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def axis_of_revolution(cloud: np.ndarray, spread: str, rounds: int = 3) -> dict:
    """The axis of a body of revolution seen as ``cloud`` (N, 3), world: a line (``point``, unit
    ``direction``) and the RMS distance (m) of the points from the circles that the slices across it fit
    (``residual``; small for a body of revolution, also seen from one side). Starts from the principal axis
    of ``spread`` ("least" or "most") spread through the centroid; each round cuts the cloud into AXIS_SLICES
    slices of equal count along the axis, fits a circle to each slice in the plane across the axis (Kasa's
    algebraic fit: x² + y² = 2 a x + 2 b y + c), and takes the least-squares line through the circles'
    centres as the new axis. The direction's sign is arbitrary."""
    P = np.asarray(cloud, dtype=float)
    centre = P.mean(0)
    V = np.linalg.eigh(np.cov((P - centre).T))[1]  # eigenvectors, by increasing spread
    axis = V[:, 0] if spread == "least" else V[:, 2]
    residual = np.inf
    for _ in range(rounds):
        u, v = _across(axis)
        h = (P - centre) @ axis
        xy = np.stack([(P - centre) @ u, (P - centre) @ v], 1)
        centres, weights, sq = [], [], []
        for part in np.array_split(np.argsort(h), AXIS_SLICES):
            if len(part) < 10:
                continue
            x, y = xy[part, 0], xy[part, 1]
            A = np.stack([2 * x, 2 * y, np.ones_like(x)], 1)
            (a, b, c), *_ = np.linalg.lstsq(A, x**2 + y**2, rcond=None)
            r = math.sqrt(max(c + a * a + b * b, 0.0))
            sq.append((np.hypot(x - a, y - b) - r) ** 2)
            centres.append(centre + a * u + b * v + h[part].mean() * axis)
            weights.append(len(part))
        C, wts = np.array(centres), np.array(weights, dtype=float)
        mid = (C * wts[:, None]).sum(0) / wts.sum()
        _, _, Vt = np.linalg.svd((C - mid) * np.sqrt(wts)[:, None], full_matrices=False)
        axis = Vt[0] if Vt[0] @ axis >= 0 else -Vt[0]
        centre = mid
        residual = float(np.sqrt(np.concatenate(sq).mean()))
    return {"point": centre, "direction": axis, "residual": residual}


def spin_about(axis: dict, angle: float) -> np.ndarray:
    """The world motion (4, 4) turning by ``angle`` (rad) about the line ``axis`` (:func:`axis_of_revolution`)."""
    k = np.asarray(axis["direction"], dtype=float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = axis["point"] - R @ axis["point"]
    return T


def grasp_twins(H_grasp: np.ndarray, axis: dict | None = None,
                spins: int = SPINS) -> list[tuple[float, bool, np.ndarray]]:
    """The hand poses equally right as the grasp ``H_grasp`` (4, 4, world): (spin in degrees, flipped, pose).
    The prediction first, then its flip (turned 180° about the approach axis; the Panda hand is symmetric under
    it); given a body of revolution's ``axis`` (:func:`axis_of_revolution`), the two spun about it by each
    multiple of 360°/``spins``, the smaller spins first. A spun grasp holds the object where the prediction
    would if the object were turned the other way about its axis, which does not change a body of revolution."""
    out = [(0.0, False, H_grasp), (0.0, True, H_grasp @ HAND_FLIP)]
    if axis is not None and spins > 1:
        steps = sorted(range(1, spins), key=lambda k: (min(k, spins - k), k > spins - k))
        for k in steps:
            S = spin_about(axis, 2 * math.pi * k / spins)
            deg = 360.0 * k / spins
            deg = deg if deg <= 180 else deg - 360
            out += [(deg, False, S @ H_grasp), (deg, True, S @ H_grasp @ HAND_FLIP)]
    return out


def twin_poses(H_grasp: np.ndarray, T_place: np.ndarray | None, anchor: str) -> dict[str, np.ndarray]:
    """The hand poses (4, 4) a grasp commits the arm to: pre-grasp (PRE_GRASP back along the approach), the
    grasp, the lift (LIFT up), and, given the place motion ``T_place`` of the object (world, the model's
    prediction), the place (the hand moved with the object, as if it did not shift in the fingers) and the
    first pre-place pose (PREPLACE[anchor][0] back along RETREAT[anchor])."""
    from taxpose_ndf.checks import LIFT, pre_grasp_pose

    lift = H_grasp.copy()
    lift[2, 3] += LIFT
    poses = {"pre_grasp": pre_grasp_pose(H_grasp), "grasp": H_grasp, "lift": lift}
    if T_place is not None:
        goal = T_place @ H_grasp
        poses.update(pre_place=_translation(PREPLACE[anchor][0] * RETREAT[anchor]) @ goal, place=goal)
    return poses


def choose_grasp_twin(robot, H_grasp: np.ndarray, T_place: np.ndarray | None, anchor: str,
                      reach: float = 1e-3, checker=None, axis: dict | None = None, spins: int = SPINS,
                      safe_margin: float = SAFE_MARGIN) -> tuple[np.ndarray, dict]:
    """Of the predicted hand pose and its twins (:func:`grasp_twins`: its flip; with a body of revolution's
    ``axis``, both spun about it), one whose poses (:func:`twin_poses`) the arm reaches: a pose is reached by an
    IK solution within ``reach`` (m + 0.1 rad) inside the joint limits, its margin the least distance (rad) of
    its joints from their limits. In :func:`grasp_twins`' order (the prediction first, then the smaller spins),
    the first twin that reaches all its poses with ``safe_margin`` to spare is taken, and the rest are not tried;
    with none, the one that reaches most poses, then with the largest margin (a later twin must beat the best so
    far by more than TIE_RAD, so ties keep the earlier). A prediction the arm can carry out is thus kept: on 6
    arbitrary bottle trials, moving to the twin of largest margin when the prediction was reachable turned 2
    successes into a drop and a fall, the hand holding the bottle another way through the carry. With an
    ``ArmChecker`` (``checker``: the table and the arm's own links, :func:`twin_checker`) a pose counts as
    reached only by a configuration that keeps the arm off them (the first free one of
    ``Robot.configurations``, searched from the previous pose's, where the arm would come from). ``robot`` is a
    kinematic Panda (``PandaKinematics``) standing where the scene's does: the evaluation passes
    :func:`chooser_arm`'s, so that the simulation is not touched (the scene's own arm, moved and put back,
    would keep the chooser's motor targets). The arm is put back. Returns (the chosen hand pose, a record for
    results.json)."""
    from taxpose_ndf.robot import LOWER, UPPER

    q_now = robot.joints()
    lo, hi = np.array(LOWER), np.array(UPPER)
    record = {"twins": [], "arm_checked": checker is not None}
    if axis is not None:
        record["axis"] = {k: (np.asarray(v).tolist() if k != "residual" else v) for k, v in axis.items()}
    twins = grasp_twins(H_grasp, axis, spins)
    best, best_key = 0, None
    for i, (deg, flipped, H) in enumerate(twins):
        reached, margin, q_prev = {}, np.inf, q_now
        robot.set_joints(q_now, fingers=None)
        for name, P in twin_poses(H, T_place, anchor).items():
            # each pose's IK starts where the arm would be, at the previous pose's solution
            if checker is None:
                q, err = robot.ik(P)
                found = [q] if err <= reach else []
            else:
                robot.set_joints(q_prev, fingers=None)
                found = [q for q in robot.configurations(P, q_prev, 4)[0] if not checker.in_collision(q)][:1]
            reached[name] = bool(found)
            if found:
                q_prev = found[0]
                margin = min(margin, float(np.min(np.minimum(found[0] - lo, hi - found[0]))))
        key = (sum(reached.values()), margin if np.isfinite(margin) else -1.0)
        record["twins"].append({"spin_deg": deg, "flipped": flipped, "reached": reached, "margin_rad": key[1]})
        if best_key is None or key[0] > best_key[0] or (key[0] == best_key[0] and key[1] > best_key[1] + TIE_RAD):
            best, best_key = i, key
        if all(reached.values()) and key[1] >= safe_margin:
            best = i
            break
    robot.set_joints(q_now, fingers=None)
    record["chosen"] = best
    record["chosen_spin_deg"], record["chosen_flipped"] = twins[best][0], twins[best][1]
    return twins[best][2], record


def chooser_arm(q: np.ndarray, fingers: str = "ndf"):
    """The grasp chooser's kinematic Panda: this process's private planning client's (:func:`arm_geometry`,
    standing where the scene's robot does), at joints ``q`` (7,)."""
    kin = arm_geometry(fingers).kin
    kin.set_joints(q, fingers=None)
    return kin


def twin_checker(fingers: str = "ndf"):
    """The grasp chooser's ArmChecker: the scene's table top and the arm's own links. Not the anchor: the hand
    at the place is where the predicted grasp puts it, not where the object ends up held, and with the
    anchor's reconstruction checked too (on the first 30 arbitrary bottle trials) as many carries touched
    the slab (6) as without it."""
    from taxpose_cli.planning.joint_planner import ArmChecker

    if ("twin", fingers) not in _GEOMETRY:
        _GEOMETRY["twin", fingers] = ArmChecker(arm_geometry(fingers), None, TABLE_TOP)
    return _GEOMETRY["twin", fingers]


# -- place choice with the arm in mind: turns about the peg ---------------------------------------------------
PLACE_TURNS_DEG = tuple(range(15, 181, 15))  # a mug's place turned about the peg's axis by each, both ways
# (180 once), the smaller first: its handle stays on the peg, and released, it swings down to the same rest. The
# model's hanging poses for the test mugs turn the mouth down by a median 51° (the README), which puts the hand under
# the mug. Past 90° the mug is let go above its rest and swings further: it falls off more often (the README), but
# those turns are tried only where every smaller one has failed.
PLACE_RETRY = ("goal_in_collision", "no_path", "unreachable", "arm_collision")  # the goal's own failures: another
# turn may avoid them. Not start_in_collision (the held object, the same for every turn) or arm_no_path (the
# joint planner's whole budget spent, as costly as a carry)
CONTACT_NEAR = 0.015  # m: anchor points this near the placed object are where it rests on the anchor
CYLINDER_BAND = 0.004  # m: a point within this of the fitted cylinder's surface is on it
CYLINDER_HALF = 0.10  # m: the cylinder is fitted this far along its axis either side of the contact
CYLINDER_SEEDS = 8  # starting patches (farthest-point spread over the contact region)
CYLINDER_RESIDUAL = 0.002  # m: a fit whose points lie farther (RMS) from its slices' circles is refused
CYLINDER_SHARE = 0.2  # of the contact region's points that must lie on the cylinder, else refused (the rest: where
# the object touches other parts, e.g. a mug body on the post)
COVER_NEAR = 0.02  # m: the placed object's points this near the cylinder's surface are those around it ...
COVER_BINS = 12  # ... counted in this many equal sectors about its axis
COVER_MIN = 0.4  # the share of sectors they must fill: the object hangs around the cylinder (a handle on a
# peg), so a turn about it keeps it there. Not all: the object's cloud is what the cameras saw of it at its
# start, and they see part of a handle (on 80 upright and arbitrary test trials the peg's fits filled 0.42-1.0:
# results/executed/peg_axis_fit.txt)


def contact_cylinder(anchor_points: np.ndarray, placed_points: np.ndarray) -> dict:
    """The axis of the cylinder of the anchor (its cloud (M, 3), world) that the object placed as
    ``placed_points`` (N, 3) hangs around: a mug's handle on the rack's peg. Fitted to what the cameras saw,
    never read from the simulator.

    The contact region is the anchor's points within CONTACT_NEAR of the placed object. From each of
    CYLINDER_SEEDS patches of it (3 cm around a farthest-point spread of seeds), the axis of revolution
    (:func:`axis_of_revolution`) is fitted, then grown three times to the anchor's points within CYLINDER_BAND
    of its surface and CYLINDER_HALF along it either side of the seed. Each fit is scored by how far the placed
    object surrounds it (``cover``: the share of COVER_BINS sectors about the axis that the object's points
    within COVER_NEAR of its surface fill) and by the share of the contact region on it (``share``). Of the fits
    that qualify (residual, share and cover within CYLINDER_RESIDUAL, CYLINDER_SHARE and COVER_MIN), the
    thinnest is kept. Returns ``point``, ``direction``, ``radius`` (m), ``residual``, ``share`` and ``cover``;
    with none qualifying, the most surrounded fit with ``refused`` naming why (then no turn is tried)."""
    from scipy.spatial import cKDTree

    A, X = np.asarray(anchor_points, dtype=float), np.asarray(placed_points, dtype=float)
    dist, _ = cKDTree(X).query(A)
    contact = A[dist < CONTACT_NEAR]
    if len(contact) < 30:
        return {"refused": f"{len(contact)} anchor points within {CONTACT_NEAR * 100:.1f} cm of the placed object"}
    seeds = [0]
    far = np.linalg.norm(contact - contact[0], axis=1)
    for _ in range(min(CYLINDER_SEEDS, len(contact)) - 1):
        seeds.append(int(far.argmax()))
        far = np.minimum(far, np.linalg.norm(contact - contact[seeds[-1]], axis=1))
    best = None
    for i in seeds:
        sel = A[np.linalg.norm(A - contact[i], axis=1) < 0.03]
        radius = None
        for _ in range(3):
            if len(sel) < 30:
                break
            ax = axis_of_revolution(sel, "most")
            rel = A - ax["point"]
            h = rel @ ax["direction"]
            perp = np.linalg.norm(rel - np.outer(h, ax["direction"]), axis=1)
            along = np.abs(h - (contact[i] - ax["point"]) @ ax["direction"]) < CYLINDER_HALF
            if radius is None:
                radius = float(np.median(perp[along & (perp < 0.03)])) if (along & (perp < 0.03)).any() else 0.0
            on = along & (np.abs(perp - radius) < CYLINDER_BAND)
            if not on.any():
                break
            radius, sel = float(np.median(perp[on])), A[on]
        else:
            rel = contact - ax["point"]
            h = rel @ ax["direction"]
            perp = np.linalg.norm(rel - np.outer(h, ax["direction"]), axis=1)
            share = float((np.abs(perp - radius) < CYLINDER_BAND).mean())
            k = ax["direction"]
            u, v = _across(k)
            rel = X - ax["point"]
            hx = rel @ k
            radial = rel - np.outer(hx, k)
            around = (np.abs(np.linalg.norm(radial, axis=1) - radius) < COVER_NEAR) & (
                np.abs(hx - (contact[i] - ax["point"]) @ k) < CYLINDER_HALF)
            angle = np.arctan2(radial[around] @ v, radial[around] @ u)
            cover = len(np.unique(np.floor((angle + np.pi) / (2 * np.pi) * COVER_BINS))) / COVER_BINS
            fit = {"point": ax["point"], "direction": k, "radius": radius, "residual": ax["residual"],
                   "share": share, "cover": cover}
            ok = ax["residual"] <= CYLINDER_RESIDUAL and share >= CYLINDER_SHARE and cover >= COVER_MIN
            # the thinnest that qualifies: a handle hangs on the peg, not the post it leaves. A fit that mixes the
            # two is fatter, 16-21 mm against the peg's 9 mm: choosing by share alone took one on 9 of the first
            # 30 arbitrary mug trials
            key = (ok, -radius) if ok else (ok, cover, share)
            if best is None or key > best_key:
                best, best_key = fit, key
    if best is None:
        return {"refused": "no cylinder fitted to the contact region"}
    if not best_key[0]:
        best["refused"] = (f"no cylinder qualifies; the best fits {best['residual'] * 1000:.1f} mm RMS, holds "
                           f"{best['share']:.0%} of the contact region and is {best['cover']:.0%} surrounded")
    return best


PLANE_BAND = 0.004  # m: a support point within this of the fitted plane is on it
PLANE_TRIES = 64  # random (seeded) triples of support points tried as the plane
NORMAL_NEIGHBOURS = 16  # a support point's surface normal: the least-spread axis of it and its nearest neighbours
PLANE_MIN = 30  # points the plane must hold
PLANE_UP = math.cos(math.radians(30))  # a rest surface faces up: its normal within 30° of the robot's up (+z)
FOOT_HEIGHT = 0.03  # m: the placed object's points this near its lowest are its foot


def contact_plane(anchor_points: np.ndarray, placed_points: np.ndarray) -> dict:
    """The axis about which an object placed as ``placed_points`` (N, 3, world) on a flat support (a bowl or
    bottle on the slab) can turn and rest the same: the normal of the surface under it, fitted to the anchor's
    cloud ``anchor_points`` (M, 3), through the middle of where it stands. Fitted to what the cameras saw, never
    read from the simulator; only "up" is the robot's own (its base's +z).

    The support region is the anchor's points under the placed object's foot (its points within FOOT_HEIGHT
    of its lowest), at any height: within CONTACT_NEAR of the foot across the vertical. So a place predicted
    inside the slab or above it still finds the slab's top; a wall beside it faces sideways, not up. Only its
    points whose surface faces up within 30° (each point's normal from its NORMAL_NEIGHBOURS nearest) are fitted:
    with the slab's front and a wall in the region, a plane through the corner could hold more points than the
    top (26.6° and 21.4° off in 2 of 83 bottle arbitrary test fits before this filter). Of
    PLANE_TRIES planes through three of its points (``taxpose_cli.segmentation.ransac_plane``, a fixed seed: the
    same fit every run), the one facing up within 30° with the most points within PLANE_BAND is refitted to those
    points (least squares); its normal, turned up, is the ``direction``, and the mean of the points on it the
    ``point``. Returns those with
    ``residual`` (RMS, m) and ``share`` (of the support region on the plane); ``refused`` names why where the
    region or the plane holds fewer than PLANE_MIN points or no plane faces up."""
    from scipy.spatial import cKDTree

    from taxpose_cli.segmentation import ransac_plane

    A, X = np.asarray(anchor_points, dtype=float), np.asarray(placed_points, dtype=float)
    foot = X[X[:, 2] < X[:, 2].min() + FOOT_HEIGHT]
    dist, _ = cKDTree(foot[:, :2]).query(A[:, :2])
    support = A[dist < CONTACT_NEAR]
    if len(support) < PLANE_MIN:
        return {"refused": f"{len(support)} anchor points under the placed object's foot"}
    _, near = cKDTree(support).query(support, k=min(NORMAL_NEIGHBOURS, len(support)))
    local = support[near] - support[near].mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))[1][:, :, 0]
    up = support[np.abs(normals[:, 2]) >= PLANE_UP]  # the surfaces facing up: not the slab's front, not a wall
    if len(up) < PLANE_MIN:
        return {"refused": f"no surface under the placed object faces up ({len(up)} of {len(support)} points)"}
    try:
        n, _, inliers = ransac_plane(up, PLANE_BAND, PLANE_TRIES, np.random.default_rng(0),
                                     facing=(np.array([0.0, 0.0, 1.0]), PLANE_UP))
    except ValueError:
        return {"refused": "no plane under the placed object faces up"}
    if inliers.sum() < PLANE_MIN:
        return {"refused": f"the plane under the placed object holds {int(inliers.sum())} points"}
    n = n if n[2] >= 0 else -n
    if n[2] < PLANE_UP:  # the refit of a strip of points can turn it
        return {"refused": f"the plane under the placed object, refitted, is "
                           f"{math.degrees(math.acos(min(1.0, n[2]))):.0f}° from up"}
    on = up[inliers]
    mid = on.mean(0)
    return {"point": mid, "direction": n, "residual": float(np.sqrt((((on - mid) @ n) ** 2).mean())),
            "share": len(on) / len(support)}


def place_turns(T_goal: np.ndarray, axis: dict | None,
                turns_deg: tuple = PLACE_TURNS_DEG) -> list[tuple[float, np.ndarray]]:
    """The object poses that keep the place ``T_goal`` (4, 4, world) on its peg (or its slab): (turn in degrees,
    pose). The prediction first; given the axis it rests on (the peg's, :func:`contact_cylinder`, or the slab's
    normal, :func:`contact_plane`; not refused), the prediction turned about it by each of ``turns_deg``,
    positive first (180 once)."""
    out = [(0.0, T_goal)]
    if axis is not None and "refused" not in axis:
        for deg in turns_deg:
            out += [(float(sgn * deg), spin_about(axis, math.radians(sgn * deg)) @ T_goal)
                    for sgn in ((1,) if deg % 360 == 180 else (1, -1))]  # +180 and -180 are the same turn
    return out


def choose_place_turn(T_goal: np.ndarray, axis: dict | None, attempt) -> tuple[np.ndarray, object, dict]:
    """The place to carry to: the prediction ``T_goal`` (4, 4) or, where its attempt fails with one of
    PLACE_RETRY, the first of its turns about ``axis`` (:func:`place_turns`) whose attempt succeeds.
    ``attempt(goal)`` plans the carry to an object pose and returns (outcome kind, what it planned). Tries stop
    at the first success or at a failure that no turn can mend. Returns (the goal, what its attempt planned,
    the record: the axis, each try's turn and kind, the chosen turn or None); with no turn succeeding, the
    prediction's own attempt."""
    tried, first = [], None
    for turn, goal in place_turns(T_goal, axis):
        kind, planned = attempt(goal)
        tried.append({"turn_deg": turn, "kind": kind})
        first = first or (T_goal, planned)
        if kind not in PLACE_RETRY:
            break
    record = {"axis": {k: np.asarray(v).tolist() if k in ("point", "direction") else v
                       for k, v in (axis or {}).items()},
              "tried": tried, "chosen_deg": turn if kind == "success" else None}
    if kind != "success":  # no turn did better: the prediction's own failure
        return (*first, record)
    return goal, planned, record


# -- execution ----------------------------------------------------------------------------------------------
@dataclass
class ArmMotion:
    ok: bool  # every IK error within ``reach`` (and no jump)
    mode: str  # path (the hand follows the planned path), joints (a checked joint-space carry) or none
    ik_error: float  # the largest IK error of the chosen motion (m + 0.1 rad)
    goal_ik_error: float  # the least IK error found for the goal's hand pose (out of reach if > 1 mm)
    carry: list = field(default_factory=list)  # joint targets (7,) to the pre-place pose
    approach: list = field(default_factory=list)  # joint targets along the final approach
    carry_hands: list = field(default_factory=list)  # the hand poses (4, 4) of ``carry`` (arm="follow": for the speeds)
    approach_hands: list = field(default_factory=list)
    checks: int = 0  # collision checks of the joint-space carry
    why: str = ""  # with mode planned and not ok: unreachable, arm_collision or arm_no_path
    arm_plan: dict = field(default_factory=dict)  # the joint planner's record (mode planned)


def arm_motion(robot, plan: PlacePlan, H_held: np.ndarray, s: ExecuteSettings) -> ArmMotion:
    """Joint targets that carry the hand along the plan (hand = moved_T_held · H_held).

    First the planned path itself, pose by pose (``Robot.follow``, toward each of a few configurations of the
    goal, ``Robot.configurations``). Where no IK solution is continuous along it (a wrist joint reaches its limit: turning a mug
    from upright to hanging takes ~100-180° of wrist roll) the carry to the pre-place pose is made in joint
    space instead: the straight joint-space line to a configuration from which the final approach is
    continuous, sampled every ``JOINT_STEP`` rad, each sample's object pose (forward kinematics) checked
    with the plan's collision checker as the planner checks its own. The final approach always follows the
    plan. Kinematic only: the arm is put back where it was."""
    saved = robot.save_state()
    q_now = robot.joints()
    hands = [T @ H_held for T in plan.poses[1:]]
    k = plan.approach_from  # hands[k - 1] is the pre-place pose
    ends, goal_error = robot.configurations(hands[-1], q_now, EXTRA_SEEDS)
    best = ArmMotion(False, "none", np.inf, goal_error)  # no configuration at the goal: out of reach
    for end in ends[:3]:
        qs, errors = robot.follow(hands, q_now, end, s.jump)
        if max(errors) < best.ik_error:
            best = ArmMotion(max(errors) <= s.reach, "path", max(errors), goal_error, qs[:k], qs[k:], hands[:k],
                             hands[k:])
        if best.ok:
            break
    checks, H_inv = 0, np.linalg.inv(H_held)
    for end in ends if not best.ok else ():
        back, errors = robot.follow(hands[k - 1:-1][::-1], end, None, s.jump)  # goal -> pre-place
        if max(errors) > s.reach:
            continue
        q_pre = back[-1]
        n = max(1, math.ceil(float(np.abs(q_pre - q_now).max()) / JOINT_STEP))
        line, line_hands = [], []
        for i in range(1, n + 1):
            q = q_now + i / n * (q_pre - q_now)
            robot.set_joints(q, fingers=None)
            H = robot.hand_pose()
            checks += 1
            if plan.checker.in_collision(H @ H_inv):
                break
            line.append(q)
            line_hands.append(H)
        else:
            best = ArmMotion(True, "joints", max(errors), goal_error, line, back[:-1][::-1] + [end], line_hands,
                             hands[k:], checks)
            break
    best.checks = checks
    robot.restore_state(saved)
    robot.hold_still(gain=0.3)
    return best


_GEOMETRY: dict = {}  # the planning client's Panda, one per process (its base where the scene's robot stands)
ROBOT_BASE = (0.0, 0.0, 1.0)  # taxpose_ndf.robot.Robot's


def arm_geometry(fingers: str = "ndf"):
    """The :class:`taxpose_cli.planning.panda.PandaGeometry` of a Panda standing where the scene's does, with
    the fingers' collision model ``fingers``, in a private PyBullet client of this process (made once)."""
    if ("geo", fingers) not in _GEOMETRY:
        from taxpose_cli.planning.panda import PandaGeometry, panda_client

        base = _translation(ROBOT_BASE)
        _GEOMETRY["geo", fingers] = PandaGeometry(panda_client(base, fingers))
    return _GEOMETRY["geo", fingers]


def plan_arm(robot, plan: PlacePlan, H_held: np.ndarray, s: ExecuteSettings, seed: int) -> ArmMotion:
    """The arm's motion to the place, planned in joint space with every link checked (``arm="planned"``).

    The goal's configurations (``Robot.configurations``) are each followed back along the final approach to
    the pre-place pose (``Robot.follow``); one whose approach keeps every link off the anchor, the table
    and the arm's shoulder, and the object off the arm's links and base
    (:class:`taxpose_cli.planning.joint_planner.ArmChecker` without the object's checks against the anchor,
    which the approach brings it into contact with) gives a pre-place configuration. The carry from the configuration
    now to any of them is OMPL's (``plan_joints``), the object moved with the hand and checked as well.
    Statuses: ``mode`` planned; ``ok`` False with ``why`` unreachable (no IK at the goal or along the
    approach), arm_collision (every approach touches with a link) or arm_no_path (the joint planner
    found none within its budget, or the arm starts in collision). Kinematic: the arm is put back."""
    from taxpose_cli.planning.joint_planner import ArmChecker, JointPlanSettings, densify, plan_joints

    geo = arm_geometry(robot.fingers)
    table_z = plan.checker.table_z
    carrying = ArmChecker(geo, plan.checker.anchor, table_z, plan.checker, H_held)
    saved = robot.save_state()
    q_now = robot.joints()
    grazed = carrying.hold_at(q_now)  # links the held object's reconstruction touches already: not checked
    links_only = carrying.without_object()  # the approach brings the object onto the anchor by design
    hands = [T @ H_held for T in plan.poses[1:]]
    k = plan.approach_from  # hands[k - 1] is the pre-place pose, hands[k:] the approach to the goal
    ends, goal_error = robot.configurations(hands[-1], q_now, EXTRA_SEEDS)
    starts, approaches, collided = [], [], 0
    for end in ends:
        back, errors = robot.follow(hands[k - 1:-1][::-1], end, None, s.jump)  # goal -> pre-place
        if max(errors) > s.reach:
            continue
        approach = back[:-1][::-1] + [end]  # the joint targets from the pre-place pose on
        if any(links_only.in_collision(q) for q in densify([back[-1], *approach], JOINT_STEP)):
            collided += 1
            continue
        starts.append(back[-1])
        approaches.append(approach)
    checks = links_only.checks
    motion = ArmMotion(False, "planned", np.inf, goal_error, checks=checks)
    if not starts:
        motion.why = "arm_collision" if collided else "unreachable"
    else:
        path = plan_joints(carrying, q_now, starts, JointPlanSettings(s.planner, seed, s.max_checks,
                                                                      s.simplify_checks, JOINT_STEP))
        motion.checks += path.checks
        motion.arm_plan = {"status": path.status, "message": path.message, "checks": path.checks,
                           "object_unchecked_links": grazed,
                           "search_checks": path.search_checks, "waypoints": len(path.qs),
                           "joint_travel_rad": path.joint_travel}
        if path.status != "success":
            motion.why = "arm_no_path"
        else:
            carry = path.qs[1:]
            approach = approaches[path.goal_index]
            motion = ArmMotion(True, "planned", 0.0, goal_error, carry, approach, [], hands[k:], motion.checks,
                               arm_plan=motion.arm_plan)  # carry_hands: unused, the carry is driven in joints
    robot.restore_state(saved)
    robot.hold_still(gain=0.3)
    return motion


def _drive_joints(scene, qs: list[np.ndarray], speed: float) -> int:
    """Drive the arm along the straight joint-space segments through ``qs`` (position control, the target
    moving along each segment step by step, the fastest joint at ``speed`` rad/s); returns the steps."""
    from taxpose_ndf.robot import ARM

    robot, p = scene.robot, scene.p
    prev, steps = robot.joints(), 0
    for q in qs:
        n = max(2, math.ceil(240 * float(np.abs(q - prev).max()) / speed))
        for i in range(1, n + 1):
            target = prev + (q - prev) * (i / n)
            p.setJointMotorControlArray(robot.body, ARM, p.POSITION_CONTROL, targetPositions=list(target),
                                        forces=[240.0] * 7, positionGains=[0.3] * 7, physicsClientId=scene.cid)
            scene.step(1)
        steps, prev = steps + n, q
    return steps


def _drive(scene, qs: list[np.ndarray], hands: list[np.ndarray], speed: float, turn_speed: float) -> int:
    """Drive the arm through the joint waypoints ``qs`` (joint position control), each leg in as many steps
    as its hand motion at ``speed`` (m/s) and ``turn_speed`` (rad/s) needs; returns the steps."""
    from taxpose_ndf.robot import ARM

    robot, p = scene.robot, scene.p
    prev, steps = robot.hand_pose(), 0
    for q, H in zip(qs, hands):
        p.setJointMotorControlArray(robot.body, ARM, p.POSITION_CONTROL, targetPositions=list(q),
                                    forces=[240.0] * 7, positionGains=[0.3] * 7, physicsClientId=scene.cid)
        dist = float(np.linalg.norm(H[:3, 3] - prev[:3, 3]))
        n = max(2, math.ceil(240 * max(dist / speed, rotation_angle(prev[:3, :3], H[:3, :3]) / turn_speed)))
        scene.step(n)
        steps, prev = steps + n, H
    return steps




def _robot_object_collisions(scene, enable: bool) -> None:
    p = scene.p
    for link in range(-1, p.getNumJoints(scene.robot.body, physicsClientId=scene.cid)):
        p.setCollisionFilterPair(scene.object, scene.robot.body, -1, link, int(enable), physicsClientId=scene.cid)


def resume_after_grasp(scene) -> None:
    """After ``restoreState`` to the moment the grasp was lifted: motor commands are not part of a saved
    state, so hold the arm where it is and keep closing the fingers (force 50); the collision filters the
    teleported place turned off are turned on again."""
    from taxpose_ndf.robot import CLOSE_FORCE, FINGERS

    p, robot = scene.p, scene.robot
    robot.hold_still(gain=0.3)
    p.setJointMotorControlArray(robot.body, FINGERS, p.VELOCITY_CONTROL, targetVelocities=[-0.1] * 2,
                                forces=[CLOSE_FORCE] * 2, physicsClientId=scene.cid)
    p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 1, physicsClientId=scene.cid)
    _robot_object_collisions(scene, True)


@dataclass
class ExecutedPlace:
    place: bool  # the protocol's figure: touches the anchor, not the floor (release_table solid: nor the table)
    kind: str  # success or one of EXECUTED_KINDS
    strict: bool  # and the strict check (mug on the peg; bowl/bottle upright on the slab)
    touched: bool  # touched the anchor at some moment after the release
    hold: str  # friction or constraint
    held: bool  # a finger pad within 2 mm of the object at the end of the carry
    slip: float  # how far (m + 0.1 rad) the object moved in the hand during the carry
    ik_error: float | None  # the largest IK error of the arm's motion (m + 0.1 rad)
    goal_ik_error: float | None  # the least IK error found at the goal's hand pose (> 1 mm: out of reach)
    goal_error: float | None  # object pose at release vs the goal (m + 0.1 rad)
    carry: str | None  # planned (a joint-space plan), path (the hand followed the object's path), joints (a checked
    # joint-space line), none
    carry_checks: int  # collision checks of the arm's motion
    arm_plan: dict  # the joint planner's record (arm="planned")
    steps: int  # simulation steps, carry to the end of the wait
    plan: dict  # PlacePlan.summary()
    place_turn: dict | None = None  # with a place axis: the axis, each turn tried (degrees, outcome), the chosen one
    on_table: bool | None = None  # within 1 mm of the table top at the end (release_table "off": into it)

    def to_dict(self) -> dict:
        return asdict(self)


def run_executed_place(scene, category: str, T_goal: np.ndarray, object_points: np.ndarray,
                       T_observed: np.ndarray, anchor_points: np.ndarray, seed: int,
                       settings: ExecuteSettings | None = None, place_axis: dict | None = None) -> ExecutedPlace:
    """Plan and execute the place of the object now in the hand to the object pose ``T_goal`` (4, 4).

    ``object_points`` (K, 3) is the object's dense cloud observed at its pose ``T_observed``, ``anchor_points``
    (M, 3) the anchor's; the object's pose now (held) comes from the simulation, the cloud is moved with it.
    Given ``place_axis`` (:func:`contact_cylinder`, or :func:`contact_plane` on the slab), where the prediction's
    goal fails the plan or the arm (PLACE_RETRY), its turns about that axis (:func:`place_turns`) are tried in
    order and the first that the arm can carry to is executed; every try is recorded in ``place_turn``. The
    prediction's own plan is the same with or without the axis.
    """
    from taxpose_ndf.checks import strict_place
    from taxpose_ndf.robot import CLOSE_FORCE, FINGER_OPEN, FINGERS, HAND, pose_error

    s = settings or ExecuteSettings()
    p, robot, cid = scene.p, scene.robot, scene.cid
    t0 = time.perf_counter()
    T_held, H_held = scene.object_pose(), robot.hand_pose()
    held_points = apply_transform(T_held @ np.linalg.inv(T_observed), object_points)
    checker = place_checker(held_points, anchor_points, s)

    def attempt(goal):
        plan = plan_place(held_points, anchor_points, goal @ np.linalg.inv(T_held), scene.anchor, seed, s,
                          search=s.arm == "follow", checker=checker)
        if plan.status != "success":
            return plan.status, (plan, None)
        motion = plan_arm(robot, plan, H_held, s, seed) if s.arm == "planned" else arm_motion(robot, plan, H_held, s)
        return ("success" if motion.ok else motion.why or "unreachable"), (plan, motion)

    T_goal, (plan, motion), record = choose_place_turn(T_goal, place_axis, attempt)
    turns = {} if place_axis is None else {"place_turn": record}

    def result(kind, place=False, **kw):
        base = dict(strict=False, touched=False, held=True, slip=0.0, ik_error=None, goal_ik_error=None,
                    goal_error=None, steps=0, carry=None, carry_checks=0, arm_plan={})
        base.update(kw)
        return ExecutedPlace(place, kind, hold=s.hold, plan=plan.summary(), **turns, **base)

    if plan.status != "success":
        return result(plan.status)
    object_T_hand = np.linalg.inv(T_held) @ H_held
    motion.arm_plan["planning_seconds"] = time.perf_counter() - t0  # meshes, checks, IK, OMPL: reported only
    arm = dict(ik_error=float(motion.ik_error) if np.isfinite(motion.ik_error) else None,
               goal_ik_error=motion.goal_ik_error, carry=motion.mode,
               carry_checks=motion.checks, arm_plan=motion.arm_plan)
    if not motion.ok:
        return result(motion.why or "unreachable", **arm)
    hold = None
    if s.hold == "constraint":
        pos, quat = p.getBasePositionAndOrientation(scene.object, physicsClientId=cid)
        hand = p.getLinkState(robot.body, HAND, physicsClientId=cid)
        inv_pos, inv_quat = p.invertTransform(hand[0], hand[1])  # the link's inertial frame
        rel_pos, rel_quat = p.multiplyTransforms(inv_pos, inv_quat, pos, quat)
        hold = p.createConstraint(robot.body, HAND, scene.object, -1, p.JOINT_FIXED, [0, 0, 0], rel_pos, [0, 0, 0],
                                  parentFrameOrientation=rel_quat, physicsClientId=cid)
        p.changeConstraint(hold, maxForce=200.0, physicsClientId=cid)
    p.setJointMotorControlArray(robot.body, FINGERS, p.VELOCITY_CONTROL, targetVelocities=[-0.1] * 2,
                                forces=[s.carry_grip] * 2, physicsClientId=cid)  # the squeeze while carried
    if s.carry_mass is not None:
        p.changeDynamics(scene.object, -1, mass=s.carry_mass, physicsClientId=cid)
    if s.arm == "planned":
        steps = _drive_joints(scene, motion.carry, s.joint_speed)
    else:
        steps = _drive(scene, motion.carry, motion.carry_hands, s.carry_speed, s.turn_speed)
    scene.step(s.settle_steps)
    steps += _drive(scene, motion.approach, motion.approach_hands, s.approach_speed, s.turn_speed)
    scene.step(s.settle_steps)
    steps += 2 * s.settle_steps
    T_now = scene.object_pose()
    slip = pose_error(np.linalg.inv(T_now) @ robot.hand_pose(), object_T_hand)
    goal_error = pose_error(T_now, T_goal)
    held = bool(robot.pads_near(scene.object, 0.002))
    # release: open, let go, back the hand out along its approach axis (no robot-object contacts), wait
    if hold is not None:
        p.removeConstraint(hold, physicsClientId=cid)
    p.setJointMotorControlArray(robot.body, FINGERS, p.POSITION_CONTROL, targetPositions=[FINGER_OPEN] * 2,
                                forces=[CLOSE_FORCE] * 2, physicsClientId=cid)
    scene.step(s.release_steps)
    _robot_object_collisions(scene, False)
    H = robot.hand_pose()
    H[:3, 3] -= s.retreat * H[:3, 2]
    robot.move_to(H, s.retreat_steps, scene)
    if s.release_table == "off":  # as the original: the robot's and the table's collisions with the object off
        p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 0, physicsClientId=cid)
    else:  # the earlier, stricter check: the robot and the table solid through the wait, the table a failure
        _robot_object_collisions(scene, True)
    steps += s.release_steps + s.retreat_steps
    touched = False
    for _ in range(s.wait_steps // 20):
        scene.step(20)
        touched = touched or bool(scene.touching_anchor(0.001))
    steps += s.wait_steps
    on_anchor = bool(scene.touching_anchor(0.001))
    on_table = scene.touching(scene.table, -1, 0.001)  # with release_table "off": it hangs or rests into the table
    off_ground = not scene.touching(scene.plane, -1, 0.001) and (s.release_table == "off" or not on_table)
    if s.release_table == "off":
        p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 1, physicsClientId=cid)
        _robot_object_collisions(scene, True)
    place = held and on_anchor and off_ground
    kind = "success" if place else ("dropped" if not held else ("falls" if touched else "misses"))
    return result(kind, place, strict=bool(place and strict_place(scene, category)), touched=touched or on_anchor,
                  held=held, slip=float(slip), goal_error=float(goal_error), steps=int(steps), on_table=on_table,
                  **arm)
