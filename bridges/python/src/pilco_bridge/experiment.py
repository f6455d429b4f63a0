"""What a plant reads of an experiment file, and the cost it computes.

``lab`` asks a plant program ``<program> resolve --experiment <file>``
before a run (docs/protocol.md §7). :func:`load_view` reads the sections a
plant needs (``[plant]``, ``[protocol]``, ``[task]``, ``[cost]``) and
:class:`FieldError` names the field an experiment must fix.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence


class FieldError(ValueError):
    """An experiment field that does not fit the plant; printed as lab shows it."""

    def __init__(self, field_name: str, reason: str):
        super().__init__(f"experiment field `{field_name}`: {reason}")
        self.field = field_name
        self.reason = reason


def _vector(name: str, v: Any, n: Optional[int] = None) -> list[float]:
    if not isinstance(v, list) or not v:
        raise FieldError(name, "must be a non-empty list of numbers")
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError):
        raise FieldError(name, "must be a list of numbers") from None
    if n is not None and len(out) != n:
        raise FieldError(name, f"has {len(out)} entries, expected {n} (one per state dimension)")
    for i, x in enumerate(out):
        if not math.isfinite(x):
            raise FieldError(f"{name}[{i}]", "is not finite")
    return out


@dataclass
class Cost:
    """The experiment's ``[cost]``: a sum of saturating costs (protocol.md §4, RolloutMsg)."""

    target: list[float]
    weights: list[list[float]]  # one diagonal per term
    wrap_angles: list[int] = field(default_factory=list)

    @classmethod
    def from_table(cls, table: dict, state_dim: Optional[int] = None) -> "Cost":
        target = _vector("cost.target", table.get("target"), state_dim)
        d = len(target)
        w = table.get("weights")
        if isinstance(w, list) and w and all(isinstance(r, list) for r in w):
            terms = [_vector(f"cost.weights[{k}]", r, d) for k, r in enumerate(w)]
        else:
            terms = [_vector("cost.weights", w, d)]
        for k, term in enumerate(terms):
            for i, x in enumerate(term):
                if x < 0:
                    raise FieldError(f"cost.weights[{k}][{i}]" if len(terms) > 1 else f"cost.weights[{i}]",
                                     "is negative")
        wrap = table.get("wrap_angles", [])
        if not isinstance(wrap, list) or any(not isinstance(a, int) or not 0 <= a < d for a in wrap):
            raise FieldError("cost.wrap_angles", f"must list state dimensions in 0..{d}")
        if len(set(wrap)) != len(wrap):
            raise FieldError("cost.wrap_angles", "lists a dimension twice")
        return cls(target, terms, list(wrap))

    def to_table(self) -> dict:
        weights: Any = self.weights[0] if len(self.weights) == 1 else self.weights
        table: dict = {"target": self.target, "weights": weights}
        if self.wrap_angles:
            table["wrap_angles"] = self.wrap_angles
        return table

    def __call__(self, x: Sequence[float]) -> float:
        """``c(x) = Σ_k 1 − exp(−½ Σ_i w_k[i] e_i²)``, angle errors as chords."""
        sq = []
        for i, (xi, gi) in enumerate(zip(x, self.target)):
            if i in self.wrap_angles:
                sq.append(4.0 * math.sin((xi - gi) / 2.0) ** 2)
            else:
                sq.append((xi - gi) ** 2)
        return math.fsum(-math.expm1(-0.5 * math.fsum(w * e for w, e in zip(term, sq)))
                         for term in self.weights)


@dataclass
class PlantView:
    """The sections of an experiment a plant reads."""

    settings: dict  # [plant] without `binary`
    binary: str
    horizon: int
    random_horizon: int
    action_max: list[float]
    start_mean: list[float]
    start_std: list[float]
    success: Optional[dict]
    cost: Cost

    @property
    def state_dim(self) -> int:
        return len(self.start_mean)

    @property
    def action_dim(self) -> int:
        return len(self.action_max)


def load_view(path: Path) -> PlantView:
    """Reads and checks the plant's sections of the experiment at ``path``."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise FieldError("<file>", f"cannot read {path}: {e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise FieldError("<file>", f"{path} is not TOML: {e}") from None
    return view_of(doc)


def view_of(doc: dict) -> PlantView:
    plant = dict(doc.get("plant") or {})
    binary = plant.pop("binary", None)
    if not isinstance(binary, str) or not binary:
        raise FieldError("plant.binary", "missing: the plant's program")
    protocol = doc.get("protocol") or {}
    task = doc.get("task") or {}
    horizon = protocol.get("horizon")
    if not isinstance(horizon, int) or not 1 <= horizon <= 1_000_000:
        raise FieldError("protocol.horizon", "must be an integer in 1..=1000000")
    random_horizon = protocol.get("random_horizon", horizon)
    if not isinstance(random_horizon, int) or not 1 <= random_horizon <= 1_000_000:
        raise FieldError("protocol.random_horizon", "must be an integer in 1..=1000000")
    action_max = _vector("task.action_max", task.get("action_max"))
    if any(a <= 0 for a in action_max):
        raise FieldError("task.action_max", "bounds must be positive")
    start_mean = _vector("task.start_mean", task.get("start_mean"))
    start_std = _vector("task.start_std", task.get("start_std"), len(start_mean))
    if any(s < 0 for s in start_std):
        raise FieldError("task.start_std", "must be non-negative")
    cost = Cost.from_table(doc.get("cost") or {}, len(start_mean))
    return PlantView(plant, binary, horizon, random_horizon, action_max, start_mean, start_std,
                     task.get("success"), cost)
