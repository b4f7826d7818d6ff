"""Fast paths of the Kalman and unscented rules: implementation details that return the rules'
numbers (to round-off) faster, for the runs where that can be guaranteed.

* :mod:`.shared_covariance` -- one covariance recursion for a whole batch that shares one linear
  model, initial covariance and mask pattern; the means as one lifted linear system
  (:mod:`.shared_recursion` runs the covariance recursion, on the host by :mod:`.riccati`
  where no gradient is asked for; :mod:`.shared_plan` turns it into the cached plan, with
  :mod:`.arrays` serving numpy and torch; :mod:`.lifted` evaluates the means).
* :mod:`.host_compiled` -- the EKF/UKF step written once as a casadi expression of models that
  have a symbolic form (:mod:`.host_step`), run on the host (compiled to C where that pays).
  :mod:`.symbolic_models` gives the models' expressions with their constants as inputs, and
  :mod:`.jit` compiles the step at run time where that pays.
* :mod:`.keys` -- the content keys of their caches.

The :class:`~filterkit.Filter` asks one function, :func:`choose`, which path a call takes; the
rules' per-step loop (``'torch'``) is the reference every path is tested against.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from torch import Tensor

from ..result import FilterResult
from . import host_compiled, shared_covariance

PATHS = ("auto", "torch", "shared", "host")
"""The values of ``Filter(path=...)``."""


@dataclass
class FastRun:
    """A chosen fast path (``'shared'`` or ``'host'``) and, for the host, its prepared step."""

    path: str
    kernels: object | None = None

    def __call__(self, filt, belief, observations, actions, masks) -> FilterResult:
        """Run the filter over the whole sequences on this path."""
        if self.path == "shared":
            return shared_covariance.run_shared(filt, belief, observations, actions, masks)
        return host_compiled.run_host(filt, self.kernels, belief, observations, actions, masks)


def choose(
    filt,
    belief,
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    masks: Mapping[str, Tensor],
    measurement_noise: Mapping[str, Tensor],
) -> FastRun | None:
    """The fast path of this call, or None for the rules' per-step loop.

    ``filt.requested_path`` decides: ``'torch'`` never takes one; ``'shared'`` and ``'host'``
    insist (ValueError where the call cannot take that path); ``'auto'`` takes the one expected
    to be fastest among those that give the rules' numbers.
    """
    requested = filt.requested_path
    if requested == "torch":
        return None
    shared = not measurement_noise and shared_covariance.can_share_covariance(filt, belief, masks)
    if requested == "shared":
        if not shared:
            raise ValueError(
                "path: expected a run the shared path can take (the Kalman or unscented rule, "
                "linear models, one initial covariance and one mask pattern for the batch, no "
                "per-step measurement_noise), got one it cannot; use path='auto' or 'torch'"
            )
        return FastRun("shared")
    # With content-keyed plans the shared path is as fast as the host step from one sequence
    # on when warm, and several times faster cold (a new model builds no step): it is taken
    # wherever it can run.
    if requested == "auto" and shared:
        return FastRun("shared")
    kernels = host_compiled.host_kernels(filt, belief, observations, actions, measurement_noise)
    if requested == "host":
        if kernels is None:
            raise ValueError(
                "path: expected a run the host path can take (the EKF or UKF rule over models "
                "with a symbolic form and constant noise, float64 data on the CPU, no gradient, "
                "no per-step measurement_noise, dimensions up to 8), got one it cannot; use "
                "path='auto' or 'torch'"
            )
        return FastRun("host", kernels)
    batch = next(iter(observations.values())).shape[0]
    if kernels is not None and host_compiled.host_is_faster(kernels, batch):
        return FastRun("host", kernels)
    return FastRun("shared") if shared else None
