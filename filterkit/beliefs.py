"""Beliefs: batched distributions over the state, batch first.

* :class:`Gaussian` -- mean ``[B, D]`` and covariance ``[B, D, D]`` (EKF, UKF, dEKF).
* :class:`Ensemble` -- members ``[B, E, D]`` (EnKF, dEnKF, alpha-MDF).
* :class:`Particles` -- states ``[B, P, D]`` and normalised log-weights ``[B, P]`` (particle filters).
* :class:`WindowedEnsemble` -- an ensemble with the N - 1 ensembles before it, ``[B, N, E, D]``
  (windowed process models such as alpha-MDF's transformer predict from the whole window).
* :class:`RecurrentGaussian` -- a Gaussian carrying a recurrent gain's state ``{name: [B, ...]}``
  (KalmanNet's GRU hidden states and the previous estimates its features read).

Moments and conversions live here so that every update rule can start from any belief.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ._checks import (
    check_covariance,
    check_finite,
    check_floating,
    check_positive_int,
    check_tensor,
)


def symmetrize(matrix: Tensor) -> Tensor:
    """Return ``(M + M^T) / 2`` over the last two axes; keeps covariances exactly symmetric."""
    return 0.5 * (matrix + matrix.mT)


def sample_covariance(members: Tensor, other: Tensor | None = None) -> Tensor:
    """Unbiased sample (cross-)covariance over the member axis (-2, divides by E - 1).

    ``members`` [..., E, D] gives [..., D, D]; with ``other`` [..., E, D'] (the same members'
    other quantity) the cross-covariance Cov(members, other) [..., D, D'].
    """
    count = members.shape[-2]
    centred = members - members.mean(dim=-2, keepdim=True)
    paired = centred if other is None else other - other.mean(dim=-2, keepdim=True)
    return centred.mT @ paired / (count - 1)


def _batched_where(mask: Tensor, new: Tensor, old: Tensor) -> Tensor:
    return torch.where(mask.reshape(mask.shape + (1,) * (new.dim() - 1)), new, old)


@dataclass(frozen=True)
class Gaussian:
    """Gaussian belief: ``mean`` [B, D], ``covariance`` [B, D, D]."""

    mean: Tensor
    covariance: Tensor

    @classmethod
    def create(
        cls,
        mean: Tensor,
        covariance: Tensor,
        *,
        batch_size: int | None = None,
        name: str | None = None,
    ) -> Gaussian:
        """Validated constructor; ``mean`` [D] or [B, D], ``covariance`` [D, D] or [B, D, D].

        Unbatched or batch-1 inputs are expanded to ``batch_size`` (views, no copies). ``name``
        prefixes the argument names in error messages (``"initial"`` gives ``initial.mean``).
        """
        mean_name = "mean" if name is None else f"{name}.mean"
        cov_name = "covariance" if name is None else f"{name}.covariance"
        if not isinstance(mean, Tensor):
            raise TypeError(
                f"{mean_name}: expected a torch.Tensor [D] or [B, D], got {type(mean).__name__}"
            )
        if not isinstance(covariance, Tensor):
            raise TypeError(
                f"{cov_name}: expected a torch.Tensor [D, D] or [B, D, D], got {type(covariance).__name__}"
            )
        check_floating(mean_name, mean)
        if mean.dim() == 1 or (batch_size is not None and mean.dim() == 2 and mean.shape[0] == 1):
            mean = mean.reshape(1, -1).expand(1 if batch_size is None else batch_size, -1)
        if covariance.dim() == 2 or (covariance.dim() == 3 and covariance.shape[0] == 1):
            covariance = covariance.reshape(1, *covariance.shape[-2:]).expand(mean.shape[0], -1, -1)
        sizes: dict[str, int] = {}
        if batch_size is not None:
            sizes["B"] = batch_size
        check_tensor(mean_name, mean, ("B", "D"), sizes=sizes)
        check_tensor(cov_name, covariance, ("B", "D", "D"), device=mean.device, sizes=sizes)
        # The covariance may be kept more precise than the mean (the Gaussian rules' covariance_dtype),
        # never less.
        if (
            not covariance.is_floating_point()
            or torch.finfo(covariance.dtype).eps > torch.finfo(mean.dtype).eps
        ):
            raise ValueError(
                f"{cov_name}: expected dtype {mean.dtype} (that of the mean) or a more precise one, got {covariance.dtype}"
            )
        # A NaN or inf mean would run through every step unnoticed (the covariance check catches its own).
        check_finite(mean_name, mean)
        check_covariance(cov_name, covariance)
        return cls(mean, covariance)

    @property
    def batch_size(self) -> int:
        """B."""
        return self.mean.shape[0]

    @property
    def dim(self) -> int:
        """D, the state dimension."""
        return self.mean.shape[-1]

    def where(self, mask: Tensor, other: Gaussian) -> Gaussian:
        """Per batch element: ``self`` where ``mask`` [B] is true, else ``other``."""
        return Gaussian(
            _batched_where(mask, self.mean, other.mean),
            _batched_where(mask, self.covariance, other.covariance),
        )

    def sample(self, size: int, *, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``size`` samples per batch element: [B, size, D]."""
        check_positive_int("size", size)
        noise = torch.randn(
            (self.batch_size, size, self.dim),
            dtype=self.mean.dtype,
            device=self.mean.device,
            generator=generator,
        )
        chol = torch.linalg.cholesky(self.covariance)
        return self.mean.unsqueeze(1) + noise @ chol.mT

    def to_ensemble(self, size: int, *, generator: torch.Generator | None = None) -> Ensemble:
        """An :class:`Ensemble` of ``size`` draws [B, size, D] from this Gaussian."""
        return Ensemble(self.sample(size, generator=generator))

    def to_particles(self, size: int, *, generator: torch.Generator | None = None) -> Particles:
        """Uniformly weighted :class:`Particles` from ``size`` draws [B, size, D]."""
        return Particles.uniform(self.sample(size, generator=generator))

    def to_gaussian(self) -> Gaussian:
        """The belief itself (every belief has ``to_gaussian``)."""
        return self

    def after_update(self, posterior):
        """What the filter carries on with once ``posterior`` was computed from this prior:
        ``posterior`` itself (a :class:`WindowedEnsemble` keeps its history instead)."""
        return posterior


@dataclass(frozen=True)
class Ensemble:
    """Ensemble belief: ``members`` [B, E, D] (equally weighted samples)."""

    members: Tensor

    @property
    def batch_size(self) -> int:
        """B."""
        return self.members.shape[0]

    @property
    def size(self) -> int:
        """E, the number of members."""
        return self.members.shape[1]

    @property
    def dim(self) -> int:
        """D, the state dimension."""
        return self.members.shape[-1]

    @property
    def mean(self) -> Tensor:
        """Sample mean [B, D]."""
        return self.members.mean(dim=1)

    @property
    def covariance(self) -> Tensor:
        """Unbiased sample covariance [B, D, D] (divides by E - 1)."""
        return sample_covariance(self.members)

    def where(self, mask: Tensor, other: Ensemble) -> Ensemble:
        """Per batch element: this ensemble where ``mask`` [B] is true, ``other`` where false."""
        return Ensemble(_batched_where(mask, self.members, other.members))

    def to_gaussian(self) -> Gaussian:
        """The Gaussian with the sample mean [B, D] and covariance [B, D, D]."""
        return Gaussian(self.mean, self.covariance)

    def after_update(self, posterior):
        """What the filter carries on with once ``posterior`` was computed from this prior:
        ``posterior`` itself (a :class:`WindowedEnsemble` keeps its history instead)."""
        return posterior


@dataclass(frozen=True)
class Particles:
    """Weighted particles: ``states`` [B, P, D], normalised ``log_weights`` [B, P]."""

    states: Tensor
    log_weights: Tensor

    @classmethod
    def uniform(cls, states: Tensor) -> Particles:
        """Equally weighted particles (log-weights ``-log P``) at ``states`` [B, P, D]."""
        batch, count, _ = states.shape
        log_w = torch.full(
            (batch, count), -math.log(count), dtype=states.dtype, device=states.device
        )
        return cls(states, log_w)

    @property
    def batch_size(self) -> int:
        """B."""
        return self.states.shape[0]

    @property
    def size(self) -> int:
        """P, the number of particles."""
        return self.states.shape[1]

    @property
    def dim(self) -> int:
        """D, the state dimension."""
        return self.states.shape[-1]

    @property
    def weights(self) -> Tensor:
        """Normalised weights [B, P]."""
        return self.log_weights.exp()

    @property
    def mean(self) -> Tensor:
        """Weighted mean [B, D]."""
        return (self.weights.unsqueeze(-1) * self.states).sum(dim=1)

    @property
    def covariance(self) -> Tensor:
        """Weighted covariance [B, D, D] (the plug-in estimate, normalised by the weights)."""
        centred = self.states - self.mean.unsqueeze(1)
        return (centred * self.weights.unsqueeze(-1)).mT @ centred

    @property
    def effective_sample_size(self) -> Tensor:
        """Kish's effective sample size 1 / sum(w^2), [B]."""
        return torch.exp(-torch.logsumexp(2.0 * self.log_weights, dim=1))

    def where(self, mask: Tensor, other: Particles) -> Particles:
        """Per batch element: these particles where ``mask`` [B] is true, ``other`` where false."""
        return Particles(
            _batched_where(mask, self.states, other.states),
            _batched_where(mask, self.log_weights, other.log_weights),
        )

    def to_gaussian(self) -> Gaussian:
        """The Gaussian with the weighted mean [B, D] and covariance [B, D, D]."""
        return Gaussian(self.mean, self.covariance)

    def after_update(self, posterior):
        """What the filter carries on with once ``posterior`` was computed from this prior:
        ``posterior`` itself (a :class:`WindowedEnsemble` keeps its history instead)."""
        return posterior


@dataclass(frozen=True)
class WindowedEnsemble(Ensemble):
    """An ensemble with its history: ``members`` [B, E, D], the newest ensemble (the one the
    update rules act on), and ``history`` [B, N - 1, E, D], the ensembles before it, oldest first.

    A windowed prediction (:class:`~filterkit.prediction.WindowedPrediction`) predicts from the
    whole :attr:`window` and pushes its prediction; the update replaces the newest ensemble
    (:meth:`after_update`), so the window always holds the N last posteriors between steps.
    """

    history: Tensor

    @classmethod
    def from_window(cls, window: Tensor) -> WindowedEnsemble:
        """From ``window`` [B, N, E, D], oldest first (N >= 1)."""
        check_tensor("window", window, ("B", "N", "E", "D"))
        return cls(window[:, -1], window[:, :-1])

    @classmethod
    def repeat(cls, members: Tensor, length: int) -> WindowedEnsemble:
        """A window of ``length`` copies of ``members`` [B, E, D] (a start without history)."""
        check_positive_int("length", length)
        return cls(members, members.unsqueeze(1).expand(-1, length - 1, -1, -1))

    @property
    def length(self) -> int:
        """N, the number of ensembles in the window."""
        return self.history.shape[1] + 1

    @property
    def window(self) -> Tensor:
        """All N ensembles [B, N, E, D], oldest first."""
        return torch.cat([self.history, self.members.unsqueeze(1)], dim=1)

    def latest(self) -> Ensemble:
        """The newest ensemble as a plain :class:`Ensemble` [B, E, D]."""
        return Ensemble(self.members)

    def push(self, members: Tensor) -> WindowedEnsemble:
        """The window moved on by one step: ``members`` [B, E, D] newest, the oldest dropped."""
        return WindowedEnsemble(members, self.window[:, 1:])

    def after_update(self, posterior: Ensemble) -> WindowedEnsemble:
        """This window with its newest ensemble replaced by ``posterior``'s members."""
        return WindowedEnsemble(posterior.members, self.history)

    def where(self, mask: Tensor, other: Ensemble) -> WindowedEnsemble:
        """Per batch element: this window where ``mask`` [B] is true, ``other``'s where false."""
        history = other.history if isinstance(other, WindowedEnsemble) else self.history
        return WindowedEnsemble(
            _batched_where(mask, self.members, other.members),
            _batched_where(mask, self.history, history),
        )


@dataclass(frozen=True)
class RecurrentGaussian(Gaussian):
    """A Gaussian belief (``mean`` [B, D], ``covariance`` [B, D, D]) that carries the recurrent
    state of a learned gain: ``recurrent`` {name: [B, ...]} (hidden states, previous estimates,
    previous observations; any dtype, batch first).

    The prediction carries ``recurrent`` through unchanged
    (:class:`~filterkit.prediction.RecurrentPrediction`); the update rule that owns it replaces
    it. :meth:`where` selects every entry per batch element, so a masked modality keeps its
    belief *and* its recurrent state.
    """

    recurrent: dict[str, Tensor] = field(default_factory=dict)

    def with_moments(self, mean: Tensor, covariance: Tensor) -> RecurrentGaussian:
        """The same recurrent state with a new ``mean`` [B, D] and ``covariance`` [B, D, D]."""
        return RecurrentGaussian(mean, covariance, self.recurrent)

    def where(self, mask: Tensor, other: Gaussian) -> RecurrentGaussian:
        """Per batch element: ``self`` (moments and recurrent state) where ``mask`` [B] is true,
        else ``other``'s (a plain Gaussian ``other`` gives its moments and this recurrent state)."""
        theirs = other.recurrent if isinstance(other, RecurrentGaussian) else self.recurrent
        if set(theirs) != set(self.recurrent):
            raise ValueError(
                f"other: expected recurrent entries {sorted(self.recurrent)}, got {sorted(theirs)}"
            )
        return RecurrentGaussian(
            _batched_where(mask, self.mean, other.mean),
            _batched_where(mask, self.covariance, other.covariance),
            {k: _batched_where(mask, v, theirs[k]) for k, v in self.recurrent.items()},
        )


Belief = Gaussian | Ensemble | Particles
