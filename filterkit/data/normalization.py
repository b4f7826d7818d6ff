"""Per-feature normalisation statistics, computed on training sequences and saved with a model.

Statistics are keyed like the file: ``"state"``, ``"action"`` and ``"obs/<modality>"``. Vectors
get a mean and standard deviation per column; images per channel (or one pair for all pixels),
acting on the channel axis of a channels-first tensor ``[..., C, H, W]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import check_choice
from ..result import FilterResult
from ..sequences import Sequences
from .dataset import Dataset, resolve_records
from .format import SequenceRecord, kind_of

STATS_FORMAT = 1


@dataclass(frozen=True, eq=False)  # arrays have no single truth value; compare to_dict() instead
class FeatureStats:
    """Mean and standard deviation [F] of one array; ``kind`` 'vector' (last axis) or 'image' (axis -3)."""

    mean: np.ndarray
    std: np.ndarray
    kind: str = "vector"

    def _shaped(self, value: Tensor) -> tuple[Tensor, Tensor]:
        # Integer inputs (uint8 images) are normalised into the default float dtype, not truncated.
        dtype = value.dtype if value.is_floating_point() else torch.get_default_dtype()
        mean = torch.as_tensor(self.mean, dtype=dtype, device=value.device)
        std = torch.as_tensor(self.std, dtype=dtype, device=value.device)
        if self.kind == "image":
            return mean.reshape(-1, 1, 1), std.reshape(-1, 1, 1)
        return mean, std


class _Moments:
    """Running count, mean and sum of squared deviations per feature (merged per chunk, in float64).

    Merging centred chunks avoids the cancellation of sum-of-squares formulas when features have
    large offsets (positions in metres far from the origin, say).
    """

    def __init__(self) -> None:
        self.count = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None

    def add(self, rows: np.ndarray) -> None:
        """Add samples ``rows`` [N, F]."""
        n = rows.shape[0]
        if n == 0:
            return
        rows = rows.astype(np.float64)
        mean = rows.mean(axis=0)
        m2 = ((rows - mean) ** 2).sum(axis=0)
        if self.mean is None or self.m2 is None:
            self.count, self.mean, self.m2 = n, mean, m2
            return
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total

    def stats(self, key: str, kind: str, min_std: float) -> FeatureStats:
        if self.mean is None or self.m2 is None:
            raise ValueError(
                f"{key}: expected at least one present (unmasked) step in the sequences, got none"
            )
        std = np.sqrt(self.m2 / self.count)
        # A constant feature would divide by ~0; leave it unscaled (its centred value is 0 anyway).
        return FeatureStats(self.mean, np.where(std < min_std, 1.0, std), kind)


def _rows(obs: np.ndarray, images: str) -> np.ndarray:
    """An observation [T', ...] as samples [N, F]: vector columns, image channels, or one scalar."""
    if obs.ndim == 2:
        return obs
    if images == "scalar":
        return obs.reshape(-1, 1)
    return obs.reshape(-1, obs.shape[-1] if obs.ndim == 4 else 1)


@dataclass(frozen=True, eq=False)  # arrays have no single truth value; compare to_dict() instead
class NormalizationStats:
    """Statistics per key (``"state"``, ``"action"``, ``"obs/<m>"``): ``x_norm = (x - mean) / std``."""

    stats: dict[str, FeatureStats]

    @classmethod
    def compute(
        cls,
        source: Dataset | Sequence[SequenceRecord],
        indices: Sequence[int] | None = None,
        *,
        images: str = "channel",
        min_std: float = 1e-6,
    ) -> NormalizationStats:
        """Statistics over the sequences ``indices`` of ``source`` (all if None).

        Pass the training indices only, so that validation and test data do not leak into the
        model's inputs. Observations count only at steps where their mask is true. ``images`` is
        ``"channel"`` (a mean/std per channel) or ``"scalar"`` (one over all pixels and channels).
        Standard deviations below ``min_std`` are replaced by 1.
        """
        check_choice("images", images, ("channel", "scalar"))
        records, modalities = resolve_records(source)
        chosen = records if indices is None else [records[i] for i in indices]
        if not chosen:
            raise ValueError("indices: expected at least one sequence, got none")
        moments: dict[str, _Moments] = {"state": _Moments()}
        if chosen[0].action is not None:
            moments["action"] = _Moments()
        moments.update({f"obs/{m}": _Moments() for m in modalities})
        for record in chosen:
            moments["state"].add(record.state)
            if record.action is not None:
                moments["action"].add(record.action)
            for m in modalities:
                obs = record.obs[m] if m not in record.mask else record.obs[m][record.mask[m]]
                moments[f"obs/{m}"].add(_rows(obs, images))
        kinds = {f"obs/{m}": kind_of(chosen[0].obs[m]) or "vector" for m in modalities}
        return cls(
            {key: acc.stats(key, kinds.get(key, "vector"), min_std) for key, acc in moments.items()}
        )

    def normalize(self, key: str, value: Tensor) -> Tensor:
        """``(value - mean) / std`` for ``value`` [..., F] (vectors) or [..., C, H, W] (images)."""
        mean, std = self._get(key)._shaped(value)
        return (value - mean) / std

    def denormalize(self, key: str, value: Tensor) -> Tensor:
        """The inverse of :meth:`normalize`: ``value * std + mean``."""
        mean, std = self._get(key)._shaped(value)
        return value * std + mean

    def normalize_sequences(self, batch: Sequences) -> Sequences:
        """``batch`` with states, actions and observations normalised (masks unchanged).

        Keys without statistics are left as they are (e.g. observations normalised elsewhere).
        """

        def apply(key: str, value: Tensor) -> Tensor:
            return self.normalize(key, value) if key in self.stats else value

        return Sequences(
            states=apply("state", batch.states),
            observations={m: apply(f"obs/{m}", obs) for m, obs in batch.observations.items()},
            actions=None if batch.actions is None else apply("action", batch.actions),
            masks=dict(batch.masks),
        )

    def scale_covariance(self, key: str, covariance: Tensor, *, inverse: bool = False) -> Tensor:
        """``covariance`` [..., F, F] of normalised values in the original units
        (``S C S`` with ``S = diag(std)``), or the other way with ``inverse``."""
        _, std = self._get(key)._shaped(covariance[..., 0])
        scale = 1.0 / std if inverse else std
        return covariance * scale.unsqueeze(-1) * scale.unsqueeze(-2)

    def denormalize_result(self, result: FilterResult, key: str = "state") -> FilterResult:
        """A :class:`~filterkit.FilterResult` of a filter run on normalised states, in the
        original units: means, covariances, ensemble members and particles (log-weights,
        log-likelihoods and diagnostics stay as they were)."""
        if key not in self.stats:
            return result

        def back(value: Tensor | None) -> Tensor | None:
            return None if value is None else self.denormalize(key, value)

        covariances = result.covariances
        return FilterResult(
            means=self.denormalize(key, result.means),
            covariances=None if covariances is None else self.scale_covariance(key, covariances),
            step_time_s=result.step_time_s,
            log_likelihood=result.log_likelihood,
            members=back(result.members),
            particles=back(result.particles),
            log_weights=result.log_weights,
            diagnostics=result.diagnostics,
            masks=result.masks,
        )

    def subset(self, keys: Sequence[str]) -> NormalizationStats:
        """The statistics of ``keys`` only (those present)."""
        return NormalizationStats({k: v for k, v in self.stats.items() if k in keys})

    def _get(self, key: str) -> FeatureStats:
        if key not in self.stats:
            raise KeyError(f"key: expected one of {sorted(self.stats)}, got {key!r}")
        return self.stats[key]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict, to store next to a model checkpoint."""
        return {
            "format": STATS_FORMAT,
            "stats": {
                key: {"kind": s.kind, "mean": s.mean.tolist(), "std": s.std.tolist()}
                for key, s in self.stats.items()
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NormalizationStats:
        """The inverse of :meth:`to_dict`."""
        if data.get("format") != STATS_FORMAT:
            raise ValueError(f"data['format']: expected {STATS_FORMAT}, got {data.get('format')!r}")
        stats = {}
        for key, entry in data["stats"].items():
            mean = np.asarray(entry["mean"], dtype=np.float64)
            std = np.asarray(entry["std"], dtype=np.float64)
            if mean.ndim != 1 or mean.shape != std.shape or not (std > 0).all():
                raise ValueError(
                    f"data['stats'][{key!r}]: expected equal-length mean and positive std lists"
                )
            kind = check_choice(
                f"data['stats'][{key!r}]['kind']", entry["kind"], ("vector", "image")
            )
            stats[key] = FeatureStats(mean, std, kind)
        return cls(stats)
