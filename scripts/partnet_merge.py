"""Merge per-goal `taxpose eval partnet` results measured apart into one Table 9 result.

    python scripts/partnet_merge.py in=results/partnet_in.json on=results/partnet_on.json \
        left=results/partnet_left.json right=results/partnet_right.json -o results/partnet_per_goal_128min.json

Each GOAL=FILE takes that goal's per-pair records from FILE; the records are aggregated as `taxpose eval
partnet` does (taxpose_partnet.evaluate.aggregate). Every file must score the same test pairs (the same data
file, the same pair at each index), and each goal comes from one file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_partnet.evaluate import aggregate

FIELDS = {"results", "data", "seed", "metrics", "averaging"}  # what the merge reads of each file


def merge(sources: dict[str, Path]) -> dict:
    loaded = {}
    for goal, f in sources.items():
        try:
            loaded[goal] = json.loads(Path(f).read_text())
            missing = FIELDS - loaded[goal].keys() if isinstance(loaded[goal], dict) else FIELDS
            if missing:
                raise ValueError(f"no {', '.join(sorted(missing))} field")
        except (OSError, ValueError) as err:
            raise SystemExit(f"error: {f}: not a `taxpose eval partnet` result ({err})") from None
    for field in ("data", "seed"):  # the same pairs, scored with the same evaluation seed
        values = {str(r[field]) for r in loaded.values()}
        if len(values) != 1:
            raise SystemExit(f"error: the files differ in {field}: {', '.join(sorted(values))}")
    records, pair_at = [], {}
    for goal, res in loaded.items():
        mine = [r for r in res["results"] if r["goal"] == goal]
        if not mine:
            raise SystemExit(f"error: {sources[goal]}: no pair of the goal {goal!r}")
        for r in res["results"]:  # every file's pairs, not only the goal's, must agree where they overlap
            key = (r["anchor_id"], r["action_id"], r["goal"])
            if pair_at.setdefault(r["index"], key) != key:
                raise SystemExit(f"error: {sources[goal]}: pair {r['index']} is not the other files' pair")
        records += mine
    records.sort(key=lambda r: r["index"])
    first = next(iter(loaded.values()))
    return {"method": "taxpose per goal", "merged_from": {g: str(f) for g, f in sources.items()},
            "seed": first["seed"], "data": first["data"], "pairs": len(records), "metrics": first["metrics"],
            "averaging": first["averaging"], **aggregate(records), "results": records}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sources", nargs="+", metavar="GOAL=FILE")
    ap.add_argument("-o", "--out", type=Path, required=True)
    args = ap.parse_args(argv)
    sources = {}
    for s in args.sources:
        goal, sep, file = s.partition("=")
        if not sep or goal in sources:
            raise SystemExit(f"error: {s!r}: expected GOAL=FILE, each goal once")
        sources[goal] = Path(file)
    out = merge(sources)
    try:
        with atomic_write(args.out) as tmp:
            tmp.write_text(json.dumps(out, indent=1))
    except TaxposeError as err:
        raise SystemExit(f"error: {err}") from None
    print(f"{args.out}: {out['pairs']} pairs, average {out['average']['rot_err_deg']:.2f}° / "
          f"{out['average']['trans_err_m']:.3f} m")


if __name__ == "__main__":
    main()
