"""Checkpoints: written atomically, read only with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors and primitive values::

    format            int, taxpose_cli.CHECKPOINT_FORMAT
    taxpose_version   str
    kind              "taxpose-model"
    task              str, the task it was trained for ("" if none)
    goal_names        list[str], for goal-conditioned models
    config            the resolved Config as nested dicts
    model             the network's state_dict (float32; float16 or int8 in shipped files)
    quant             shipped int8 files only: {name: float32 scale per output row} of each int8 weight in
                      ``model``; the weight is ``q * scale[:, None, ...]`` (symmetric, per output channel)
    step              int, optimiser steps done
    optimizer         Adam state (training checkpoints only)
    sampler_states    per-process RNG states of the sample stream (training checkpoints only)
    stop              stopping state: select, until, best_step, best_value, best_met, bad (training
                      checkpoints of runs with --until or --patience)
    metrics           the last validation metrics
    elapsed_s         wall-clock seconds of training behind it, over resumes (absent in older files)
    best_step, stopped, last_step
                      model.pt of a run stopped on validation: the step of these (best) weights, why the
                      run ended ("until", "patience", "steps") and its last step
"""

from __future__ import annotations

import importlib.resources
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from taxpose_cli import CHECKPOINT_FORMAT, __version__
from taxpose_cli.errors import TaxposeError, atomic_write

KIND = "taxpose-model"
# what a training checkpoint holds beyond the model itself; a shipped file drops it
TRAINING_STATE = ("optimizer", "sampler_states", "stop")


def models_dir() -> Path:
    """Where shipped models live: ``$TAXPOSE_MODELS``, else the installed package ``taxpose_models``
    (``data/models/`` of a checkout; in a wheel install, ``site-packages/taxpose_models/``)."""
    env = os.environ.get("TAXPOSE_MODELS")
    if env:
        return Path(env)
    try:
        return Path(str(importlib.resources.files("taxpose_models")))
    except ModuleNotFoundError:  # not installed: a checkout run with PYTHONPATH alone
        return Path(__file__).resolve().parents[1] / "data" / "models"


def shipped_model(task: str) -> Path:
    """The shipped model of a task: ``ndf.mug_place`` → ``<models_dir>/ndf_mug_place.pt``."""
    return models_dir() / (task.replace(".", "_") + ".pt")


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any], kind: str = KIND) -> Path:
    """Write ``payload`` (plus format/version/kind keys) to ``path`` atomically."""
    data = {"format": CHECKPOINT_FORMAT, "taxpose_version": __version__, "kind": kind, **payload}
    with atomic_write(path) as tmp:
        torch.save(data, tmp)
    return Path(path)


def load_checkpoint(path: str | os.PathLike, task: str | None = None, kind: str = KIND) -> dict[str, Any]:
    """Read and check a checkpoint; every problem is a TaxposeError naming the file.

    ``task``: if given, a checkpoint trained for another task is refused. ``kind``: a model
    (``taxpose-model``) or a pretrained embedding (``taxpose-embedding``).
    """
    path = Path(path)
    if not path.exists():
        raise TaxposeError(path, "no such checkpoint")
    if path.is_dir():
        raise TaxposeError(path, "is a directory, not a checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols
            data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "global" in str(err).lower():  # the safe unpickler met a reference to a callable
            raise TaxposeError(path, "refused: this file would run code when unpickled "
                                     "(only plain tensors and values are accepted)") from None
        raise TaxposeError(path, "corrupted or not a torch checkpoint (unpickling failed)") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise TaxposeError(path, f"corrupted or not a checkpoint ({first})") from None
    if not isinstance(data, dict) or data.get("kind") != kind:
        found = data.get("kind") if isinstance(data, dict) else None
        raise TaxposeError(path, f"not a {kind} checkpoint" + (f" (it is a {found})" if found else ""))
    if data.get("format") != CHECKPOINT_FORMAT:
        raise TaxposeError(path, f"checkpoint format {data.get('format')} (taxpose {data.get('taxpose_version')}); "
                                 f"this taxpose reads format {CHECKPOINT_FORMAT}")
    for key in ("config", "model", "step"):
        if key not in data:
            raise TaxposeError(path, f"checkpoint lacks '{key}'")
    if task is not None and data.get("task") and data["task"] != task:
        raise TaxposeError(path, f"checkpoint is for task {data['task']!r}, not {task!r}")
    return data


WEIGHT_FORMATS = ("float32", "float16", "int8")
# int8 applies to the weight matrices of the cross-object Transformer's linear layers (state-dict names with
# ".cross.": its projections and feed-forward layers, 89 % of a TAX-Pose model's weights); the rest (the DGCNN,
# the heads, biases and norms) is stored as float16. Quantizing the DGCNN's convolutions too saves 1.6 MiB more
# but moved the shipped mug place model's predictions by up to 1.9 cm (the Transformer's alone: 1.3 mm)
INT8_PART = ".cross."


def int8_weight(name: str, value: torch.Tensor) -> bool:
    """Whether ``export --weights int8`` stores this state-dict entry as int8."""
    return INT8_PART in name and value.is_floating_point() and value.dim() >= 2


def quantize_int8(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric per-output-channel int8 of a weight (rows = dim 0): (q int8, scale float32 per row)."""
    w = w.float()
    scale = w.reshape(len(w), -1).abs().amax(1).clamp_min(1e-12) / 127.0
    q = torch.round(w / scale.view(-1, *([1] * (w.dim() - 1)))).clamp(-127, 127).to(torch.int8)
    return q, scale


def dequantize(q: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """The float32 weight of :func:`quantize_int8`'s pair."""
    return q.float() * scale.float().view(-1, *([1] * (q.dim() - 1)))


def export_model(src: str | os.PathLike, dst: str | os.PathLike, weights: str = "float16") -> dict[str, Any]:
    """Write a model checkpoint for shipping: no training state, weights as ``float32``, ``float16`` or
    ``int8`` (the Transformer's weight matrices, :func:`int8_weight`, in symmetric per-output-channel int8,
    the rest float16: 0.28 of float32's size for the NDF models).

    Loading casts the weights back to float32 (``build_model``), so a shipped file predicts as its
    source up to the rounding of its weights. Returns the written payload.
    """
    if weights not in WEIGHT_FORMATS:
        raise TaxposeError(dst, f"unknown weight format {weights!r} (one of {', '.join(WEIGHT_FORMATS)})")
    data = load_checkpoint(src)
    payload = {k: v for k, v in data.items()
               if k not in TRAINING_STATE + ("format", "taxpose_version", "kind", "quant")}
    state = model_state(data, src)
    if weights == "float32":
        payload["model"] = state
    else:  # float16, and int8 for the weights int8_weight names (their scales under "quant")
        payload["model"], quant = {}, {}
        for k, v in state.items():
            if weights == "int8" and int8_weight(k, v):
                payload["model"][k], quant[k] = quantize_int8(v)
            else:
                payload["model"][k] = v.half() if v.is_floating_point() else v
        if quant:
            payload["quant"] = quant
    save_checkpoint(dst, payload)
    return payload


def model_state(data: dict[str, Any], path: str | os.PathLike = "checkpoint") -> dict[str, torch.Tensor]:
    """A loaded checkpoint's weights in float32 (int8 ones dequantized with their ``quant`` scales)."""
    quant = data.get("quant") or {}
    state = {}
    for k, v in data["model"].items():
        if k in quant:
            if v.dtype != torch.int8:
                raise TaxposeError(path, f"weight {k} has a quantization scale but is {v.dtype}, not int8")
            state[k] = dequantize(v, quant[k])
        else:
            state[k] = v.float() if v.is_floating_point() else v
    return state


def build_model(data: dict[str, Any], path: str | os.PathLike = "checkpoint"):
    """The network of a loaded checkpoint (TAX-Pose or Goal Flow), in float32 and eval mode, and its Config."""
    from taxpose_cli.config import from_dict
    from taxpose_cli.model import build_network

    cfg = from_dict(data["config"], str(path))
    model = build_network(cfg)
    state = model_state(data, path)
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise TaxposeError(path, f"weights do not fit the model in its config ({str(err).splitlines()[0]})") from None
    return model.eval(), cfg
