"""Stopping a training run on validation (``--until``, ``--patience``, ``--select``) and its LR schedule.

``--until`` takes a small expression over the validation metrics a run logs (the names in
``metrics.jsonl``): comparisons ``NAME <op> NUMBER`` (or ``NUMBER <op> NAME``) with ``<``, ``<=``, ``>``,
``>=``, joined by ``and`` / ``or`` and grouped with parentheses, e.g.
``val_rot_err_deg<=8 and val_trans_err_m<=0.03``. It is parsed with :mod:`ast` and only those nodes are
accepted: nothing is ever evaluated as Python.

The best validation so far ranks first by whether it meets ``--until`` (when given), then by the
``--select`` metric (lower is better; default the rotation error). ``--patience N`` stops after N
validations in a row that did not improve on the best. The state (best step and value, the counter) is
saved in every training checkpoint, so a resumed run takes the same decisions as an uninterrupted one.
"""

from __future__ import annotations

import ast
import math
import operator
from dataclasses import dataclass

from taxpose_cli.errors import TaxposeError

# the validation metrics of `taxpose train` (training.evaluate), without their "val_"/"fit_" prefix
METRIC_SUFFIXES = ("rot_err_deg", "trans_err_m", "rot_err_deg_median", "trans_err_m_median")
_OPS = {ast.Lt: ("<", operator.lt), ast.LtE: ("<=", operator.le), ast.Gt: (">", operator.gt),
        ast.GtE: (">=", operator.ge)}


def metric_names(prefix: str) -> tuple[str, ...]:
    """The validation metric names of a run: prefix "val" (with --val) or "fit" (without)."""
    return tuple(f"{prefix}_{s}" for s in METRIC_SUFFIXES)


@dataclass(frozen=True)
class Condition:
    """A parsed ``--until`` expression."""

    text: str
    tree: tuple  # ("and"|"or", [subtrees]) or ("cmp", name, op, number, name_on_left)

    @property
    def names(self) -> set[str]:
        def walk(t):
            if t[0] == "cmp":
                return {t[1]}
            return set().union(*(walk(s) for s in t[1]))
        return walk(self.tree)

    def __call__(self, metrics: dict) -> bool:
        def walk(t):
            if t[0] == "and":
                return all(walk(s) for s in t[1])
            if t[0] == "or":
                return any(walk(s) for s in t[1])
            _, name, op, number, left = t
            value = float(metrics[name])
            fn = _OPS[op][1]
            return fn(value, number) if left else fn(number, value)
        return walk(self.tree)


def parse_until(text: str, known: tuple[str, ...] | None = None, where: str = "--until") -> Condition:
    """Parse an ``--until`` expression; a syntax error or a name not in ``known`` is a TaxposeError."""
    try:
        node = ast.parse(text.strip(), mode="eval").body
    except SyntaxError:
        raise TaxposeError(where, f"{text!r} is not an expression like 'val_rot_err_deg<=8 and "
                                  f"val_trans_err_m<=0.03'") from None

    def number(n) -> float | None:
        if isinstance(n, ast.Constant) and isinstance(n.value, (int, float)) and not isinstance(n.value, bool):
            return float(n.value)
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, (ast.USub, ast.UAdd)):
            v = number(n.operand)
            return None if v is None else (-v if isinstance(n.op, ast.USub) else v)
        return None

    def build(n) -> tuple:
        if isinstance(n, ast.BoolOp):
            return ("and" if isinstance(n.op, ast.And) else "or", [build(v) for v in n.values])
        if isinstance(n, ast.Compare) and len(n.ops) == 1 and type(n.ops[0]) in _OPS:
            lhs, rhs = n.left, n.comparators[0]
            if isinstance(lhs, ast.Name) and number(rhs) is not None:
                name, value, left = lhs.id, number(rhs), True
            elif isinstance(rhs, ast.Name) and number(lhs) is not None:
                name, value, left = rhs.id, number(lhs), False
            else:
                raise TaxposeError(where, f"{ast.unparse(n)!r}: compare a metric name with a number")
            if not math.isfinite(value):
                raise TaxposeError(where, f"{ast.unparse(n)!r}: the number must be finite")
            if known is not None and name not in known:
                raise TaxposeError(where, f"unknown metric {name!r} (this run logs {', '.join(known)})")
            return ("cmp", name, type(n.ops[0]), value, left)
        raise TaxposeError(where, f"{ast.unparse(n)!r} is not allowed: use NAME <, <=, >, >= NUMBER, joined by "
                                  f"and / or")

    return Condition(text, build(node))


@dataclass
class StopState:
    """Best validation so far and the patience counter (saved in training checkpoints)."""

    select: str
    until: str | None = None
    best_step: int | None = None
    best_value: float = math.inf
    best_met: bool = False
    bad: int = 0  # validations since the last improvement

    def update(self, step: int, metrics: dict, condition: Condition | None) -> tuple[bool, bool]:
        """Record a validation; returns (improved, met)."""
        met = bool(condition(metrics)) if condition is not None else False
        value = float(metrics[self.select])
        better = self.best_step is None or (met, -value) > (self.best_met, -self.best_value)
        if better:
            self.best_step, self.best_value, self.best_met, self.bad = step, value, met, 0
        else:
            self.bad += 1
        return better, met

    def state_dict(self) -> dict:
        return {"select": self.select, "until": self.until, "best_step": self.best_step,
                "best_value": self.best_value, "best_met": self.best_met, "bad": self.bad}

    @classmethod
    def from_state(cls, state: dict) -> "StopState":
        return cls(select=state["select"], until=state.get("until"), best_step=state.get("best_step"),
                   best_value=float(state.get("best_value", math.inf)), best_met=bool(state.get("best_met")),
                   bad=int(state.get("bad", 0)))


def lr_at(step: int, cfg) -> float:
    """The learning rate of optimiser step ``step`` (1-based) under ``cfg`` (a TrainConfig).

    "constant": ``lr`` (after a linear warm-up from lr/steps over ``warmup_steps``, if any); "cosine": the
    warm-up, then a half cosine from ``lr`` down to ``min_lr`` at ``steps``; "onecycle": a half-cosine rise
    from lr/25 to ``lr`` over ``warmup_steps`` (30 % of ``steps`` when 0), then a half cosine down to
    ``min_lr``. A function of the step alone, so a resumed run continues the schedule exactly.
    """
    lr, total, warm = cfg.lr, cfg.steps, cfg.warmup_steps
    if cfg.lr_schedule == "onecycle":
        warm = warm or max(1, round(0.3 * total))
        if step <= warm:
            start = lr / 25.0
            return start + (lr - start) * 0.5 * (1 - math.cos(math.pi * step / warm))
    elif warm and step <= warm:
        return lr * step / warm
    if cfg.lr_schedule == "constant":
        return lr
    span = max(total - warm, 1)
    frac = min(max(step - warm, 0) / span, 1.0)
    return cfg.min_lr + (lr - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * frac))
