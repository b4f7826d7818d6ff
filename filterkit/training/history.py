"""What a training run records: :class:`TrainHistory`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

STOP_REASONS = ("max_steps", "max_seconds", "early_stopping", "paused")


def _json_float(value: float) -> float | None:
    # JSON has no NaN or infinity; None stands for a non-finite value (a diverged validation loss).
    return value if math.isfinite(value) else None


def _from_json_float(value: float | None) -> float:
    return math.nan if value is None else float(value)


@dataclass
class TrainHistory:
    """Per-step and per-validation records of a run, continued across resumed sessions.

    Per optimiser step (lists of equal length): ``step`` (1-based count after the step), ``loss``
    (training loss, averaged over processes), ``lr`` (the rate the step used), ``grad_norm``
    (global gradient norm before clipping), ``time`` (wall-clock seconds since the run began) and
    ``stage`` (curriculum stage index; ``len(curriculum)`` after the last stage).
    Per validation: ``val_step`` and ``val_loss``. ``best_step`` / ``best_val_loss`` locate the
    best validation loss (None without validation) and ``stopped`` says why training ended: one of
    'max_steps', 'max_seconds', 'early_stopping', 'paused' (``stop_after`` reached; resumable),
    or None while running.
    """

    step: list[int] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    grad_norm: list[float] = field(default_factory=list)
    time: list[float] = field(default_factory=list)
    stage: list[int] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_step: int | None = None
    best_val_loss: float | None = None
    stopped: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (non-finite floats become None)."""
        data: dict[str, Any] = {}
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name in ("loss", "lr", "grad_norm", "time", "val_loss"):
                value = [_json_float(v) for v in value]
            elif item.name == "best_val_loss" and value is not None:
                value = _json_float(value)
            else:
                value = list(value) if isinstance(value, list) else value
            data[item.name] = value
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainHistory:
        """The inverse of :meth:`to_dict`."""
        history = cls()
        for item in fields(cls):
            value = data.get(item.name, getattr(history, item.name))
            if item.name in ("loss", "lr", "grad_norm", "time", "val_loss"):
                value = [_from_json_float(v) for v in value]
            elif isinstance(value, list):
                value = list(value)
            setattr(history, item.name, value)
        return history
