"""Maximum-likelihood fitting of model parameters.

* :func:`fit_linear_gaussian_em` -- expectation-maximisation for linear-Gaussian models: the
  E-step is the Kalman filter and the RTS smoother (:func:`~filterkit.smoothing.smooth`, whose
  lag-one covariances give the pairwise statistics), the M-step the closed-form maximiser of the
  expected complete-data log-likelihood, with sufficient statistics summed over sequences and steps.
  Fits any subset of A, H, Q, R and the initial belief; the log-likelihood never decreases.
* :class:`LogLikelihoodObjective` -- gradient-based maximum likelihood for *any* filter with a
  log-likelihood (EKF, UKF, learned noise models...): a :class:`~filterkit.training.Trainable`
  whose loss is the negative log-likelihood per step, trained by the ordinary
  :class:`~filterkit.training.Trainer`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import check_covariance, check_positive_int, check_tensor
from .beliefs import Gaussian, symmetrize
from .filter import DEFAULT_MODALITY, Filter
from .models.linear import LinearMeasurementModel, LinearProcessModel
from .result import FilterResult
from .sequences import Sequences
from .smoothing import smooth
from .updates.kalman import KalmanUpdate

EM_PARAMETERS = ("A", "H", "Q", "R", "m0", "P0")
INITIAL_CONVENTIONS = ("previous", "first")


@dataclass
class EMResult:
    """Fitted linear-Gaussian parameters and the log-likelihood along the way.

    ``A`` [D, D], ``H`` [Dz, D], ``Q`` [D, D], ``R`` [Dz, Dz], ``m0`` [D], ``P0`` [D, D] (the initial
    belief, about x_{-1} or x_0 as ``initial`` said); ``log_likelihoods`` [iterations + 1]: the
    total log p(observations) over all sequences under the starting parameters and after each
    iteration (non-decreasing, as EM guarantees).
    """

    A: Tensor
    H: Tensor
    Q: Tensor
    R: Tensor
    m0: Tensor
    P0: Tensor
    log_likelihoods: Tensor
    initial: str = "previous"

    def models(self) -> tuple[LinearProcessModel, LinearMeasurementModel]:
        """The fitted process and measurement models (without a control matrix)."""
        return (
            LinearProcessModel(self.A, noise_covariance=self.Q),
            LinearMeasurementModel(self.H, noise_covariance=self.R),
        )


@dataclass
class _Moments:
    """Smoothed chain z_0 .. z_{N-1}: means [B, N, D], covariances [B, N, D, D], lag-one
    ``cross`` [B, N-1, D, D] = Cov(z_{k+1}, z_k), and where the observations sit in the chain."""

    means: Tensor
    covariances: Tensor
    cross: Tensor
    observed: slice
    log_likelihood: Tensor


def _e_step(
    params: dict[str, Tensor],
    observations: Tensor,
    masks: Tensor,
    actions: Tensor | None,
    control: Tensor | None,
    initial: str,
) -> _Moments:
    """Kalman filter plus RTS smoother under ``params``; returns the smoothed chain of states.

    ``initial='previous'``: the initial belief is about x_{-1} (filterkit's convention), so the chain
    is x_{-1}, x_0 .. x_{T-1} and observations sit at 1..T. ``'first'``: it is about x_0 (pykalman's,
    dynamax's), the chain is x_0 .. x_{T-1}: step 0 is an update of the initial belief alone.
    """
    process = LinearProcessModel(params["A"], noise_covariance=params["Q"], control_matrix=control)
    sensor = LinearMeasurementModel(params["H"], noise_covariance=params["R"])
    flt = Filter(process, sensor, update=KalmanUpdate())
    batch = observations.shape[0]
    belief = Gaussian.create(params["m0"], params["P0"], batch_size=batch, name="initial")
    obs = {DEFAULT_MODALITY: observations}
    mask = {DEFAULT_MODALITY: masks}
    if initial == "previous":
        result = flt(obs, initial=belief, actions=actions, masks=mask)
        smoothed = smooth(flt, result, actions=actions, initial=belief)
        means = torch.cat([smoothed.initial.mean.unsqueeze(1), smoothed.means], dim=1)
        covs = torch.cat([smoothed.initial.covariance.unsqueeze(1), smoothed.covariances], dim=1)
        cross = torch.cat(
            [smoothed.initial_cross_covariance.unsqueeze(1), smoothed.cross_covariances], dim=1
        )
        return _Moments(means, covs, cross, slice(1, None), result.log_likelihood.sum())
    # x_0 ~ N(m0, P0) directly: fuse y_0 into the initial belief, then filter the rest from there.
    first = flt.update(
        belief,
        {DEFAULT_MODALITY: observations[:, 0]},
        {DEFAULT_MODALITY: masks[:, 0]},
        flt.sensors,
    )
    means, covs = [first.belief.mean.unsqueeze(1)], [first.belief.covariance.unsqueeze(1)]
    log_lik = first.log_likelihood.sum()
    if observations.shape[1] > 1:
        rest = flt(
            {DEFAULT_MODALITY: observations[:, 1:]},
            initial=first.belief,
            actions=None if actions is None else actions[:, 1:],
            masks={DEFAULT_MODALITY: masks[:, 1:]},
        )
        means.append(rest.means)
        covs.append(rest.covariances)
        log_lik = log_lik + rest.log_likelihood.sum()
    filtered = FilterResult(torch.cat(means, dim=1), torch.cat(covs, dim=1), step_time_s=0.0)
    smoothed = smooth(flt, filtered, actions=actions)
    return _Moments(
        smoothed.means, smoothed.covariances, smoothed.cross_covariances, slice(0, None), log_lik
    )


def _outer(a: Tensor, b: Tensor) -> Tensor:
    return a.unsqueeze(-1) * b.unsqueeze(-2)


def _m_step(
    params: dict[str, Tensor],
    moments: _Moments,
    observations: Tensor,
    masks: Tensor,
    chain_actions: Tensor | None,
    control: Tensor | None,
    fit: frozenset[str],
) -> dict[str, Tensor]:
    """Closed-form maximisers, in pykalman's order (H, R, A, Q, m0, P0: each uses those before it)."""
    new = dict(params)
    mu, V, C = moments.means, moments.covariances, moments.cross
    second = V + _outer(mu, mu)  # E[z z^T] [B, N, D, D]
    obs_mu, obs_second, obs_V = (
        mu[:, moments.observed],
        second[:, moments.observed],
        V[:, moments.observed],
    )
    weight = masks.to(mu.dtype)  # [B, T]: masked steps carry no observation statistics
    if "H" in fit:
        yx = torch.einsum("bt,bti,btj->ij", weight, observations, obs_mu)
        xx = torch.einsum("bt,btij->ij", weight, obs_second)
        new["H"] = torch.linalg.solve(xx, yx.mT).mT
    if "R" in fit:
        H = new["H"]
        err = observations - obs_mu @ H.mT
        spread = _outer(err, err) + H @ obs_V @ H.mT
        new["R"] = symmetrize(torch.einsum("bt,btij->ij", weight, spread) / weight.sum())
    prev_mu, next_mu = mu[:, :-1], mu[:, 1:]
    drive = None if chain_actions is None else chain_actions @ control.mT  # B u, [B, N-1, D]
    if "A" in fit:
        target = C + _outer(next_mu, prev_mu)  # E[z_{k+1} z_k^T]
        if drive is not None:
            target = target - _outer(drive, prev_mu)
        new["A"] = torch.linalg.solve(second[:, :-1].sum(dim=(0, 1)), target.sum(dim=(0, 1)).mT).mT
    if "Q" in fit:
        A = new["A"]
        err = next_mu - prev_mu @ A.mT
        if drive is not None:
            err = err - drive
        ac = A @ C.mT
        spread = _outer(err, err) + A @ V[:, :-1] @ A.mT + V[:, 1:] - ac - ac.mT
        new["Q"] = symmetrize(spread.mean(dim=(0, 1)))
    if "m0" in fit:
        new["m0"] = mu[:, 0].mean(dim=0)
    if "P0" in fit:
        dev = mu[:, 0] - new["m0"]
        new["P0"] = symmetrize((V[:, 0] + _outer(dev, dev)).mean(dim=0))
    return new


def fit_linear_gaussian_em(
    observations: Tensor,
    *,
    A: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    m0: Tensor,
    P0: Tensor,
    iterations: int,
    fit: Sequence[str] = ("Q", "R"),
    masks: Tensor | None = None,
    actions: Tensor | None = None,
    control: Tensor | None = None,
    initial: str = "previous",
) -> EMResult:
    """Maximum-likelihood parameters of ``x_t = A x_{t-1} + B a_t + w``, ``y_t = H x_t + v`` by EM.

    Args:
        observations: [B, T, Dz], B independent sequences of the same system.
        A: starting transition [D, D].
        H: starting observation matrix [Dz, D].
        Q: starting process noise [D, D].
        R: starting measurement noise [Dz, Dz].
        m0: starting mean [D] of the initial belief.
        P0: starting covariance [D, D] of the initial belief.
        iterations: EM iterations (each one filter, one smoother pass and one M-step).
        fit: the parameters to fit, among ``"A", "H", "Q", "R", "m0", "P0"``; the others stay.
        masks: [B, T] bool; false marks a missing observation (it carries no statistics).
        actions: [B, T, Da] with ``control`` B [D, Da] (kept fixed): the known input.
        initial: ``"previous"`` -- the belief is about x_{-1}, as :class:`~filterkit.Filter`'s
            ``initial`` (the fitted model plugs straight into a filter); ``"first"`` -- about x_0,
            the convention of pykalman and dynamax.

    Returns:
        :class:`EMResult` with the fitted parameters and ``log_likelihoods`` [iterations + 1].
        Computed in the observations' dtype (use float64).
    """
    if not isinstance(initial, str) or initial not in INITIAL_CONVENTIONS:
        raise ValueError(f"initial: expected one of {list(INITIAL_CONVENTIONS)}, got {initial!r}")
    check_positive_int("iterations", iterations)
    if isinstance(fit, str) or not all(name in EM_PARAMETERS for name in fit):
        raise ValueError(
            f"fit: expected a sequence of names among {list(EM_PARAMETERS)}, got {fit!r}"
        )
    sizes: dict[str, int] = {}
    obs = check_tensor("observations", observations, ("B", "T", "Dz"), sizes=sizes)
    if not obs.is_floating_point():
        raise ValueError(f"observations: expected a floating-point tensor, got {obs.dtype}")
    like = {"dtype": obs.dtype, "device": obs.device}
    params: dict[str, Tensor] = {}
    for name, value, shape in (
        ("A", A, ("D", "D")),
        ("H", H, ("Dz", "D")),
        ("Q", Q, ("D", "D")),
        ("R", R, ("Dz", "Dz")),
        ("m0", m0, ("D",)),
        ("P0", P0, ("D", "D")),
    ):
        params[name] = check_tensor(name, value, shape, sizes=sizes, **like)
    for name in ("Q", "R", "P0"):
        check_covariance(name, params[name])
    batch, steps = obs.shape[:2]
    if masks is None:
        masks = torch.ones(batch, steps, dtype=torch.bool, device=obs.device)
    check_tensor("masks", masks, ("B", "T"), dtype=torch.bool, device=obs.device, sizes=sizes)
    # Missing observations may hold NaN: keep them out of the statistics (their weight is 0).
    obs = torch.where(masks.unsqueeze(-1), obs, torch.zeros((), **like))
    if (actions is None) != (control is None):
        raise ValueError(
            "actions, control: expected both (inputs [B, T, Da] and B [D, Da]) or neither, "
            f"got actions={'a tensor' if actions is not None else None}, "
            f"control={'a tensor' if control is not None else None}"
        )
    if actions is not None:
        check_tensor("control", control, ("D", "Da"), sizes=sizes, **like)
        check_tensor("actions", actions, ("B", "T", "Da"), sizes=sizes, **like)
    # The transition into chain state k+1 is driven by: actions[:, k] (chain x_-1 .. x_{T-1}) or
    # actions[:, k+1] (chain x_0 .. x_{T-1}).
    chain_actions = None
    if actions is not None:
        chain_actions = actions if initial == "previous" else actions[:, 1:]
    chosen = frozenset(fit)
    log_liks = []
    with torch.no_grad():
        for _ in range(iterations):
            moments = _e_step(params, obs, masks, actions, control, initial)
            log_liks.append(moments.log_likelihood)
            params = _m_step(params, moments, obs, masks, chain_actions, control, chosen)
        log_liks.append(_e_step(params, obs, masks, actions, control, initial).log_likelihood)
    return EMResult(**params, log_likelihoods=torch.stack(log_liks), initial=initial)


class LogLikelihoodObjective(nn.Module):
    """Gradient-based maximum likelihood of any filter's parameters, trainable by the Trainer.

    The loss of a window [B, W, ...] is ``-log p(y_0 .. y_{W-1}) / (B W)``, the negative
    log-likelihood per sequence and step, from :attr:`FilterResult.log_likelihood` (exact for the
    Kalman filter, the Gaussian approximation for EKF/UKF). Gradients reach every parameter of the
    filter's process model and sensors that requires them (e.g. an ``nn.Parameter`` standing for a
    noise scale).

    Args:
        flt: the :class:`~filterkit.Filter` whose parameters are fitted.
        initial: the initial belief of every window (a Gaussian about x_{-1}), or a function of
            the window's :class:`~filterkit.Sequences` returning one (e.g. built from the first
            true state of the window).
        name: recorded in :meth:`config` (a checkpoint's ``config.json``); this wrapper is not
            rebuilt from it -- build the filter again and load the state dict.
    """

    def __init__(
        self,
        flt: Filter,
        *,
        initial: Gaussian | Callable[[Sequences], Gaussian],
        name: str = "log_likelihood",
    ) -> None:
        super().__init__()
        if not isinstance(flt, Filter):
            raise TypeError(f"flt: expected a filterkit.Filter, got {type(flt).__name__}")
        if not isinstance(initial, Gaussian) and not callable(initial):
            raise TypeError(
                f"initial: expected a Gaussian or a function of the window, got {type(initial).__name__}"
            )
        self.filter = flt
        self.initial = initial
        self.name = name

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None, **options: Any
    ) -> Tensor:
        """Negative log-likelihood per sequence and step of ``batch`` (a scalar)."""
        initial = self.initial(batch) if callable(self.initial) else self.initial
        result = self.filter(
            batch.observations,
            initial=initial,
            actions=batch.actions,
            masks=batch.masks or None,
            generator=generator,
        )
        if result.log_likelihood is None:
            raise ValueError(
                f"flt: its update rule {type(self.filter.update).__name__} gives no log-likelihood"
            )
        steps = next(iter(batch.observations.values())).shape[1]
        return -result.log_likelihood.sum() / (result.batch_size * steps)

    def config(self) -> dict[str, Any]:
        """What a checkpoint records: the objective's name and the filter's parts (not rebuildable)."""
        return {
            "objective": self.name,
            "process_model": type(self.filter.process_model).__name__,
            "update": type(self.filter.update).__name__,
        }
