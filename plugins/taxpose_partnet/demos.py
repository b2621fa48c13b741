"""One placement demo: anchor (part opened, optional yaw), an action object at a random start, rendered clouds
and the ground-truth cross-pose.

Demo ``i`` of a dataset is a function of the settings and ``i`` alone (its seed is derived from the dataset
seed and ``i``), so shards and workers produce the same demos as one process. Demos are dealt to the
(instance, goal) pairs of the split in contiguous, equal blocks; a pair whose goal site the cameras cannot
see hands its demos to the next pair.

Ground truth (the reference's): the action keeps the identity orientation; its goal is the site's position
for its size, in the anchor frame. With an anchor yaw θ (about the world z axis through the origin) the goal
turns with the anchor, so ``T_AB = [R_θ | R_θ g − R_θ s]`` for start s and goal g: a yaw-only rotation and a
translation, stored as the demo's ``transform``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from taxpose_partnet.action_objects import ACTION_OBJECTS
from taxpose_partnet.goals import DEFINED, GOALS

SITE_MODELS = ("labelled", "random", "nominal")
START_LO = np.array([-1.0, -1.4, 0.1])  # random start box of the action (the reference's)
START_HI = np.array([0.5, 1.4, 0.2])


@dataclass
class Settings:
    """What a dataset is made with (stored as the file's ``generator`` attribute)."""

    goal: str = "all"  # in | on | left | right | all (goal-conditioned)
    split: str = "train"  # train: seen instances; test: unseen
    n: int = 100  # demos in the whole dataset (all shards)
    seed: int = 0
    objects: str | None = None  # a PartNet-Mobility-layout folder; None: the procedural furniture
    categories: tuple = ()  # restrict to these anchor categories (empty: all)
    actions: tuple = tuple(ACTION_OBJECTS)
    camera: str = "random"  # random: the reference's one camera drawn per sample; fixed: its fixed one; arc
    cameras: int = 4  # cameras of the arc model
    width: int = 640  # the reference's 640 × 480
    height: int = 480
    site: str = "labelled"  # labelled: one site per instance and goal near the region's middle (a labeller's
    # scatter, goals.LABEL_SPREAD); random: each demo's site drawn anywhere in the region; nominal: the middle one
    anchor_yaw_deg: float = 22.5  # |yaw| bound of the anchor and its goal; 0: none
    action_cloud: str = "full"  # full: the object's whole cloud (the reference); rendered: what the cameras see
    action_points: int = 200
    anchor_points: int = 1800
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        from taxpose_cli.errors import TaxposeError

        if self.goal not in (*GOALS, "all"):
            raise TaxposeError("--goal", f"{self.goal!r}; expected one of {', '.join(GOALS)} or all")
        if self.split not in ("train", "test"):
            raise TaxposeError("--split", f"{self.split!r}; expected train or test")
        from taxpose_partnet.render import CAMERA_MODELS

        if self.camera not in CAMERA_MODELS:
            raise TaxposeError("--camera", f"{self.camera!r}; expected one of {', '.join(CAMERA_MODELS)}")
        if self.site not in SITE_MODELS:
            raise TaxposeError("--site", f"{self.site!r}; expected one of {', '.join(SITE_MODELS)}")
        if self.action_cloud not in ("full", "rendered"):
            raise TaxposeError("--action-cloud", f"{self.action_cloud!r}; expected full or rendered")
        bad = [a for a in self.actions if a not in ACTION_OBJECTS]
        if bad or not self.actions:
            raise TaxposeError("--actions", f"unknown action object(s) {', '.join(bad) or '(none)'} "
                                            f"(known: {', '.join(ACTION_OBJECTS)})")
        for name in ("n", "cameras", "width", "height", "action_points", "anchor_points"):
            if getattr(self, name) < 1:
                raise TaxposeError(f"--{name.replace('_', '-')}", f"{getattr(self, name)}; expected ≥ 1")
        if not 0 <= self.anchor_yaw_deg <= 180:
            raise TaxposeError("--anchor-yaw", f"{self.anchor_yaw_deg}; expected 0 – 180 degrees")

    @property
    def goal_names(self) -> list[str]:
        return list(GOALS) if self.goal == "all" else []

    @property
    def task(self) -> str:
        return "partnet.gc" if self.goal == "all" else f"partnet.{self.goal}"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["categories"], d["actions"] = list(self.categories), list(self.actions)
        return d


def demo_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, i]).generate_state(1, np.uint32)[0])


class DemoMaker:
    """Makes demos of one dataset; holds a PyBullet scene and the goal sites of the anchors it has seen."""

    def __init__(self, settings: Settings):
        from taxpose_partnet.mobility import Library
        from taxpose_partnet.render import Scene

        self.s = settings
        self.library = Library(settings.objects)
        cats = settings.categories or None
        goals = GOALS if settings.goal == "all" else (settings.goal,)
        self.pairs = [(i, g) for i in self.library.ids(settings.split, cats) for g in goals
                      if g in DEFINED[self.library.category(i)]]
        from taxpose_cli.errors import TaxposeError

        if not self.pairs:
            raise TaxposeError("--goal", f"no {settings.split} instance has goal {settings.goal!r}"
                                         + (f" among categories {', '.join(settings.categories)}" if cats else ""))
        self.scene = Scene()
        self._sites: dict[str, dict] = {}
        self._instances: dict = {}

    def close(self) -> None:
        self.scene.close()

    def instance(self, instance_id: str):
        if instance_id not in self._instances:
            self._instances[instance_id] = self.library.get(instance_id)
        return self._instances[instance_id]

    def sites(self, instance_id: str) -> dict:
        if instance_id not in self._sites:
            from taxpose_partnet.goals import find_sites

            self.scene.load_anchor(self.instance(instance_id))
            self._sites[instance_id] = find_sites(self.scene)
        return self._sites[instance_id]

    def pair(self, i: int):
        """The (instance, goal) pair of demo ``i``, skipping pairs whose site is undefined."""
        k0 = i * len(self.pairs) // self.s.n
        for k in range(len(self.pairs)):
            inst, goal = self.pairs[(k0 + k) % len(self.pairs)]
            if self.sites(inst)[goal] is not None:
                return inst, goal
        from taxpose_cli.errors import TaxposeError

        raise TaxposeError("--goal", "no instance of the selection has a visible, collision-free goal site")

    def make(self, i: int):
        """Demo ``i`` (a taxpose_cli.dataset.Demo)."""
        from taxpose_cli.dataset import Demo
        from taxpose_partnet.goals import fits
        from taxpose_partnet.render import yaw_matrix

        s = self.s
        seed = demo_seed(s.seed, i)
        rng = np.random.default_rng(seed)
        inst_id, goal = self.pair(i)
        site = self.sites(inst_id)[goal]
        scene = self.scene
        anchor = scene.load_anchor(self.instance(inst_id))  # at yaw 0
        labelled = [site.label(self.instance(inst_id).key)] if s.site == "labelled" else []
        # the reference re-draws the scale until the object fits the goal; then other objects, then the smallest
        tries = [(a, None) for a in [str(rng.choice(list(s.actions))) for _ in range(5)] for _ in range(8)]
        tries += [(a, ACTION_OBJECTS[a].scale[0]) for a in s.actions]
        for name, scale in tries:
            scale = ACTION_OBJECTS[name].random_scale(rng) if scale is None else scale
            drawn = [site.draw(rng) for _ in range(3)] if s.site == "random" else labelled
            for where in drawn + [site]:  # the nominal site last
                g = fits(scene, where, name, scale)
                if g is not None:
                    break
            if g is not None:
                break
        if g is None:
            from taxpose_cli.errors import TaxposeError

            raise TaxposeError(inst_id, f"demo {i}: no action object ({', '.join(s.actions)}) fits its {goal!r} goal")
        theta = math.radians(float(rng.uniform(-s.anchor_yaw_deg, s.anchor_yaw_deg)))
        scene.set_yaw(theta)
        R = yaw_matrix(theta)
        body = scene.add_action(name, scale, [0, 0, -10])
        try:
            start, pts, ids = self._start(rng, body, anchor)
        finally:
            scene.remove(body)
        anchor_pts = pts[ids == anchor.body]
        if s.action_cloud == "full":
            from taxpose_partnet.action_objects import cloud

            action_pts = cloud(name) * scale + start
        else:
            action_pts = pts[ids == body]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = R @ g - R @ start
        return Demo(self._fps(action_pts, s.action_points, rng), self._fps(anchor_pts, s.anchor_points, rng),
                    action_id=name, anchor_id=self.instance(inst_id).key, action_scale=float(scale),
                    anchor_scale=1.0, goal=GOALS.index(goal) if s.goal == "all" else -1, seed=seed, transform=T)

    def _start(self, rng, body, anchor):
        """A collision-free start and the scene rendered by the settings' cameras, each attempt drawing both anew.

        As the reference, the action object must be in view (its render's action mask non-empty), even when its
        full cloud is what the demo stores; a rendered action cloud needs 10 points. The earlier ``arc`` model
        accepts an unseen action with a full cloud, as it did."""
        from taxpose_partnet.render import camera_rig

        s, scene = self.s, self.scene
        lo, hi = scene.anchor_aabb("all")
        need = 10 if s.action_cloud == "rendered" else (0 if s.camera == "arc" else 1)
        for attempt in range(200):
            start = rng.uniform(START_LO, START_HI)
            scene.move(body, start)
            if scene.collides(body, anchor.body):
                continue
            pts, ids = scene.render(camera_rig(s.camera, (lo + hi) / 2, rng, s.cameras, s.width, s.height))
            if (ids == anchor.body).sum() < 20:
                continue
            if (ids == body).sum() >= need or attempt >= 150:
                return start, pts, ids
        raise RuntimeError("no collision-free start with the anchor in view")

    @staticmethod
    def _fps(points: np.ndarray, n: int, rng) -> np.ndarray:
        if len(points) == 0:
            raise RuntimeError("an object has no points in the cameras' views")
        if len(points) > 4 * n:
            points = points[rng.choice(len(points), 4 * n, replace=False)]
        return fps(points, n, rng)


def fps(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest-point sample ``n`` of (K, 3) ``points`` from a random start, float32 (n, 3) (the core's
    sampler; a cloud of fewer than ``n`` points is padded with random repeats)."""
    from taxpose_cli.sampling import farthest_point_sample

    return farthest_point_sample([np.asarray(points, dtype=np.float32)], n, rng)[0]


_CLOUD_SCENES: dict = {}


def furniture_cloud(instance_id: str, rng: np.random.Generator, objects: str | None = None,
                    camera: str = "random") -> np.ndarray:
    """One rendered cloud (K, 3) of a furniture instance as the task sees it: part opened, random yaw, the
    task's cameras (by default the reference's one random camera; for embedding pretraining,
    ``Category.sample_cloud``). A view that misses the anchor is drawn again."""
    from taxpose_partnet.render import camera_rig

    if objects not in _CLOUD_SCENES:
        from taxpose_partnet.mobility import Library
        from taxpose_partnet.render import Scene

        _CLOUD_SCENES[objects] = (Library(objects), Scene())
    library, scene = _CLOUD_SCENES[objects]
    anchor = scene.load_anchor(library.get(instance_id))
    scene.set_yaw(math.radians(float(rng.uniform(-22.5, 22.5))))
    lo, hi = scene.anchor_aabb("all")
    for _ in range(20):
        pts, ids = scene.render(camera_rig(camera, (lo + hi) / 2, rng))
        if (ids == anchor.body).sum() >= 20:
            break
    return pts[ids == anchor.body]
