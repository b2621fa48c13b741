"""Object categories of the NDF plugin for embedding pretraining (``taxpose pretrain --category mug``).

Mugs, bowls, bottles: a cloud is sampled from an instance's procedural mesh surface at a random trial scale
(the benchmark's scale range), in the upright frame (the 4 cameras see most of an object, so the full
surface stands in for a rendering); instances are the procedural train/test splits. Rack, slab, gripper:
the single instance used at test time (as App. E.2 pretrains them), rendered by the benchmark's 4 cameras
in its scene (320×240), the gripper parked as the grasp task observes it.
"""

from __future__ import annotations

import numpy as np

from taxpose_cli.plugins import Category

SURFACE_POINTS = 4096


def _instances(category: str):
    def instances(split: str) -> list[str]:
        from taxpose_ndf.objects import instance_ids

        return instance_ids(category, split)

    return instances


def _sampler(category: str):
    def sample_cloud(instance: str, rng: np.random.Generator) -> np.ndarray:
        import trimesh

        from taxpose_ndf.checks import START
        from taxpose_ndf.objects import make_instance

        vertices, faces, _, _ = make_instance(category, int(instance.rsplit("_", 1)[1]))
        scale = rng.uniform(*START[category][2])
        mesh = trimesh.Trimesh(vertices * scale, faces, process=False)
        points, _ = trimesh.sample.sample_surface(mesh, SURFACE_POINTS, seed=int(rng.integers(2**31)))
        return np.asarray(points)  # (SURFACE_POINTS, 3), metres

    return sample_cloud


_CLOUDS: dict = {}  # the rendered cloud of each single-instance category (the scene is static), per process


def _rendered(kind: str):
    def sample_cloud(instance: str, rng: np.random.Generator) -> np.ndarray:
        from taxpose_ndf.scene import Scene

        if kind not in _CLOUDS:
            scene = Scene("slab" if kind == "slab" else "rack", 320, 240)
            try:  # closed at once: an open PyBullet client would become other code's default client
                _CLOUDS[kind] = scene.capture()["gripper" if kind == "gripper" else "anchor"]  # (K, 3) world
            finally:
                scene.close()
        return _CLOUDS[kind]

    return sample_cloud


def categories() -> list[Category]:
    objects = [Category(c, f"procedural {c}s (mesh surface at the benchmark's scales)", _instances(c), _sampler(c))
               for c in ("mug", "bowl", "bottle")]
    single = [Category(k, f"the benchmark's {k} (the test-time instance, rendered)", lambda split, k=k: [k],
                       _rendered(k)) for k in ("rack", "slab", "gripper")]
    return objects + single
