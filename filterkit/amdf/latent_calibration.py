"""The latent filters' covariance scale after training (:class:`LatentCalibration`, a base of
:class:`~filterkit.amdf.latent.LatentEnsembleFilter`): a run from true states, the fit of the
scale on held-out windows, and checkpoints written before the scale existed."""

from __future__ import annotations

import torch
from torch import Tensor

from ..covariance_scaling import fit_covariance_scale
from ..result import FilterResult
from ..sequences import Sequences


class LatentCalibration:
    """Needs ``self.cfg`` (its ``window`` N), a ``covariance_scale`` buffer and ``forward`` with
    ``initial_states`` (the filter's)."""

    def run_from_states(
        self, data: Sequences, *, generator: torch.Generator | None = None
    ) -> tuple[FilterResult, Sequences]:
        """Filter ``data`` [B, T, ...] from its first N true states (lifted by the auxiliary
        model, as the authors' code does); returns the result for steps N.. and the matching
        window of ``data``."""
        n = self.cfg.window
        rest = data.window(n, data.steps)
        result = self(
            rest.observations,
            actions=rest.actions,
            masks=rest.masks,
            initial_states=data.states[:, :n],
            generator=generator,
        )
        return result, rest

    def calibrate(
        self,
        windows: Sequences,
        *,
        valid: Tensor | None = None,
        batch_size: int = 32,
        generator: torch.Generator | None = None,
    ) -> float:
        """Fit :attr:`covariance_scale` on held-out ``windows`` [N, W, ...] (W > N) and return it.

        Every window is filtered as a test runs it (:meth:`run_from_states`) with the scale at
        1; the scale is the mean NEES of the decoded posterior over its steps N.. divided by the
        state dimension, the maximum-likelihood factor of ``N(truth; mean, s P)``
        (:func:`~filterkit.covariance_scaling.fit_covariance_scale`; ``valid`` [N, W] marks the
        steps that count in padded sequences). The training loss's calibration term fits the
        spread on the training windows; the encoders' error on sequences they were not trained
        on is larger, which held-out windows measure. The estimates do not change.
        """
        if windows.steps <= self.cfg.window:
            raise ValueError(
                f"windows: expected more than N = {self.cfg.window} steps (the first N start the "
                f"filter), got {windows.steps}"
            )
        return fit_covariance_scale(
            self,
            windows,
            lambda chunk: _with_states(self.run_from_states(chunk, generator=generator)),
            scale=self.covariance_scale,
            first_step=self.cfg.window,
            valid=valid,
            batch_size=batch_size,
        )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints written before the covariance scale existed load with the scale at 1.
        state_dict.setdefault(prefix + "covariance_scale", torch.ones(()))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def _with_states(run: tuple[FilterResult, Sequences]) -> tuple[FilterResult, Tensor]:
    result, rest = run
    return result, rest.states
