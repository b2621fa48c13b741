"""Object categories of the NDF plugin for embedding pretraining (``taxpose pretrain --category mug``).

A category's cloud is sampled from an instance's procedural mesh surface at a random trial scale (the
benchmark's scale range), in the upright frame: the 4 cameras of the benchmark see most of an object, so
the full surface stands in for a rendering. Instances are the procedural train/test splits.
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


def categories() -> list[Category]:
    return [Category(c, f"procedural {c}s (mesh surface at the benchmark's scales)", _instances(c), _sampler(c))
            for c in ("mug", "bowl", "bottle")]
