"""An SE(3) path of the action object from its observed pose to its goal pose (OMPL + FCL).

Frames: poses are 4×4 transforms of the action cloud as observed, in the frame of the input
files (``p' = R p + t`` on column vectors; identity = the observed pose). OMPL's state is the
pose of the action's centroid ``c``: position ``x`` and unit quaternion ``q`` (x, y, z, w), i.e.
``T = [[R(q), x - R(q) c], [0, 1]]``, so rotations turn the object about itself. The rotation
part of OMPL's metric is weighted by the action's radius (≈ the arc its farthest point sweeps).

Budgets are collision checks, never wall-clock time, so a seed gives the same path on any
machine: OMPL's random generator is seeded (``ompl.util.RNG.setSeed``) before anything is made,
its search stops after ``max_checks`` validity checks (or at the first exact solution), and the
path is then shortened by a seeded random shortcutter with its own check budget. Every returned
pose has been collision-checked, and consecutive poses differ by at most ``step_m`` of centroid
travel and ``step_deg`` of rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from taxpose_cli.errors import TaxposeError
from taxpose_cli.geometry import apply_transform
from taxpose_cli.native import import_native
from taxpose_cli.planning.collision import CollisionChecker

EXIT_CODES = {"success": 0, "goal_in_collision": 3, "start_in_collision": 4, "no_path": 5}
STATUSES = tuple(EXIT_CODES)


@dataclass
class PlanSettings:
    planner: str = "RRTConnect"
    seed: int = 0
    max_checks: int = 50_000  # validity checks for OMPL's search
    simplify_checks: int = 2_000  # validity checks for the shortcutter
    step_m: float = 0.01  # most centroid travel between consecutive poses
    step_deg: float = 5.0  # most rotation between consecutive poses
    margin: float | None = None  # beyond the scene's box; default: the action's radius


@dataclass
class PlanResult:
    status: str  # one of STATUSES
    poses: list[np.ndarray]  # each (4, 4); [] unless status == "success"
    planner: str
    seed: int
    checks: int  # all validity checks, search + re-check + shortcut
    search_checks: int
    penetration_depth: float | None  # metres, for start/goal_in_collision
    path_length: float  # metres of centroid travel
    rotation_deg: float  # total rotation along the path
    bounds: tuple[list[float], list[float]] = field(default_factory=lambda: ([], []))  # centroid box
    message: str = ""

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> rotation (3, 3)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (radians) of the rotation between unit quaternions a and b."""
    return 2.0 * math.acos(min(1.0, abs(float(a @ b))))


def _slerp(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (4,), the short way round."""
    dot = float(a @ b)
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + f * (b - a)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - f) * theta) * a + math.sin(f * theta) * b) / math.sin(theta)
    return q / np.linalg.norm(q)


def _middle_first(n: int) -> list[int]:
    """0..n-1 ordered by bisection (middle, then quarter points, ...)."""
    order, spans = [], [(0, n - 1)]
    for lo, hi in spans:  # the list grows while it is walked: breadth-first
        if lo <= hi:
            order.append((lo + hi) // 2)
            spans += [(lo, order[-1] - 1), (order[-1] + 1, hi)]
    return order


def planner_names() -> list[str]:
    """The geometric planners this OMPL build offers."""
    ob = import_native("ompl.base", "planning")
    og = import_native("ompl.geometric", "planning")

    return sorted(n for n in dir(og) if isinstance(getattr(og, n), type) and issubclass(getattr(og, n), ob.Planner))


def resolve_planner(name: str):
    """(canonical name, class) of an OMPL geometric planner, matched case-insensitively."""
    import ompl.geometric as og

    names = planner_names()
    match = [n for n in names if n.lower() == name.lower()]
    if not match:
        raise TaxposeError("--planner", f"unknown planner {name!r}; available: {', '.join(names)}")
    return match[0], getattr(og, match[0])


class _Path:
    """States as (x (3,), q (4,)) pairs and the checker-backed operations on them."""

    def __init__(self, checker: CollisionChecker, centroid: np.ndarray, radius: float, s: PlanSettings):
        self.checker, self.c, self.radius, self.s = checker, centroid, radius, s

    def pose(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The 4×4 transform that puts the centroid at x, turned by q about itself."""
        T = np.eye(4)
        T[:3, :3] = R = _quat_to_matrix(q)
        T[:3, 3] = x - R @ self.c
        return T

    def valid(self, x: np.ndarray, q: np.ndarray) -> bool:
        return not self.checker.in_collision(self.pose(x, q))

    def cost(self, a, b) -> float:
        """Centroid travel plus the radius times the rotation angle (≈ the farthest point's arc)."""
        d = b[0] - a[0]
        return math.sqrt(float(d @ d)) + self.radius * _quat_angle(a[1], b[1])

    def chain_cost(self, states: list) -> list[float]:
        return [self.cost(a, b) for a, b in zip(states[:-1], states[1:])]

    def between(self, a, b):
        """The interior states of the straight segment a → b at the step bounds, made on demand:
        (how many, state(k) for k in 0..how many - 1)."""
        d = b[0] - a[0]
        n = max(1, math.ceil(max(math.sqrt(float(d @ d)) / self.s.step_m,
                                 math.degrees(_quat_angle(a[1], b[1])) / self.s.step_deg) - 1e-9))
        return n - 1, lambda k: (a[0] + d * ((k + 1) / n), _slerp(a[1], b[1], (k + 1) / n))

    def segment_free(self, count: int, state, budget: int) -> tuple[list | None, int]:
        """Check ``count`` states middle-first (collisions show up sooner): (the states in order
        if all are free, else None; checks used)."""
        used, states = 0, [None] * count
        for k in _middle_first(count):
            if used >= budget:
                return None, used
            used += 1
            states[k] = state(k)
            if not self.valid(*states[k]):
                return None, used
        return states, used

    def smooth_turn(self, path: list, i: int, j: int) -> list | None:
        """States i+1..j-1 with their positions kept and their rotations slerped from i's to j's
        in proportion to the distance travelled; None where a step would turn too far."""
        d = np.cumsum([0.0] + [float(np.linalg.norm(path[k + 1][0] - path[k][0])) for k in range(i, j)])
        f = d / d[-1] if d[-1] > 0 else np.linspace(0.0, 1.0, j - i + 1)
        qs = [_slerp(path[i][1], path[j][1], float(fk)) for fk in f]
        if max(math.degrees(_quat_angle(a, b)) for a, b in zip(qs[:-1], qs[1:])) > self.s.step_deg:
            return None
        return [(path[k][0], qs[k - i]) for k in range(i + 1, j)]

    def shortcut(self, path: list, rng: np.random.Generator, budget: int, attempts: int = 600) -> list:
        """Deterministic random shortcutting of a dense path within ``budget`` checks: even
        attempts join two states straight, odd ones only even out the rotation between them."""
        edges = self.chain_cost(path)  # edges[k]: cost of path[k] -> path[k + 1]
        pairs = [(0, len(path) - 1)]  # the straight line first
        for attempt in range(attempts):
            if budget <= 0 or len(path) < 3:
                break
            i, j = pairs.pop() if pairs else sorted(int(k) for k in rng.choice(len(path), 2, replace=False))
            if j - i < 2:
                continue
            old = sum(edges[i:j])
            if attempt % 2 == 0:
                if self.cost(path[i], path[j]) >= old - 1e-9:
                    continue
                count, state = self.between(path[i], path[j])
            else:
                turned = self.smooth_turn(path, i, j)
                if turned is None or sum(self.chain_cost([path[i]] + turned + [path[j]])) >= old - 1e-9:
                    continue
                count, state = len(turned), turned.__getitem__
            new, used = self.segment_free(count, state, budget)
            budget -= used
            if new is not None:
                path = path[: i + 1] + new + path[j:]
                edges = edges[:i] + self.chain_cost([path[i]] + new + [path[i + len(new) + 1]]) + edges[j:]
        return path


def _ompl_state(space, x, q):
    st = space.allocState()
    st.setXYZ(float(x[0]), float(x[1]), float(x[2]))
    r = st.rotation()
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return st


def _xq(st) -> tuple[np.ndarray, np.ndarray]:
    r = st.rotation()
    return np.array([st.getX(), st.getY(), st.getZ()]), np.array([r.x, r.y, r.z, r.w])


def _search(path: _Path, name: str, start, goal, lo, hi) -> tuple[list | None, int, str]:
    """OMPL search within the check budget; the raw solution densified with OMPL's own
    interpolation (the states its motion validator checked), re-checked:
    (states or None, checks of the search, why None)."""
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    ou.setLogLevel(ou.LOG_NONE)  # OMPL's own messages: the result says what happened
    s, checker = path.s, path.checker
    ou.RNG.setSeed(s.seed + 1)  # OMPL refuses seed 0
    space = ob.SE3StateSpace()
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    space.setSubspaceWeight(1, 2.0 * path.radius)  # SO(3) distance is half the angle
    extent = float(np.linalg.norm(hi - lo))
    space.getSubspace(0).setLongestValidSegmentFraction(0.95 * s.step_m / extent)
    space.getSubspace(1).setLongestValidSegmentFraction(0.95 * math.radians(s.step_deg) / math.pi)
    ss = og.SimpleSetup(space)
    # The budget is a C++ condition that the validity checker trips: some planners (PRM) poll the
    # termination condition from a thread of their own, which must not call back into Python.
    budget = ob.plannerNonTerminatingCondition()
    first = checker.checks

    def valid(st) -> bool:
        ok = path.valid(*_xq(st))
        if checker.checks - first >= s.max_checks:
            budget.terminate()
        return ok

    ss.setStateValidityChecker(valid)
    ss.setStartAndGoalStates(_ompl_state(space, *start), _ompl_state(space, *goal))
    ss.setPlanner(resolve_planner(name)[1](ss.getSpaceInformation()))
    ptc = ob.plannerOrTerminationCondition(budget, ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()))
    ss.solve(ptc)
    searched = checker.checks - first
    states, note = None, f"no path within {s.max_checks} collision checks"
    if ss.haveExactSolutionPath():
        raw = list(ss.getSolutionPath().getStates())
        states = [_xq(raw[0])]
        tmp = space.allocState()
        for a, b in zip(raw[:-1], raw[1:]):
            nd = space.validSegmentCount(a, b)
            seg = []
            for j in range(1, nd):
                space.interpolate(a, b, j / nd, tmp)
                seg.append(_xq(tmp))
            seg.append(_xq(b))
            if not all(path.valid(*st) for st in seg):
                states = None  # the planner's path fails the re-check (planner-specific edge checks)
                note = "the planner's path failed the dense re-check of its motions"
                break
            states.extend(seg)
        del tmp, raw
    del ss, space, bounds, ptc, budget, valid  # freed now (no cycles), not reported as leaks at exit
    return states, searched, note


def plan_path(checker: CollisionChecker, action_points: np.ndarray, scene_points: np.ndarray,
              goal: np.ndarray, settings: PlanSettings | None = None) -> PlanResult:
    """Plan from the identity (observed pose) to ``goal`` (4, 4).

    ``action_points`` (K, 3) is the observed action cloud, ``scene_points`` (M, 3) the anchor's;
    the centroid's box is theirs (action at start and goal included), widened by the margin.
    """
    s = settings or PlanSettings()
    name = resolve_planner(s.planner)[0]
    if not 0 <= s.seed < 2**32 - 1 or s.max_checks < 1:
        raise TaxposeError("--seed" if s.max_checks >= 1 else "--max-checks",
                           f"needs 0 <= seed < 2**32 - 1 and max_checks >= 1, got {s.seed} and {s.max_checks}")
    c = action_points.mean(axis=0)  # (3,)
    radius = max(float(np.linalg.norm(action_points - c, axis=1).max()), 1e-3)
    path = _Path(checker, c, radius, s)
    R_g = goal[:3, :3]
    start = (c.copy(), np.array([0.0, 0.0, 0.0, 1.0]))
    from scipy.spatial.transform import Rotation

    goal_state = (R_g @ c + goal[:3, 3], Rotation.from_matrix(R_g).as_quat())  # quaternion (x, y, z, w)
    margin = radius if s.margin is None else float(s.margin)
    every = np.concatenate([scene_points, action_points, apply_transform(goal, action_points)])
    lo, hi = every.min(axis=0) - margin, every.max(axis=0) + margin
    if checker.table_z is not None:
        lo[2] = max(lo[2], min(checker.table_z, start[0][2], goal_state[0][2]))
    done = dict(planner=name, seed=s.seed, bounds=(lo.tolist(), hi.tolist()))
    first = checker.checks
    for status, T in (("start_in_collision", np.eye(4)), ("goal_in_collision", goal)):
        if checker.in_collision(T):
            depth = checker.penetration_depth(T)
            return PlanResult(status, [], checks=checker.checks - first, search_checks=0, penetration_depth=depth,
                              path_length=0.0, rotation_deg=0.0,
                              message=f"{status.split('_')[0]} pose penetrates by {depth * 1000:.1f} mm", **done)
    states, searched, note = _search(path, name, start, goal_state, lo, hi)
    if states is None:
        return PlanResult("no_path", [], checks=checker.checks - first, search_checks=searched,
                          penetration_depth=None, path_length=0.0, rotation_deg=0.0, message=note, **done)
    states = path.shortcut(states, np.random.default_rng(s.seed), s.simplify_checks)
    poses = [path.pose(*st) for st in states]
    poses[0], poses[-1] = np.eye(4), np.array(goal, dtype=np.float64)  # exactly (both checked above)
    length = sum(float(np.linalg.norm(b[0] - a[0])) for a, b in zip(states[:-1], states[1:]))
    turn = sum(math.degrees(_quat_angle(a[1], b[1])) for a, b in zip(states[:-1], states[1:]))
    return PlanResult("success", poses, checks=checker.checks - first, search_checks=searched,
                      penetration_depth=None, path_length=length, rotation_deg=turn,
                      message=f"{len(poses)} poses, {length:.3f} m, {turn:.1f} deg", **done)
