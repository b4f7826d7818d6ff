"""The error-state beliefs: a nominal state with a Gaussian (:class:`ManifoldGaussian`) or an
ensemble (:class:`ManifoldEnsemble`) over its local coordinates (see :mod:`filterkit.manifold`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import check_positive_int, check_tensor
from ..beliefs import Ensemble, Gaussian, _batched_where, sample_covariance
from ..models.base import ProcessModel
from ..rowwise import per_row


@dataclass(frozen=True)
class ManifoldGaussian:
    """Nominal state ``mean`` [B, D] and ``covariance`` [B, d, d] of the error ``δ`` around it.

    ``manifold`` is the process model that defines ``x ⊞ δ`` and ``y ⊟ x`` (and, optionally,
    the covariance reset after an injection).
    """

    mean: Tensor
    covariance: Tensor
    manifold: ProcessModel

    @property
    def batch_size(self) -> int:
        """B."""
        return self.mean.shape[0]

    @property
    def dim(self) -> int:
        """D, the coordinates of the nominal state."""
        return self.mean.shape[-1]

    @property
    def error_dim(self) -> int:
        """d, the dimension of the local error."""
        return self.covariance.shape[-1]

    def error_belief(self) -> Gaussian:
        """The Gaussian ``N(0, P)`` over the error that the inner rules act on."""
        zeros = self.covariance.new_zeros(self.batch_size, self.error_dim)
        return Gaussian(zeros, self.covariance)

    def where(self, mask: Tensor, other: ManifoldGaussian) -> ManifoldGaussian:
        """Per batch element: this belief where ``mask`` [B] is true, ``other`` where false."""
        return ManifoldGaussian(
            _batched_where(mask, self.mean, other.mean),
            _batched_where(mask, self.covariance, other.covariance),
            self.manifold,
        )

    def after_update(self, posterior: ManifoldGaussian) -> ManifoldGaussian:
        """``posterior`` itself (the belief carries no history)."""
        return posterior

    def to_ensemble(
        self, size: int, *, generator: torch.Generator | None = None
    ) -> ManifoldEnsemble:
        """A :class:`ManifoldEnsemble` of ``size`` errors drawn from ``N(0, P)`` around the nominal
        state (errors ``ε L^T`` [B, size, d], ``L L^T = P``, ``ε`` standard normal from
        ``generator``), re-centred."""
        check_positive_int("size", size)
        errors = self.error_belief().sample(size, generator=generator)
        return ManifoldEnsemble(self.mean, errors, self.manifold).centred()


@dataclass(frozen=True)
class ManifoldEnsemble:
    """Nominal state ``nominal`` [B, D] and member errors ``errors`` [B, E, d] around it.

    Member e is ``nominal ⊞ errors[:, e]``; ``manifold`` (the process model) defines ``⊞`` and
    ``⊟``. The rules keep the errors centred (:meth:`centred`), so the nominal is the members'
    mean to first order and :attr:`mean` returns it.
    """

    nominal: Tensor
    errors: Tensor
    manifold: ProcessModel

    @classmethod
    def create(cls, nominal: Tensor, errors: Tensor, manifold: ProcessModel) -> ManifoldEnsemble:
        """Validated constructor: ``nominal`` [B, D], ``errors`` [B, E, d] with E >= 2 and
        d = ``manifold.error_dim``; the errors are re-centred."""
        if not isinstance(manifold, ProcessModel) or not hasattr(manifold, "retract"):
            raise TypeError(
                "manifold: expected a ProcessModel with retract/local/error_dim, got "
                f"{type(manifold).__name__}"
            )
        sizes = {"D": manifold.state_dim, "d": manifold.error_dim}
        check_tensor("nominal", nominal, ("B", "D"), sizes=sizes)
        check_tensor(
            "errors",
            errors,
            ("B", "E", "d"),
            dtype=nominal.dtype,
            device=nominal.device,
            sizes=sizes,
        )
        if errors.shape[1] < 2:
            raise ValueError(
                f"errors: expected at least 2 members [B, E >= 2, d], got {list(errors.shape)}"
            )
        return cls(nominal, errors, manifold).centred()

    @property
    def batch_size(self) -> int:
        """B."""
        return self.nominal.shape[0]

    @property
    def size(self) -> int:
        """E, the number of members."""
        return self.errors.shape[1]

    @property
    def dim(self) -> int:
        """D, the coordinates of the nominal state."""
        return self.nominal.shape[-1]

    @property
    def error_dim(self) -> int:
        """d, the dimension of the local errors."""
        return self.errors.shape[-1]

    @property
    def mean(self) -> Tensor:
        """The nominal state [B, D] (the members' mean to first order: the errors are centred)."""
        return self.nominal

    @property
    def covariance(self) -> Tensor:
        """Unbiased sample covariance of the errors [B, d, d] (divides by E - 1)."""
        return sample_covariance(self.errors)

    @property
    def members(self) -> Tensor:
        """The members ``nominal ⊞ δ_e`` in the state's coordinates [B, E, D]."""
        batch, count, _ = self.errors.shape
        rows = self.errors.reshape(batch * count, -1)
        moved = self.manifold.retract(per_row(self.nominal, batch * count), rows)
        return moved.reshape(batch, count, -1)

    def error_ensemble(self) -> Ensemble:
        """The errors as a plain :class:`~filterkit.Ensemble` [B, E, d], what the inner rules act on."""
        return Ensemble(self.errors)

    def centred(self) -> ManifoldEnsemble:
        """The errors' mean moved into the nominal: ``x <- x ⊞ mean(δ)``, ``δ_e <- δ_e - mean(δ)``.

        First order: a member ``x ⊞ δ_e`` moves by O(|mean δ| |δ_e|), which keeps the nominal at
        the members' mean without a mean on the manifold (an iteration) at every step.
        """
        shift = self.errors.mean(dim=1)
        return ManifoldEnsemble(
            self.manifold.retract(self.nominal, shift),
            self.errors - shift.unsqueeze(1),
            self.manifold,
        )

    def where(self, mask: Tensor, other: ManifoldEnsemble) -> ManifoldEnsemble:
        """Per batch element: this ensemble where ``mask`` [B] is true, ``other`` where false."""
        return ManifoldEnsemble(
            _batched_where(mask, self.nominal, other.nominal),
            _batched_where(mask, self.errors, other.errors),
            self.manifold,
        )

    def after_update(self, posterior: ManifoldEnsemble) -> ManifoldEnsemble:
        """``posterior`` itself (the belief carries no history)."""
        return posterior
