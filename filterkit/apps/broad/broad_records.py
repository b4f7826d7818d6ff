"""The BROAD record types: :class:`BroadTrial` (one trial as numpy arrays) and
:class:`BroadSequences` (trials as one batch of filterkit :class:`Sequences`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor

from ...sequences import Sequences

GROUP_AXES = {
    "disturbance_class": ("undisturbed", "disturbed"),
    "motion": ("rotation", "translation", "combined"),
    "speed": ("slow", "fast"),
    "disturbance": (
        "tapping",
        "vibration",
        "stationary_magnet",
        "attached_magnet",
        "office_environment",
        "mixed",
    ),
}


@dataclass
class BroadTrial:
    """One BROAD trial as numpy arrays, all on one time grid of ``T`` samples.

    ``groups`` are the trial's labels from ``trials.json`` (e.g. ``("undisturbed", "rotation",
    "slow", "no_breaks")``, ``("disturbed", "tapping")``); the properties give them by axis.
    ``valid`` is true where the ground truth has no NaN. ``gyr_bias`` (with ``with_bias=True``) is
    a reference gyroscope bias: the mean gyroscope reading over the rest phases (movement == 0),
    where the true angular rate is zero.
    """

    name: str
    description: str
    groups: tuple[str, ...]
    rate_hz: float
    time: np.ndarray  # [T] s, starting at 0
    gyr: np.ndarray  # [T, 3] rad/s
    acc: np.ndarray  # [T, 3] m/s^2
    mag: np.ndarray  # [T, 3] uT
    quat: np.ndarray  # [T, 4] w, x, y, z (sensor to ENU); NaN where not valid
    pos: np.ndarray  # [T, 3] m; NaN where not valid
    movement: np.ndarray  # [T] bool
    valid: np.ndarray  # [T] bool
    source_rate_hz: float
    path: str
    gyr_bias: np.ndarray | None = None  # [3] rad/s, with with_bias=True

    @property
    def steps(self) -> int:
        """Number of samples ``T`` on the trial's time grid."""
        return int(self.time.shape[0])

    @property
    def duration_s(self) -> float:
        """Length of the trial in seconds, ``steps / rate_hz``."""
        return self.steps / self.rate_hz

    @property
    def disturbed(self) -> bool:
        """Whether the trial is labelled ``"disturbed"`` in ``groups``."""
        return "disturbed" in self.groups

    @property
    def disturbance_class(self) -> str:
        """``"disturbed"`` or ``"undisturbed"``."""
        return "disturbed" if self.disturbed else "undisturbed"

    def _axis(self, axis: str) -> str | None:
        hits = [g for g in self.groups if g in GROUP_AXES[axis]]
        return hits[0] if hits else None

    @property
    def motion(self) -> str | None:
        """``rotation`` / ``translation`` / ``combined`` (undisturbed trials), else None."""
        return self._axis("motion")

    @property
    def speed(self) -> str | None:
        """``slow`` / ``fast`` (undisturbed trials), else None."""
        return self._axis("speed")

    @property
    def disturbance(self) -> str | None:
        """``tapping`` / ``vibration`` / ``stationary_magnet`` / ``attached_magnet`` / ... or None."""
        return self._axis("disturbance")


@dataclass
class BroadSequences(Sequences):
    """:class:`~filterkit.Sequences` of BROAD trials plus what the error metric needs.

    * ``states`` [B, T, 4] (or [B, T, 7] with the reference gyroscope bias appended): ground-truth
      orientation (NaN where not valid -- check ``valid`` before using it in a loss).
    * ``actions`` [B, T, 3]: gyroscope (rad/s); ``observations`` {"acc": [B, T, 3], "mag": [B, T, 3]}.
    * ``valid`` [B, T]: ground truth present; ``movement`` [B, T]: movement phase (what BROAD scores);
      ``lengths`` [B]: real samples per trial (the rest is padding, masked out everywhere).
    """

    valid: Tensor | None = None
    movement: Tensor | None = None
    lengths: Tensor | None = None
    names: tuple[str, ...] = ()
    groups: tuple[tuple[str, ...], ...] = ()
    rate_hz: float = 0.0

    @property
    def dt(self) -> float:
        """Time step in seconds, ``1 / rate_hz``."""
        return 1.0 / self.rate_hz

    @property
    def score_mask(self) -> Tensor:
        """[B, T] samples that enter BROAD's RMSE: movement phase with valid ground truth."""
        return self.valid & self.movement

    def select(self, index: Tensor | slice) -> BroadSequences:
        """The sub-batch ``index`` (a slice or index tensor over the batch axis).

        Keeps ``valid``, ``movement``, ``lengths``, ``names`` and ``groups`` of the selected trials
        and the ``rate_hz``.
        """
        base = super().select(index)
        positions = np.arange(self.batch_size)[
            index.cpu().numpy() if isinstance(index, Tensor) else index
        ]
        positions = np.atleast_1d(positions)
        return BroadSequences(
            states=base.states,
            observations=base.observations,
            actions=base.actions,
            masks=base.masks,
            valid=self.valid[index],
            movement=self.movement[index],
            lengths=self.lengths[index],
            names=tuple(self.names[i] for i in positions),
            groups=tuple(self.groups[i] for i in positions),
            rate_hz=self.rate_hz,
        )

    def window(self, start: int, stop: int) -> BroadSequences:
        """Time steps ``start:stop`` of every trial, ``valid`` and ``movement`` included.

        ``lengths`` become the real samples inside the window, ``lengths - start`` clamped to
        ``[0, window length]``.
        """
        base = super().window(start, stop)
        return BroadSequences(
            states=base.states,
            observations=base.observations,
            actions=base.actions,
            masks=base.masks,
            valid=self.valid[:, start:stop],
            movement=self.movement[:, start:stop],
            lengths=(self.lengths - start).clamp(0, base.states.shape[1]),
            names=self.names,
            groups=self.groups,
            rate_hz=self.rate_hz,
        )
