"""Making a demo dataset: shards, worker processes, resume, and the per-demo seeds.

Demo ``i`` (``0 <= i < n``) belongs to shard ``i % N``; a shard's demos are made in index order and appended
with :class:`taxpose_cli.dataset.DatasetWriter`, so a killed run resumes after its last finished demo.
Results do not depend on the number of workers: each demo rebuilds its scene from its own seed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from taxpose_ndf.demos import ANCHOR, GRIPPER_VIEWS, MAX_ATTEMPTS, demo_seed, make_demo

_state: dict = {}  # per process: scene and library


def parse_shard(text: str) -> tuple[int, int]:
    from taxpose_cli.dataset import parse_shard as core_parse_shard

    return core_parse_shard(text)


def _init(category: str, objects: str | None, width: int, height: int) -> None:
    import torch

    from taxpose_ndf.objects import ObjectLibrary
    from taxpose_ndf.scene import Scene

    torch.set_num_threads(1)
    _state.update(scene=Scene(ANCHOR[category], width, height), library=ObjectLibrary(category, objects))


def _make(job: tuple[int, int, str, str, str]):
    """Demo ``index``: the first attempt whose demo passes its check (demo, attempts, last reason)."""
    index, seed, phase, split, gripper_view = job
    why = ""
    for attempt in range(MAX_ATTEMPTS):
        demo, why = make_demo(_state["scene"], _state["library"], phase, demo_seed(seed, index, attempt), split,
                               gripper_view)
        if demo is not None:
            return index, demo, attempt + 1, why
    return index, None, MAX_ATTEMPTS, why


def generate_dataset(category: str, phase: str, n: int, out: Path, *, split: str = "train", seed: int = 0,
                     workers: int = 1, shard: str = "0/1", objects: Path | None = None, width: int = 640,
                     height: int = 480, resume: bool = True, gripper_view: str = "parked",
                     progress: Callable[[int, int, int], None] | None = None) -> dict:
    """Write the demos of one shard to ``out``; returns a summary. ``progress(done, total, attempts)``."""
    import time

    from taxpose_cli.dataset import DatasetWriter
    from taxpose_cli.errors import TaxposeError
    from taxpose_ndf.objects import FAMILY_VERSION, SPLIT_NAMES, ObjectLibrary

    if phase not in ("grasp", "place"):
        raise TaxposeError("--phase", f"{phase!r}; expected grasp or place")
    if split not in SPLIT_NAMES:
        raise TaxposeError("--split", f"{split!r}; expected {', '.join(SPLIT_NAMES)}")
    if gripper_view not in GRIPPER_VIEWS:
        raise TaxposeError("--gripper-view", f"{gripper_view!r}; expected one of {', '.join(GRIPPER_VIEWS)}")
    if n < 1:
        raise TaxposeError("-n", f"{n}; expected at least one demo")
    if workers < 1:
        raise TaxposeError("--workers", f"{workers}; expected at least 1")
    shard_i, shard_n = parse_shard(shard)
    ObjectLibrary(category, objects).ids(split)  # fail early on a bad --object / --objects / split
    indices = [i for i in range(n) if i % shard_n == shard_i]
    settings = {"object": category, "phase": phase, "split": split, "n": n, "shard": f"{shard_i}/{shard_n}",
                "objects": str(objects) if objects else FAMILY_VERSION,
                "camera": [width, height]}
    if phase == "grasp":
        settings["gripper_view"] = gripper_view
    if not indices:
        raise TaxposeError("--shard", f"shard {shard} of {n} demos is empty")
    writer = DatasetWriter(out, task=f"ndf.{category}_{phase}", phase=split, generator=settings, seed=seed,
                           resume=resume)
    done = len(writer)
    todo = indices[done:]
    jobs = [(i, seed, phase, split, gripper_view) for i in todo]
    args = (category, None if objects is None else str(objects), width, height)
    attempts, t0 = 0, time.perf_counter()
    if progress:
        progress(done, len(indices), 0)
    with writer:
        if workers == 1 or len(jobs) <= 1:
            _init(*args)
            results = map(_make, jobs)
            pool = None
        else:
            import multiprocessing as mp

            pool = mp.get_context("spawn").Pool(min(workers, len(jobs)), _init, args)
            results = pool.imap(_make, jobs)
        try:
            for index, demo, tries, why in results:
                attempts += tries
                if demo is None:
                    raise TaxposeError(out, f"demo {index}: no demo passed its check in {MAX_ATTEMPTS} attempts "
                                            f"(last: {why}); the demos before it are kept in the partial file")
                writer.append(demo)
                if progress:
                    progress(len(writer), len(indices), attempts)
        finally:
            if pool is not None:
                pool.terminate()
            elif "scene" in _state:
                _state.pop("scene").close()
    elapsed = time.perf_counter() - t0
    return {"path": str(out), "task": f"ndf.{category}_{phase}", "demos": len(indices), "made": len(jobs),
            "resumed_from": done, "attempts": attempts, "seconds": elapsed,
            "seconds_per_demo": elapsed / max(1, len(jobs))}
