"""The learnable filter the trainer trains: :class:`DifferentiableFilter`, a
:class:`~filterkit.Filter` with the initial belief from a window's first true state, the
normalisation of the setup, the losses (:data:`LOSSES`) and the held-out covariance scale.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import asdict

import torch
from torch import Tensor, nn

from .._checks import check_choice
from ..beliefs import Gaussian
from ..covariance_scaling import fit_covariance_scale
from ..data.normalization import NormalizationStats
from ..filter import Filter
from ..innovation_matching import fit_innovation_reference, innovation_statistics, matched_factors
from ..learned import MixtureBandwidth, mixture_nll
from ..learned.layers import sampling_generator
from ..learned.likelihood import contrastive_likelihood_loss
from ..models.base import ProcessModel
from ..result import FilterResult
from ..sequences import Sequences
from ..training.losses import gaussian_nll_loss, mse_loss
from ..updates import ParticleUpdate, UpdateRule
from .learned_setup import LearnedSetup

LOSSES = ("mse", "nll", "mse+nll", "mixture_nll", "mse+mixture_nll")
MIXTURE_LOSSES = ("mixture_nll", "mse+mixture_nll")


class DifferentiableFilter(nn.Module):
    """A learnable :class:`Filter` with a training loss (the trainer's ``Trainable``).

    Training windows start from the window's first true state ``x_0``: the filter's initial belief
    is :meth:`initial_from_state` and it filters steps 1..W-1, scored against the true states there.
    With ``setup.normalization`` (statistics of the training data) everything inside runs on
    normalised values and the loss is computed there; :meth:`forward` and :meth:`run_window`
    take and return values in the data's own units.
    """

    def __init__(
        self,
        filter: Filter,
        *,
        name: str,
        setup: LearnedSetup,
        loss: str = "mse",
        bandwidth: MixtureBandwidth | None = None,
        likelihood_contrast: float = 0.0,
    ) -> None:
        super().__init__()
        self.filter = filter
        self.name = name
        self.setup = setup
        self.loss = check_choice("loss", loss, LOSSES)
        self.likelihood_contrast = _check_contrast(likelihood_contrast, filter.update)
        if loss in MIXTURE_LOSSES and bandwidth is None:
            raise ValueError("bandwidth: the mixture NLL needs a MixtureBandwidth, got None")
        if bandwidth is not None and not isinstance(filter.update, ParticleUpdate):
            raise ValueError(
                f"bandwidth: a kernel widens a particle set, expected a ParticleUpdate, got "
                f"{type(filter.update).__name__}"
            )
        self.bandwidth = bandwidth
        self._stats = (
            NormalizationStats.from_dict(setup.normalization) if setup.normalization else None
        )
        # Multiplies every reported covariance; 1 until :meth:`calibrate` fits it on held-out
        # windows. For the Kalman rules it is exactly Q, R and the initial covariance scaled
        # together (the gains and the means do not change).
        self.register_buffer("covariance_scale", torch.ones(()))
        # The held-out windows' mean NIS per observed dimension when :meth:`calibrate` matched
        # the covariances to the innovations (:mod:`filterkit.innovation_matching`); 0: off.
        self.register_buffer("innovation_reference", torch.zeros(()))

    @property
    def process_model(self) -> ProcessModel:
        """The process model of the wrapped :class:`~filterkit.Filter` (shared across a comparison)."""
        return self.filter.process_model

    def initial_from_state(
        self, state: Tensor, *, generator: torch.Generator | None = None
    ) -> Gaussian:
        """``N(state + e, (initial_std^2 + initial_error_std^2) I)`` for ``state`` [B, D], with
        ``e ~ N(0, initial_error_std^2 I)`` drawn from ``generator`` (no draw when that std is 0)."""
        eye = torch.eye(state.shape[-1], dtype=state.dtype, device=state.device)
        error_std = self.setup.initial_error_std
        cov = (self.setup.initial_std**2 + error_std**2) * eye
        if error_std > 0:
            noise = torch.randn(
                state.shape, dtype=state.dtype, device=state.device, generator=generator
            )
            state = state + error_std * noise
        return Gaussian(state, cov.expand(state.shape[0], -1, -1))

    def _normalized(self, key: str) -> bool:
        return self._stats is not None and key in self._stats.stats

    def forward(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Gaussian,
        actions: Tensor | None = None,
        masks: Mapping[str, Tensor] | None = None,
        generator: torch.Generator | None = None,
        keep_samples: bool = False,
    ) -> FilterResult:
        """Filter sequences (same call as :meth:`Filter.forward`), everything in the data's units.

        With ``setup.normalization`` the observations and actions are normalised before the
        networks, the ``initial`` belief is moved into normalised state space and the result
        (means, covariances, samples) back into the data's units.
        """
        if self._normalized("state"):
            assert self._stats is not None
            initial = Gaussian(
                self._stats.normalize("state", initial.mean),
                self._stats.scale_covariance("state", initial.covariance, inverse=True),
            )
        result = self._filter_normalized(
            self._normalize_inputs(observations),
            initial=initial,
            actions=None if actions is None else self._normalize_actions(actions),
            masks=masks,
            generator=generator,
            keep_samples=keep_samples,
        )
        if self._normalized("state"):
            assert self._stats is not None
            return self._stats.denormalize_result(result)
        return result

    def _normalize_inputs(self, observations: Mapping[str, Tensor]) -> dict[str, Tensor]:
        if self._stats is None:
            return dict(observations)
        return {
            m: self._stats.normalize(f"obs/{m}", obs) if self._normalized(f"obs/{m}") else obs
            for m, obs in observations.items()
        }

    def _normalize_actions(self, actions: Tensor) -> Tensor:
        if not self._normalized("action"):
            return actions
        assert self._stats is not None
        return self._stats.normalize("action", actions)

    def _filter_normalized(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Gaussian,
        actions: Tensor | None,
        masks: Mapping[str, Tensor] | None,
        generator: torch.Generator | None,
        keep_samples: bool,
    ) -> FilterResult:
        with sampling_generator(self, generator):
            result = self.filter(
                observations,
                initial=initial,
                actions=actions,
                masks=masks,
                generator=generator,
                keep_samples=keep_samples,
            )
        if result.covariances is None:
            return result
        covariances = result.covariances
        if self.bandwidth is not None:
            # The mixture NLL fits the density sum_i w_i N(x_i, S): its covariance is the
            # particles' weighted covariance plus the kernel's S, the spread the loss calibrated.
            covariances = covariances + torch.diag_embed(self.bandwidth().square()).to(
                covariances.dtype
            )
        scale = self.covariance_scale.to(covariances.dtype)
        if self.innovation_reference > 0:
            statistics = innovation_statistics(result)
            if statistics is not None:
                factors = matched_factors(statistics, self.innovation_reference)
                scale = scale * factors.to(covariances.dtype)[..., None, None]
        return dataclasses.replace(result, covariances=covariances * scale)

    def calibrate(
        self,
        windows: Sequences,
        *,
        valid: Tensor | None = None,
        batch_size: int = 32,
        generator: torch.Generator | None = None,
        match_innovations: bool = False,
    ) -> float | None:
        """Fit :attr:`covariance_scale` on held-out ``windows`` [N, W, ...] and return it.

        The filter runs every window as in validation (from its first true state) with the scale
        at 1; the scale is the mean NEES over all filtered steps divided by the state dimension,
        the maximum-likelihood factor of ``N(truth; mean, s P)``: training data shrink a learned R
        below the error the sensor makes on data it has not seen, held-out windows measure it.
        ``valid`` [N, W] (bool) marks the steps that count, for whole sequences padded to the
        longest (:func:`~filterkit.data.padded_sequences`); None counts every step. Steps with a
        covariance that is not positive definite are left out (none: scale 1). The estimates do
        not change. An update rule that reports no covariances has nothing to calibrate: the
        scale stays 1 and None is returned. Raises ValueError for an empty ``windows`` or a
        ``valid`` of another shape.

        ``match_innovations=True`` then also fits :attr:`innovation_reference`, the windows' mean
        NIS per observed dimension (:func:`~filterkit.innovation_matching.fit_innovation_reference`,
        on the same draws), and from then on every reported covariance is also multiplied by
        ``max(1, m_t / reference)``, ``m_t`` the run's mean NIS per dimension up to step t: the
        scale stays what it is without matching, and matching only ever widens the covariance,
        where the innovations exceed those of the windows. (A scale fitted jointly with the
        factors, smaller, left more test steps outside the covariance on the issue-23 files:
        docs/results.md.) A rule without innovation covariances leaves the reference at 0 (no
        matching). False turns matching off. A failed fit leaves scale and reference as they were.
        """

        if not isinstance(match_innovations, bool):
            raise ValueError(
                f"match_innovations: expected True or False, got {match_innovations!r}"
            )

        def run(chunk: Sequences) -> tuple[FilterResult, Tensor]:
            return self._run_window_normalized(chunk, generator=generator)

        previous = self.covariance_scale.clone(), self.innovation_reference.clone()
        # Both fits see the same draws (ensemble members, particles, start errors).
        state = None if generator is None else generator.get_state()
        try:
            self.innovation_reference.zero_()
            scale = fit_covariance_scale(
                self,
                windows,
                run,
                scale=self.covariance_scale,
                first_step=1,
                valid=valid,
                batch_size=batch_size,
            )
            if match_innovations and scale is not None:
                if state is not None:
                    generator.set_state(state)
                fit_innovation_reference(
                    self,
                    windows,
                    run,
                    reference=self.innovation_reference,
                    first_step=1,
                    valid=valid,
                    batch_size=batch_size,
                )
        except BaseException:
            self.covariance_scale.copy_(previous[0])
            self.innovation_reference.copy_(previous[1])
            raise
        return scale

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints written before covariance matching existed load with it off.
        state_dict.setdefault(prefix + "innovation_reference", torch.zeros(()))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def run_window(
        self, batch: Sequences, *, generator: torch.Generator | None = None
    ) -> tuple[FilterResult, Tensor]:
        """Filter steps 1.. of ``batch`` from its first true state, started exactly as in training
        (:meth:`initial_from_state` in normalised units when the setup normalises states);
        returns the result and the truth, both in the data's units."""
        result, _ = self._run_window_normalized(batch, generator=generator)
        if self._normalized("state"):
            assert self._stats is not None
            result = self._stats.denormalize_result(result)
        return result, batch.states[:, 1:]

    def _run_window_normalized(
        self, batch: Sequences, *, generator: torch.Generator | None
    ) -> tuple[FilterResult, Tensor]:
        """:meth:`run_window` with states, actions and observations normalised throughout (the
        start too): what the loss is computed on, so that no unit dominates it."""
        if self._stats is not None:
            batch = self._stats.normalize_sequences(batch)
        rest = batch.window(1, batch.steps)
        result = self._filter_normalized(
            rest.observations,
            initial=self.initial_from_state(batch.states[:, 0], generator=generator),
            actions=rest.actions,
            masks=rest.masks,
            generator=generator,
            keep_samples=self.loss in MIXTURE_LOSSES,
        )
        return result, rest.states

    def validation_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """The mean squared error of the filtered means on the windows (normalised units): what
        model selection compares (the trainer validates with it), whatever the training loss. A
        likelihood term can be lowest early in training, while the spread is still being fitted,
        at a model whose estimates are worse."""
        result, truth = self._run_window_normalized(batch, generator=generator)
        return mse_loss(result.means, truth)

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """The scalar loss on one batch of windows [B, W, ...] (in normalised units when the
        setup has state statistics)."""
        result, truth = self._run_window_normalized(batch, generator=generator)
        loss = self._filter_loss(result, truth)
        if self.likelihood_contrast > 0:
            loss = loss + self.likelihood_contrast * self._contrast_loss(batch)
        return loss

    def _filter_loss(self, result: FilterResult, truth: Tensor) -> Tensor:
        """The preset's loss of the filtered window against the truth [B, W - 1, D]."""
        mse = mse_loss(result.means, truth)
        if self.loss in MIXTURE_LOSSES:
            nll = mixture_nll(truth, result.particles, result.log_weights, self.bandwidth()).mean()
            return nll if self.loss == "mixture_nll" else mse + nll
        if self.loss == "mse":
            return mse
        nll = gaussian_nll_loss(result.means, result.covariances, truth)
        return nll if self.loss == "nll" else mse + nll

    def _contrast_loss(self, batch: Sequences) -> Tensor:
        """:func:`~filterkit.learned.likelihood.contrastive_likelihood_loss` of every learned
        likelihood on the window's steps 1.. (those the filter corrects), in normalised units,
        averaged over modalities."""
        if self._stats is not None:
            batch = self._stats.normalize_sequences(batch)
        rest = batch.window(1, batch.steps)
        encoded, _ = self.filter.encode(rest.observations, rest.masks)
        likelihoods = self.filter.update.likelihoods
        terms = [
            contrastive_likelihood_loss(
                likelihood,
                encoded[name],
                rest.states,
                rest.masks.get(name),
            )
            for name, likelihood in likelihoods.items()
            if name in encoded
        ]
        return torch.stack(terms).mean()

    def config(self) -> dict:
        """Its full configuration: the preset name, the setup, the loss, the update rule (class and
        options) and the process model's class (see :func:`build_learned_filter`)."""
        return {
            "name": self.name,
            "loss": self.loss,
            "likelihood_contrast": self.likelihood_contrast,
            "setup": asdict(self.setup),
            "update": self.filter.update.describe(),
            "process_model": type(self.filter.process_model).__name__,
        }


def _check_contrast(weight: float, update: UpdateRule) -> float:
    """``weight`` of the learned likelihoods' contrastive term, checked against ``update``."""
    if not isinstance(weight, (int, float)) or not weight >= 0:
        raise ValueError(f"likelihood_contrast: expected a number >= 0, got {weight!r}")
    if weight > 0 and not (isinstance(update, ParticleUpdate) and len(update.likelihoods) > 0):
        raise ValueError(
            "likelihood_contrast: trains learned particle likelihoods, expected a ParticleUpdate "
            f"with learned likelihoods, got {type(update).__name__}"
            + (" with none" if isinstance(update, ParticleUpdate) else "")
        )
    return float(weight)
