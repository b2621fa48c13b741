"""What a training run needs from its surroundings, shared by `taxpose train` and `taxpose pretrain`: the device
and precision resolved from the user's choice and the hardware, the metrics log (metrics.jsonl and
TensorBoard) and its reader. Both loops import it; neither imports the other for it. torch
is imported only where it is needed, so the metrics reader (curves, time_to_bar) stays light.
"""

from __future__ import annotations

import json
from pathlib import Path

from taxpose_cli.errors import TaxposeError, atomic_write


def resolve_device(name: str) -> "torch.device":  # noqa: F821  (torch is imported where it is needed)
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TaxposeError("--device", "cuda was asked for but no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise TaxposeError("--device", f"{name!r}; expected auto, cpu or cuda")
    return torch.device(name)


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(name: str, device: "torch.device") -> str:  # noqa: F821
    """"auto" -> bf16 where the hardware has fast bf16 (AMX/AVX512-BF16 CPUs, Ampere+ GPUs), else fp32."""
    if name == "auto":
        if device.type == "cuda":
            import torch

            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if cpu_has_bf16() else "fp32"
    if name not in ("fp32", "bf16"):
        raise TaxposeError("--precision", f"{name!r}; expected auto, fp32 or bf16")
    return name


class MetricsLog:
    """metrics.jsonl (append; after a resume, lines past the checkpoint's step are dropped) + TensorBoard."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.exists():
            kept = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= resume_step]
            with atomic_write(path) as tmp:
                tmp.write_text("".join(ln + "\n" for ln in kept))
        elif path.exists():
            path.unlink()
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tensorboard"))
        except Exception:  # tensorboard not installed: JSONL only
            self.tb = None

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: Path) -> list[dict]:
    """The records of a metrics.jsonl (what :class:`MetricsLog` writes), in file order; a missing file or a line
    that is not JSON is a TaxposeError naming it."""
    if not path.is_file():
        raise TaxposeError(path, "no such metrics file (is it a `taxpose train` run directory?)")
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            raise TaxposeError(path, f"line {n} is not JSON") from None
    return records
