"""A joint-space path of the Panda carrying the action object, every arm link collision-checked (OMPL + FCL).

The state is the arm's 7 joint angles (radians) within the URDF's limits. A configuration is valid when
(:class:`ArmChecker`):
- no link but the base's touches the anchor's mesh (FCL, the links' convex hulls as PyBullet's physics
  has them, against the mesh reconstructed from the anchor's cloud);
- no link reaches below the support plane ``z = table_z`` (the lowest hull vertex, exact);
- the hand's end (link 7, the hand, the fingers) does not touch the shoulder or the upper arm (links 1-4);
  pairs that already touch in the robot's own rest and seed configurations are left out. Other pairs are
  not checked: their convex hulls overlap where the meshes are apart (a folded elbow), and the
  simulation's Panda, loaded without self-collision, passes through them too;
- the carried object, moved rigidly with the hand, is free of the anchor and the table (the SE(3)
  planner's :class:`taxpose_cli.planning.collision.CollisionChecker`), and of the arm's own links and base:
  every link but the hand and fingers that hold it, less those it already touches where it is held
  (:meth:`ArmChecker.hold_at`). A carry that swings the object through the robot's base knocks it out of
  a friction grip (seen in simulation: a held mug struck the base and link 0 with up to 66 N).

Budgets are collision checks, never wall-clock time, as for the SE(3) planner: OMPL's generator is seeded,
the search stops after ``max_checks`` validity checks or at the first exact solution, the path is then
shortened by a seeded random shortcutter with its own budget, and every configuration of the result,
and every one between consecutive ones at ``step_rad`` (the most any joint moves), has been checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from taxpose_cli.planning.panda import HAND, LOWER, REST, SEEDS, UPPER, PandaGeometry, inside_hull
from taxpose_cli.planning.planner import _middle_first, resolve_planner


@dataclass
class JointPlanSettings:
    planner: str = "RRTConnect"
    seed: int = 0
    max_checks: int = 20_000  # validity checks for OMPL's search
    simplify_checks: int = 2_000  # validity checks for the shortcutter
    step_rad: float = 0.02  # the most any joint moves between consecutive checked configurations


@dataclass
class JointPath:
    status: str  # success, start_in_collision, goal_in_collision or no_path
    qs: list = field(default_factory=list)  # (7,) each: start ... goal; [] unless success
    checks: int = 0  # all validity checks
    search_checks: int = 0
    message: str = ""
    goal_index: int | None = None  # which of the goal configurations the path ends at
    joint_travel: float = 0.0  # the sum over segments of the largest joint motion (rad)


class ArmChecker:
    """Tests the arm at a configuration (7,) against the anchor, the table, itself and, through the
    carried object, the anchor and the table again; counts the tests.

    ``anchor_mesh``: the anchor's reconstruction (``Reconstruction``; None: no anchor). ``held``: the
    carried object's :class:`CollisionChecker` (None: nothing carried) and ``H_held`` (4, 4) the hand pose
    at which the object is where ``held`` has it (the identity motion)."""

    def __init__(self, geometry: PandaGeometry, anchor_mesh=None, table_z: float | None = None, held=None,
                 H_held: np.ndarray | None = None):
        import fcl

        from taxpose_cli.planning.collision import _bvh

        self.geo, self.table_z, self.held = geometry, table_z, held
        self.H_held_inv = None if H_held is None else np.linalg.inv(H_held)
        self._anchor = None if anchor_mesh is None else fcl.CollisionObject(_bvh(anchor_mesh.mesh), fcl.Transform())
        self._anchor_lo, self._anchor_hi = (None, None) if anchor_mesh is None else anchor_mesh.mesh.bounds
        self._request = fcl.CollisionRequest()
        links = geometry.links
        touching_at_rest = set()
        for q in [REST, *SEEDS]:
            geometry.place(np.array(q))
            touching_at_rest |= {(a, b) for a, b in self._pairs(links) if self._touch(a, b)}
        self.self_pairs = [(a, b) for a, b in self._pairs(links) if (a, b) not in touching_at_rest]
        # the carried object against the links that do not hold it (indices into links) and the base
        self.object_links = [i for i, link in enumerate(links) if link < HAND] if held is not None else []
        self.object_base = held is not None and geometry.base_object is not None
        self.object_scene = held is not None  # the carried object against the anchor and the table
        # a few of its vertices: FCL's meshes touch only where surfaces cross, so an object wholly inside a
        # link's hull is found by a vertex inside it
        verts = held._action_verts if held is not None else np.zeros((0, 3))
        self._object_probes = verts[:: max(1, len(verts) // 32)]
        self.checks = 0

    def hold_at(self, q: np.ndarray) -> list[str]:
        """Leave out of the carried object's checks the links (and base) it touches with the arm at ``q``,
        where the hand holds it as ``held`` has it; returns them ('link L', 'base'). A reconstruction
        from the cameras is a little larger than the object, and the fingers' neighbours may graze it."""
        if self.held is None:
            return []
        frames = self.geo.place(np.asarray(q, dtype=np.float64))
        touching = self._object_contacts(frames, self.object_motion(), first=False)
        self.object_links = [i for i in self.object_links if f"link {self.geo.links[i]}" not in touching]
        self.object_base = self.object_base and "base" not in touching
        return touching

    def _object_contacts(self, frames: list[np.ndarray], M: np.ndarray, first: bool) -> list[str]:
        """The arm's links (and base) that the carried object touches, the links at ``frames`` (the
        geometry's :meth:`~PandaGeometry.place`) and the object moved by ``M`` (:meth:`object_motion`)."""
        import fcl

        self.held._place(M)
        obj = self.held._action_obj
        c = M[:3, :3] @ self.held._action_centre + M[:3, 3]
        r = self.held._action_radius
        probes = None
        found = []

        def touches(link_obj, planes, T) -> bool:
            nonlocal probes
            if fcl.collide(link_obj, obj, self._request, fcl.CollisionResult()):
                return True
            if probes is None:
                probes = self._object_probes @ M[:3, :3].T + M[:3, 3]
            return inside_hull(planes, T, probes)

        for i in self.object_links:
            if float(np.linalg.norm(frames[i][:3, 3] - c)) > r + self.geo.radii[i]:
                continue
            if touches(self.geo.objects[i], self.geo.planes[i], frames[i]):
                found.append(f"link {self.geo.links[i]}")
                if first:
                    return found
        if (self.object_base and float(np.linalg.norm(self.geo.base_origin - c)) <= r + self.geo.base_radius
                and touches(self.geo.base_object, self.geo.base_planes, self.geo.base_frame)):
            found.append("base")
        return found

    @staticmethod
    def _pairs(links):
        """Index pairs into ``links`` of the hand's end (link 7, the hand, the fingers) against the shoulder and
        upper arm (links 1-4): where a Panda within its joint limits can hit itself. Other pairs of the
        convex hulls overlap in configurations whose meshes are apart (links 4-6 in a folded elbow)."""
        distal = {i for i, link in enumerate(links) if link >= 6}
        proximal = {i for i, link in enumerate(links) if link <= 3}
        return [(a, b) for a, b in combinations(range(len(links)), 2)
                if (a in proximal and b in distal) or (b in proximal and a in distal)]

    def _touch(self, a: int, b: int) -> bool:
        import fcl

        return bool(fcl.collide(self.geo.objects[a], self.geo.objects[b], self._request, fcl.CollisionResult()))

    def collisions(self, q: np.ndarray, first: bool = False) -> list[str]:
        """What the arm at ``q`` touches: 'link L: table', 'link L: anchor', 'links L-M', 'object' (the carried
        object on the anchor or table), 'object: link L' or 'object: base' (PyBullet link indices); with
        ``first``, only the first found."""
        import fcl

        frames = self.geo.place(np.asarray(q, dtype=np.float64))
        found = []
        for i, (T, hull) in enumerate(zip(frames, self.geo.hulls)):
            if self.table_z is not None and float((hull @ T[2, :3]).min() + T[2, 3]) < self.table_z:
                found.append(f"link {self.geo.links[i]}: table")
                if first:
                    return found
        if self._anchor is not None:
            for i, (T, r) in enumerate(zip(frames, self.geo.radii)):
                c = T[:3, 3]
                gap = np.maximum(np.maximum(self._anchor_lo - c, c - self._anchor_hi), 0.0)
                if float(gap @ gap) > r * r:
                    continue
                if fcl.collide(self.geo.objects[i], self._anchor, self._request, fcl.CollisionResult()):
                    found.append(f"link {self.geo.links[i]}: anchor")
                    if first:
                        return found
        for a, b in self.self_pairs:
            if self._touch(a, b):
                found.append(f"links {self.geo.links[a]}-{self.geo.links[b]}")
                if first:
                    return found
        if self.held is None:
            return found
        M = self.object_motion()
        if self.object_scene and self.held.in_collision(M):
            found.append("object")
            if first:
                return found
        return found + [f"object: {what}" for what in self._object_contacts(frames, M, first)]

    def without_object(self) -> "ArmChecker":
        """The same checks less the carried object's against the anchor and the table, which a final approach
        brings into contact by design; its checks against the arm's own links and base stay (sharing the
        meshes and link pairs; its own count)."""
        import copy

        other = copy.copy(self)
        other.object_scene, other.checks = False, 0
        return other

    def object_motion(self) -> np.ndarray:
        """The motion (4, 4) of the carried object from where ``held`` has it to the hand's pose now."""
        return self.geo.kin.hand_pose() @ self.H_held_inv

    def in_collision(self, q: np.ndarray) -> bool:
        self.checks += 1
        return bool(self.collisions(q, first=True))


def _segment(a: np.ndarray, b: np.ndarray, step: float) -> list[np.ndarray]:
    """The configurations strictly between a and b at most ``step`` apart (max over joints)."""
    n = max(1, math.ceil(float(np.abs(b - a).max()) / step - 1e-9))
    return [a + (b - a) * (k / n) for k in range(1, n)]


def _free(checker: ArmChecker, states: list[np.ndarray], budget: int) -> tuple[bool, int]:
    """Whether all states are free (checked middle-first, within ``budget``): (free, checks used)."""
    used = 0
    for k in _middle_first(len(states)):
        if used >= budget:
            return False, used
        used += 1
        if checker.in_collision(states[k]):
            return False, used
    return True, used


def _shortcut(checker: ArmChecker, path: list[np.ndarray], step: float, rng: np.random.Generator, budget: int,
              attempts: int = 200) -> list[np.ndarray]:
    """Seeded random shortcutting of a path of waypoints (each segment straight in joint space) within
    ``budget`` checks; the straight line from start to goal is tried first."""
    pairs = [(0, len(path) - 1)]
    for _ in range(attempts):
        if budget <= 0 or len(path) < 3:
            break
        i, j = pairs.pop() if pairs else sorted(int(k) for k in rng.choice(len(path), 2, replace=False))
        if j - i < 2:
            continue
        ok, used = _free(checker, [path[i]] + _segment(path[i], path[j], step) + [path[j]], budget)
        budget -= used
        if ok:
            path = path[: i + 1] + path[j:]
    return path


def plan_joints(checker: ArmChecker, q_start: np.ndarray, goals: list[np.ndarray],
                settings: JointPlanSettings | None = None) -> JointPath:
    """A collision-free joint path from ``q_start`` (7,) to any of ``goals`` (each (7,)): the waypoints of
    straight joint-space segments, each checked every ``step_rad``."""
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    s = settings or JointPlanSettings()
    first = checker.checks
    q_start = np.asarray(q_start, dtype=np.float64)
    if checker.in_collision(q_start):
        return JointPath("start_in_collision", checks=checker.checks - first,
                         message="the start configuration is in collision: " + ", ".join(checker.collisions(q_start)))
    free_goals = [(i, np.asarray(g, dtype=np.float64)) for i, g in enumerate(goals)]
    free_goals = [(i, g) for i, g in free_goals if not checker.in_collision(g)]
    if not free_goals:
        why = "; ".join(", ".join(checker.collisions(g)) for g in goals[:3]) if goals else "none given"
        return JointPath("goal_in_collision", checks=checker.checks - first,
                         message=f"no goal configuration is free ({len(goals)} tried: {why})")
    # the straight line first: most carries are free of obstacles
    for i, g in free_goals:
        ok, _ = _free(checker, _segment(q_start, g, s.step_rad), s.max_checks)
        if ok:
            return JointPath("success", [q_start, g], checker.checks - first, 0, "straight joint-space line", i,
                             float(np.abs(g - q_start).max()))
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(s.seed + 1)  # OMPL refuses seed 0
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for j in range(7):
        bounds.setLow(j, LOWER[j])
        bounds.setHigh(j, UPPER[j])
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(0.95 * s.step_rad / space.getMaximumExtent())
    ss = og.SimpleSetup(space)
    budget = ob.plannerNonTerminatingCondition()
    search_from = checker.checks

    def as_array(st) -> np.ndarray:
        return np.array([st[j] for j in range(7)])

    def valid(st) -> bool:
        ok = not checker.in_collision(as_array(st))
        if checker.checks - search_from >= s.max_checks:
            budget.terminate()
        return ok

    def state(q):
        st = space.allocState()
        for j in range(7):
            st[j] = float(q[j])
        return st

    # OMPL refuses a start or goal outside the bounds: the simulation's joints may rest a hair past a limit
    lo, hi = np.asarray(LOWER), np.asarray(UPPER)
    ss.setStateValidityChecker(valid)
    ss.setStartState(state(np.clip(q_start, lo, hi)))
    goal_states = ob.GoalStates(ss.getSpaceInformation())
    for _, g in free_goals:
        goal_states.addState(state(np.clip(g, lo, hi)))
    ss.setGoal(goal_states)
    ss.setPlanner(resolve_planner(s.planner)[1](ss.getSpaceInformation()))
    ptc = ob.plannerOrTerminationCondition(budget, ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()))
    ss.solve(ptc)
    searched = checker.checks - search_from
    path, note = None, f"no path within {s.max_checks} collision checks"
    if ss.haveExactSolutionPath():
        path = [as_array(st) for st in ss.getSolutionPath().getStates()]
        path[0] = q_start  # the clipped ends back where they are (within a check step: densely re-checked)
        path[-1] = free_goals[int(np.argmin([float(np.abs(path[-1] - np.clip(g, lo, hi)).max())
                                             for _, g in free_goals]))][1]
    del ss, space, bounds, ptc, budget, valid, goal_states
    if path is None:
        return JointPath("no_path", checks=checker.checks - first, search_checks=searched, message=note)
    dense_ok = all(_free(checker, _segment(a, b, s.step_rad), 10**9)[0] for a, b in zip(path[:-1], path[1:]))
    if not dense_ok:
        return JointPath("no_path", checks=checker.checks - first, search_checks=searched,
                         message="the planner's path failed the dense re-check of its motions")
    path = _shortcut(checker, path, s.step_rad, np.random.default_rng(s.seed), s.simplify_checks)
    end = int(np.argmin([float(np.abs(path[-1] - g).max()) for _, g in free_goals]))
    travel = sum(float(np.abs(b - a).max()) for a, b in zip(path[:-1], path[1:]))
    return JointPath("success", path, checker.checks - first, searched,
                     f"{len(path)} waypoints, {travel:.2f} rad of joint travel", free_goals[end][0], travel)


def densify(qs: list[np.ndarray], step: float) -> list[np.ndarray]:
    """The waypoints with the configurations between them at ``step`` (the checked ones), in order."""
    out = [qs[0]]
    for a, b in zip(qs[:-1], qs[1:]):
        out += _segment(a, b, step) + [b]
    return out


ARM_EXIT_CODES = {"success": 0, "goal_in_collision": 3, "start_in_collision": 4, "no_path": 5, "unreachable": 6}


def plan_carry(checker: ArmChecker, q_start: np.ndarray, H_goal: np.ndarray, settings: JointPlanSettings | None = None,
               extra_seeds: int = 24) -> tuple[JointPath, float]:
    """Plan the arm from ``q_start`` (7,) to any configuration that puts the hand at ``H_goal`` (4, 4).

    The goal's configurations are IK solutions from ``q_start``, the robot's seeds and ``extra_seeds``
    fixed random ones (``PandaKinematics.configurations``); those within 1 mm (m + 0.1 rad) are the
    planner's goals. Returns (the path, whose status may also be ``unreachable``: no IK solution; the least
    IK error found). Kinematic: the arm is left at the start."""
    kin = checker.geo.kin
    q_start = np.asarray(q_start, dtype=np.float64)
    goals, least = kin.configurations(H_goal, q_start, extra_seeds)
    kin.set_joints(q_start, fingers=None)
    if not goals:
        return JointPath("unreachable", message=f"no IK solution for the hand's goal pose (least error "
                                                 f"{least * 1000:.1f} mm + 0.1 rad)"), least
    path = plan_joints(checker, q_start, goals, settings)
    kin.set_joints(q_start, fingers=None)
    return path, least
