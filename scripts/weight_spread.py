"""How spread out a model's weighted-SVD weights α are, on a dataset's validation samples.

    python scripts/weight_spread.py full=data/models/ndf_mug_place.pt nodisp=runs/abl_nodisp_place/model.pt \
        --data data/ndf/mug_place_val.h5 -o results/ablations/weight_spread.json

For each LABEL=MODEL it runs the model on the validation samples that `taxpose train --val` scores (the same
seeded poses, `train.val_samples` of them) and reports, for the action's and the anchor's weights:
- `effective_fraction`: (1 / Σ α²) / N, the share of the N points that carry the weight (1.0 when uniform);
- `top10_mass`: the weight on the 10 % of points weighted most (0.10 when uniform).

The weights enter the loss only through the weighted SVD's T̂, that is through L_disp: L_cons compares the flow
with a detached T̂ (as the authors' code does) and L_corr does not use T̂. So a model trained without L_disp
keeps its weight heads as initialised; their weights still move with the features they read, a little under
`l1_sigmoid` (the place models: near uniform), more under `softmax` at temperature 0.1 (the grasp models). This
script is how the ablation section checks that.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from taxpose_cli.checkpoint import build_model, load_checkpoint
from taxpose_cli.dataset import Dataset
from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.training import validation_batches


def spread(w: torch.Tensor) -> dict[str, float]:
    """(B, N) weights summing to 1 per row -> the two measures above, averaged over the rows."""
    n = w.shape[-1]
    effective = (1.0 / (w.double() ** 2).sum(-1)) / n
    top = w.double().sort(-1, descending=True).values[:, : max(1, n // 10)].sum(-1)
    return {"effective_fraction": float(effective.mean()), "top10_mass": float(top.mean())}


def measure(model_path: Path, demos: list) -> dict:
    model, cfg = build_model(load_checkpoint(model_path), model_path)
    batches = validation_batches(demos, cfg)
    w_a, w_b = [], []
    with torch.no_grad():
        for b in batches:
            goal = b.goal if bool((b.goal >= 0).any()) else None
            p = model(b.P_a, b.P_b, goal)
            w_a.append(p.w_a)
            w_b.append(p.w_b)
    return {"model": str(model_path), "samples": sum(len(w) for w in w_a), "weights": cfg.model.weights,
            "action": spread(torch.cat(w_a)), "anchor": spread(torch.cat(w_b))}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", metavar="LABEL=MODEL")
    ap.add_argument("--data", required=True, type=Path, help="validation dataset (.h5)")
    ap.add_argument("-o", "--output", required=True, type=Path)
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    try:
        demos = list(Dataset(args.data))
    except TaxposeError as err:
        raise SystemExit(f"error: {err}") from None
    out = {"data": str(args.data), "models": {}}
    for item in args.models:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"error: {item}: expected LABEL=MODEL")
        try:
            out["models"][label] = measure(Path(path), demos)
        except TaxposeError as err:
            raise SystemExit(f"error: {err}") from None
        m = out["models"][label]
        print(f"{label}: action {m['action']['effective_fraction']:.3f} effective, "
              f"{m['action']['top10_mass']:.3f} on the top 10 %; anchor {m['anchor']['effective_fraction']:.3f}, "
              f"{m['anchor']['top10_mass']:.3f}")
    with atomic_write(args.output) as tmp:
        tmp.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
