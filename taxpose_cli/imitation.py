"""Expert trajectories and DAgger relabels for the end-to-end baselines (App. G.2.4), task-agnostic.

The expert is the core's SE(3) planner (``taxpose plan``: OMPL on meshes reconstructed from the demo's own
clouds, FCL collision checks, the support plane under the lowest point): it plans the action from its start
to the demo's goal. Its dense path is cut into **steps** of at most ``step_m`` of centroid travel and
``step_deg`` of rotation; where the planner finds no path (or the reconstruction puts the start or goal in
collision) the expert moves in a straight line (centroid lerp, rotation slerp) and the demo says so.

A **step demo** is one state of a trajectory: the action cloud where the expert has moved it, the anchor,
and as its ``transform`` the step the expert takes from there (the identity at the goal: the policy learns
to stop). The core's trainer fits a step policy (``model.method = e2e``: xyz + quaternion; ``goal_flow`` with
``policy.max_steps`` > 0: a dense flow per step, Trajectory Flow) on a file of them.

**DAgger** (Ross et al. 2011): the current policy is rolled out from each demo's start; every state it visits
is labelled with the expert's first step from there (planned from that state), and the aggregate of those
and the earlier step demos trains the next policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from taxpose_cli.dataset_schema import Demo


@dataclass
class ExpertSettings:
    step_m: float = 0.05  # most centroid travel of one step
    step_deg: float = 10.0  # most rotation of one step
    max_checks: int = 20_000  # the planner's search budget (collision checks), per plan
    voxel: float = 0.02  # reconstruction grid of the clouds (m)
    seed: int = 0
    # "planned": the turns of the planner's path as they are (a sampling planner's path wanders in rotation:
    # on the PartNet validation pairs it turns 64 deg in all for 11 deg from start to goal); "even": the path's
    # turn from start to goal spread over its travel (Expert.even_turn), where that stays collision-free
    turn: str = "planned"

    def __post_init__(self):
        from taxpose_cli.errors import TaxposeError

        if self.turn not in ("planned", "even"):
            raise TaxposeError("--turn", f"{self.turn!r}; expected planned or even")
        for name in ("step_m", "step_deg", "voxel"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise TaxposeError(f"--{name.replace('_', '-')}", f"{getattr(self, name)}; expected > 0")
        if self.max_checks < 1:
            raise TaxposeError("--max-checks", f"{self.max_checks}; expected ≥ 1")


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))


def _apart(A: np.ndarray, B: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """Centroid travel (m) and rotation (°) from pose A to pose B of a cloud with centroid c (observed)."""
    return float(np.linalg.norm((B[:3, :3] - A[:3, :3]) @ c + B[:3, 3] - A[:3, 3])), _angle_deg(A[:3, :3].T @ B[:3, :3])


def _between(A: np.ndarray, B: np.ndarray, c: np.ndarray, fractions) -> list[np.ndarray]:
    """Poses at ``fractions`` of the straight line from A to B: centroid lerp, rotation slerp."""
    from scipy.spatial.transform import Rotation, Slerp

    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))
    ca, cb = A[:3, :3] @ c + A[:3, 3], B[:3, :3] @ c + B[:3, 3]
    out = []
    for f in fractions:
        T = np.eye(4)
        T[:3, :3] = slerp([f]).as_matrix()[0]
        T[:3, 3] = (1 - f) * ca + f * cb - T[:3, :3] @ c
        out.append(T)
    return out


def straight_line(A: np.ndarray, B: np.ndarray, c: np.ndarray, s: ExpertSettings) -> list[np.ndarray]:
    """Poses from A to B (both included): centroid lerp, rotation slerp, in the fewest equal steps within
    ``s.step_m`` and ``s.step_deg``."""
    dist, turn = _apart(A, B, c)
    n = max(1, math.ceil(max(dist / s.step_m, turn / s.step_deg) - 1e-9))
    out = _between(A, B, c, np.linspace(0.0, 1.0, n + 1))
    out[0], out[-1] = np.array(A, float), np.array(B, float)
    return out


def cut_into_steps(poses: list[np.ndarray], c: np.ndarray, s: ExpertSettings) -> list[np.ndarray]:
    """The dense path's poses thinned greedily so consecutive ones are at most one step apart (first and last
    kept); a gap of the dense path wider than a step is crossed by a straight line."""

    def within(A, B):
        dist, turn = _apart(A, B, c)
        return dist <= s.step_m + 1e-9 and turn <= s.step_deg + 1e-9

    out, k = [poses[0]], 1
    while k < len(poses):
        if not within(out[-1], poses[k]):
            out.extend(straight_line(out[-1], poses[k], c, s)[1:])
            k += 1
            continue
        j = k
        while j + 1 < len(poses) and within(out[-1], poses[j + 1]):
            j += 1
        out.append(poses[j])
        k = j + 1
    return out


class _From:
    """A collision checker seen from pose W of the action: ``in_collision(T)`` tests ``T @ W``."""

    def __init__(self, checker, W: np.ndarray):
        self.base, self.W = checker, W
        self.table_z = checker.table_z

    @property
    def checks(self) -> int:
        return self.base.checks

    def in_collision(self, T):
        return self.base.in_collision(T @ self.W)

    def penetration_depth(self, T):
        return self.base.penetration_depth(T @ self.W)


class Expert:
    """Plans for one demo's clouds (observed action at its start, anchor): meshes made once, plans from any
    pose of the action to its goal."""

    def __init__(self, action_points: np.ndarray, anchor_points: np.ndarray, settings: ExpertSettings):
        from taxpose_cli.planning.collision import CollisionChecker, scene_meshes

        self.P_a = np.asarray(action_points, dtype=np.float64)
        self.P_b = np.asarray(anchor_points, dtype=np.float64)
        self.s = settings
        self.c = self.P_a.mean(axis=0)
        rec_a, rec_b, table_z, _ = scene_meshes(self.P_a, self.P_b, settings.voxel, None, True)
        self.checker = CollisionChecker(rec_b, rec_a, table_z)

    def path(self, W: np.ndarray, goal: np.ndarray) -> tuple[list[np.ndarray], str]:
        """Step poses (each a pose of the observed action) from W to ``goal``, and how they were made: the
        planner's "success", else its failure status (then a straight line)."""
        from taxpose_cli.planning.planner import PlanSettings, plan_path

        # a start or goal that touches the reconstructed anchor (an object resting in a cavity, on a surface)
        # is entered and left straight up: the path is planned between the nearest free poses above them
        W_free, goal_free = self.lifted(W), self.lifted(goal)
        if W_free is None or goal_free is None:
            return straight_line(W, goal, self.c, self.s), "no_free_pose"
        rel = goal_free @ np.linalg.inv(W_free)  # the goal seen from the start
        moved = self.P_a @ W_free[:3, :3].T + W_free[:3, 3]
        result = plan_path(_From(self.checker, W_free), moved, self.P_b, rel,
                           PlanSettings(seed=self.s.seed, max_checks=self.s.max_checks))
        if result.status != "success":
            return straight_line(W, goal, self.c, self.s), result.status
        path = cut_into_steps([T @ W_free for T in result.poses], self.c, self.s)
        if self.s.turn == "even":
            path = self.even_turn(path)
        up = straight_line(W, W_free, self.c, self.s)[:-1] if W_free is not W else []
        down = straight_line(goal_free, goal, self.c, self.s)[1:] if goal_free is not goal else []
        how = "success" if W_free is W and goal_free is goal else "success_lifted"
        return [*up, *path, *down], how

    def even_turn(self, poses: list[np.ndarray]) -> list[np.ndarray]:
        """The path's centroid positions kept, its rotation re-timed: between poses whose planned rotation is
        kept (at first the two ends), the slerp from one's rotation to the next's at each pose's fraction of the
        centroid's travel. A re-timed pose, or the midpoint of a re-timed step, that collides keeps its planned
        rotation instead (both ends of the step), and the stretches between are re-timed again, until every
        re-timed pose and midpoint is free; then cut into steps again. ``poses`` unchanged if every pose keeps
        its planned rotation, or if the new cut's poses or midpoints collide."""
        centres = np.array([T[:3, :3] @ self.c + T[:3, 3] for T in poses])
        travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
        n = len(poses)
        if n < 3 or travel[-1] < 1e-9:
            return poses
        seen: dict[bytes, bool] = {}  # a stretch that a pass leaves as it was is not checked again

        def collides(T):
            key = T.tobytes()
            if key not in seen:
                seen[key] = self.checker.in_collision(T)
            return seen[key]

        keep = {0, n - 1}
        while True:
            retimed = self._retimed(poses, centres, travel, sorted(keep))
            bad = {j for j in range(1, n - 1) if j not in keep and collides(retimed[j])}
            for j in range(n - 1):
                if not {j, j + 1} <= keep and collides(_between(retimed[j], retimed[j + 1], self.c, [0.5])[0]):
                    bad |= {j, j + 1}  # (a step between two kept poses is the planned one)
            bad -= keep
            if not bad:
                break
            keep |= bad
        if len(keep) == n:
            return poses
        out = cut_into_steps(retimed, self.c, self.s)
        if len(out) == n and all(A is B for A, B in zip(out, retimed)):
            return out  # (the loop checked these poses and steps)
        kept = {id(retimed[j]) for j in keep}  # the cut thinned the steps or added poses between them: check anew
        checks = [T for T in out[1:-1] if id(T) not in kept]
        checks += [_between(A, B, self.c, [0.5])[0] for A, B in zip(out[:-1], out[1:])
                   if not (id(A) in kept and id(B) in kept)]
        if any(collides(T) for T in checks):
            return poses
        return out

    def _retimed(self, poses, centres, travel, keep: list[int]) -> list[np.ndarray]:
        """Poses at the planned centroids, with the planned rotations at the ``keep`` indices (sorted, the ends
        among them) and between two of them the slerp of their rotations at the travel's fractions."""
        out = [np.array(T, float) for T in poses]
        for a, b in zip(keep[:-1], keep[1:]):
            if b - a < 2:
                continue
            span = travel[b] - travel[a]
            f = (travel[a:b + 1] - travel[a]) / span if span > 1e-9 else np.linspace(0.0, 1.0, b - a + 1)
            for j, T in zip(range(a + 1, b), _between(poses[a], poses[b], self.c, f[1:-1])):
                T[:3, 3] = centres[j] - T[:3, :3] @ self.c
                out[j] = T
        return out

    def lifted(self, T: np.ndarray, most: float = 0.15, step: float = 0.01) -> np.ndarray | None:
        """T if the action there is free, else T raised by the least multiple of ``step`` (up to ``most``) that
        frees it; None if none does."""
        if not self.checker.in_collision(T):
            return T
        for k in range(1, int(round(most / step)) + 1):
            up = T.copy()
            up[2, 3] += k * step
            if not self.checker.in_collision(up):
                return up
        return None

    def first_step(self, W: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, str]:
        """The expert's step (4, 4, applied to the cloud at W) from pose W toward ``goal``."""
        dist, turn = _apart(W, goal, self.c)
        if dist < 1e-6 and turn < 1e-4:
            return np.eye(4), "at_goal"
        poses, how = self.path(W, goal)
        return poses[1] @ np.linalg.inv(W), how


def step_demo(demo: Demo, W: np.ndarray, step: np.ndarray) -> Demo:
    """The step demo of ``demo``'s action at pose W, labelled with ``step``."""
    pts = np.asarray(demo.action_points, dtype=np.float64)
    return Demo((pts @ W[:3, :3].T + W[:3, 3]).astype(np.float32), np.asarray(demo.anchor_points, np.float32),
                action_id=demo.action_id, anchor_id=demo.anchor_id, action_scale=demo.action_scale,
                anchor_scale=demo.anchor_scale, goal=demo.goal, seed=demo.seed,
                transform=np.asarray(step, dtype=np.float64))


def trajectory_demos(demo: Demo, settings: ExpertSettings) -> tuple[list[Demo], str]:
    """A demo's expert trajectory as step demos (its last state, at the goal, labelled with the identity)."""
    if demo.transform is None:
        from taxpose_cli.errors import TaxposeError

        raise TaxposeError("demo", "has no transform: no goal to plan to")
    expert = Expert(demo.action_points, demo.anchor_points, settings)
    poses, how = expert.path(np.eye(4), np.asarray(demo.transform, dtype=np.float64))
    out = [step_demo(demo, A, B @ np.linalg.inv(A)) for A, B in zip(poses[:-1], poses[1:])]
    out.append(step_demo(demo, poses[-1], np.eye(4)))
    return out, how


def relabel(demo: Demo, visited: list[np.ndarray], settings: ExpertSettings) -> tuple[list[Demo], list[str]]:
    """DAgger's labels: for each pose the policy visited, the expert's first step from there to the goal."""
    expert = Expert(demo.action_points, demo.anchor_points, settings)
    goal = np.asarray(demo.transform, dtype=np.float64)
    out, hows = [], []
    for W in visited:
        step, how = expert.first_step(W, goal)
        out.append(step_demo(demo, W, step))
        hows.append(how)
    return out, hows
