"""Declared angle columns as (sin, cos) pairs, for the filters that learn from a dataset.

An angle in radians is periodic: theta and theta + 2 pi are the same orientation, and a
recording may store it wrapped (a jump at +-pi) or unwrapped (growing without bound).
Normalised like any other column, its period would become an arbitrary number in normalised
units and its jumps would stay for the networks to learn. So the filters that learn from a file
(``compare --data``, ``train --data``, the soft-robot experiments on a file) filter a state in
which every column declared in ``state_angles`` is replaced by its sine, in place, and its
cosine is appended after the last column. The pair is continuous whatever the wrapping, and the
same for theta and theta + 2 pi (the layout of :func:`filterkit.circular.embed_angles`).

The pair keeps mean 0 and standard deviation 1 in the normalisation (:meth:`AngleEmbedding.
fix_stats`): scaled by the data's own spread, sine and cosine would weigh the directions of an
error differently. Then the squared error of an estimate ``(s, c) = (sin a, cos a)`` against the
truth theta is the chordal distance ``2 - 2 cos(a - theta) = 4 sin^2(d / 2)``, with d the
wrapped difference: every learned filter's mean-square loss wraps the angle (and is about d^2
for small errors). Estimates map back to one angle per column by ``atan2(s, c)`` (for an
ensemble or particle mean, the circular mean), covariances by the Jacobian of ``atan2`` at the
mean; scores then wrap the angle error (:func:`~filterkit.data.layout_errors`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import check_indices, check_positive_int
from ..circular import angles_from_pairs, embed_angles
from .dataset import Dataset
from .format import SequenceRecord
from .normalization import FeatureStats, NormalizationStats
from .state_layout import StateLayout


@dataclass(frozen=True)
class AngleEmbedding:
    """The map between a state ``[..., D]`` with ``angles`` (column indices, radians) and the
    embedded state ``[..., D + len(angles)]``: angle column i holds sin, column ``D + j`` the
    cosine of the j-th angle; every other column stays where it is (so position and quaternion
    indices are the same in both). With no angles both directions are the identity."""

    state_dim: int
    angles: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        check_positive_int("state_dim", self.state_dim)
        object.__setattr__(self, "angles", check_indices("angles", self.angles, self.state_dim))

    @classmethod
    def from_layout(cls, layout: StateLayout) -> AngleEmbedding:
        """The embedding of the angles a file declares (``state_angles``)."""
        return cls(len(layout.names), tuple(layout.angles))

    @property
    def embedded_dim(self) -> int:
        """D plus one column per angle."""
        return self.state_dim + len(self.angles)

    @property
    def cosine_columns(self) -> tuple[int, ...]:
        """The appended columns: the cosine of each angle, in the order of :attr:`angles`."""
        return tuple(range(self.state_dim, self.embedded_dim))

    def embed(self, states: np.ndarray) -> np.ndarray:
        """``states`` [..., D] (numpy, radians in the angle columns) -> [..., D + k]."""
        if not self.angles:
            return states
        self._check_last("states", states.shape, self.state_dim)
        return embed_angles(torch.from_numpy(np.asarray(states)), self.angles).numpy()

    def restore(self, embedded: Tensor) -> Tensor:
        """``embedded`` [..., D + k] -> states [..., D], each angle ``atan2(sin, cos)`` in [-pi, pi]."""
        if not self.angles:
            return embedded
        self._check_last("embedded", embedded.shape, self.embedded_dim)
        return angles_from_pairs(embedded, self.angles, self.state_dim)

    def jacobian(self, embedded: Tensor) -> Tensor:
        """``d restore / d embedded`` [..., D, D + k] at ``embedded`` [..., D + k].

        ``d atan2(s, c) / ds = c / (s^2 + c^2)`` and ``/ dc = -s / (s^2 + c^2)``; every other
        column maps to itself.
        """
        self._check_last("embedded", embedded.shape, self.embedded_dim)
        eye = torch.eye(self.state_dim, self.embedded_dim, dtype=embedded.dtype)
        jac = eye.to(embedded.device).expand(*embedded.shape[:-1], -1, -1).clone()
        for i, k in zip(self.angles, self.cosine_columns):
            s, c = embedded[..., i], embedded[..., k]
            radius2 = s.square() + c.square()
            jac[..., i, i] = c / radius2
            jac[..., i, k] = -s / radius2
        return jac

    def restore_covariance(self, embedded: Tensor, covariance: Tensor) -> Tensor:
        """``covariance`` [..., D + k, D + k] of a belief with mean ``embedded`` as the
        covariance [..., D, D] of the restored state, linearised at the mean: ``J C J^T``."""
        if not self.angles:
            return covariance
        jac = self.jacobian(embedded)
        return jac @ covariance @ jac.transpose(-1, -2)

    def embed_dataset(self, dataset: Dataset) -> Dataset:
        """``dataset`` with every state embedded, its metadata naming the new columns
        (``sin(<name>)`` in place, ``cos(<name>)`` appended, unit ``1``, no declared angles)."""
        if not self.angles:
            return dataset
        meta = dataset.metadata
        if len(meta.state_names) != self.state_dim:
            raise ValueError(
                f"dataset: expected {self.state_dim} state columns, got {len(meta.state_names)}"
            )
        names = list(meta.state_names)
        units = None if meta.state_units is None else list(meta.state_units)
        for i in self.angles:
            names.append(f"cos({meta.state_names[i]})")
            names[i] = f"sin({meta.state_names[i]})"
            if units is not None:
                units[i] = "1"
                units.append("1")
        metadata = replace(
            meta,
            state_names=tuple(names),
            state_units=None if units is None else tuple(units),
            state_angles=None,
        )
        records = [
            SequenceRecord(
                state=self.embed(record.state),
                action=record.action,
                obs=record.obs,
                mask=record.mask,
            )
            for record in dataset.records
        ]
        return Dataset(metadata, records)

    def fix_stats(self, stats: NormalizationStats) -> NormalizationStats:
        """``stats`` with mean 0 and std 1 on the (sin, cos) columns of ``'state'``, so that the
        mean-square loss of a pair is the chordal distance between the angles (module docs)."""
        if not self.angles or "state" not in stats.stats:
            return stats
        state = stats.stats["state"]
        columns = [*self.angles, *self.cosine_columns]
        mean, std = state.mean.copy(), state.std.copy()
        mean[columns], std[columns] = 0.0, 1.0
        return NormalizationStats({**stats.stats, "state": FeatureStats(mean, std, state.kind)})

    def to_dict(self) -> dict[str, Any]:
        """A JSON record (saved with a checkpoint trained on an embedded state)."""
        return {"state_dim": self.state_dim, "angles": list(self.angles)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AngleEmbedding:
        """The inverse of :meth:`to_dict`."""
        return cls(int(data["state_dim"]), tuple(int(i) for i in data["angles"]))

    @staticmethod
    def _check_last(name: str, shape: tuple[int, ...], size: int) -> None:
        if len(shape) < 1 or shape[-1] != size:
            raise ValueError(f"{name}: expected [..., {size}], got {list(shape)}")
