"""The recursion of a :class:`~filterkit.Filter` over one batch of sequences: one step per time
index, the steps' beliefs and diagnostics stacked into a :class:`~filterkit.FilterResult`,
checked for non-finite values (:class:`SequenceRecursion`, a base class of the filter)."""

from __future__ import annotations

import time
from collections.abc import Mapping

import torch
from torch import Tensor

from . import step_inputs
from ._checks import check_run_finite, raise_failed_step
from .beliefs import Belief, Ensemble, Particles
from .result import FilterResult
from .updates.base import RuleInputs


class SequenceRecursion:
    """The filter's general recursion over [B, T, ...] sequences (where no fast path applies);
    :class:`~filterkit.Filter` provides the per-step function (``_stepper``) and the update rule."""

    def _run_sequence(
        self,
        belief: Belief,
        observations: Mapping[str, Tensor],
        actions: Tensor | None,
        masks: dict[str, Tensor],
        *,
        measurement_noise: Mapping[str, Tensor],
        rule_inputs: RuleInputs,
        generator: torch.Generator | None,
        keep_samples: bool,
        keep_priors: bool = False,
        keep_covariances: bool = True,
    ) -> FilterResult:
        steps = next(iter(observations.values())).shape[1]
        means, covs, samples, log_weights, priors = [], [], [], [], []
        diagnostics: dict[str, list[Tensor]] = {}
        log_lik = None
        step = self._stepper()
        start = time.perf_counter()
        # Split along time once: the backward pass of one unbind stacks the steps' gradients,
        # where indexing every step would write each into a zero tensor of the whole sequence
        # (per step, quadratic in T; for [B, T, Dz, Dz] noises the bulk of that pass).
        step_observations, step_masks = _unbind_steps(observations), _unbind_steps(masks)
        step_noise = _unbind_steps(measurement_noise)
        step_actions = None if actions is None else actions.unbind(1)
        for t in range(steps):
            try:
                prior, out = step(
                    belief,
                    observations={k: v[t] for k, v in step_observations.items()},
                    masks={k: v[t] for k, v in step_masks.items()},
                    action=None if step_actions is None else step_actions[t],
                    generator=generator,
                    measurement_noise={k: v[t] for k, v in step_noise.items()},
                    rule_inputs=step_inputs.rule_inputs_at(rule_inputs, t),
                )
            except torch.linalg.LinAlgError as error:
                # A factorisation failed on a covariance that went NaN or indefinite earlier:
                # name where it first went wrong instead of the bare LAPACK message.
                raise_failed_step(
                    self._name, error, t, belief.covariance, means, covs, diagnostics, masks
                )
            belief = out.belief
            if keep_priors and isinstance(prior, Ensemble):
                priors.append(prior.members)
            means.append(belief.mean)
            if keep_covariances:
                covs.append(belief.covariance)
            if keep_samples and isinstance(belief, Ensemble):
                samples.append(belief.members)
            elif keep_samples and isinstance(belief, Particles):
                samples.append(belief.states)
                log_weights.append(belief.log_weights)
            if out.log_likelihood is not None:
                log_lik = out.log_likelihood if log_lik is None else log_lik + out.log_likelihood
            for key, value in out.diagnostics.items():
                diagnostics.setdefault(key, []).append(value)
        elapsed = time.perf_counter() - start
        stacked = torch.stack(samples, dim=1) if samples else None
        # Gaussian rules may carry the covariance more precisely than the data (float64 for
        # float32 data, KalmanUpdate(covariance_dtype=...)); results are in the data's dtype,
        # and the precise ones are kept beside them (FilterResult.scale_tril factors them).
        carried = torch.stack(covs, dim=1) if covs else None
        dtype = means[0].dtype
        result = FilterResult(
            means=torch.stack(means, dim=1),
            covariances=None if carried is None else carried.to(dtype),
            precise_covariances=(
                carried
                if carried is not None and torch.finfo(carried.dtype).eps < torch.finfo(dtype).eps
                else None
            ),
            step_time_s=elapsed / max(steps, 1),
            log_likelihood=log_lik,
            members=stacked if isinstance(belief, Ensemble) else None,
            prior_members=torch.stack(priors, dim=1) if priors else None,
            particles=stacked if isinstance(belief, Particles) else None,
            log_weights=torch.stack(log_weights, dim=1) if log_weights else None,
            diagnostics={k: torch.stack(v, dim=1) for k, v in diagnostics.items()},
            masks=masks,
        )
        self._check_finite(result)
        return result

    @property
    def _name(self) -> str:
        return f"Filter(update={type(self.update).__name__})"

    def _check_finite(self, result: FilterResult) -> None:
        """Raise :class:`~filterkit._checks.FilterNumericalError` at the run's first non-finite value."""
        check_run_finite(
            self._name,
            means=result.means,
            covariances=result.covariances,
            diagnostics=result.diagnostics,
            masks=result.masks,
            log_likelihood=result.log_likelihood,
        )


def _unbind_steps(sequences: Mapping[str, Tensor]) -> dict[str, tuple[Tensor, ...]]:
    """{name: [B, T, ...]} -> {name: T views [B, ...]}."""
    return {name: value.unbind(1) for name, value in sequences.items()}
