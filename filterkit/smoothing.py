"""Fixed-interval smoothing over a :class:`~filterkit.FilterResult`: Rauch-Tung-Striebel smoothers.

:func:`smooth` turns the filtered moments p(x_t | y_0..y_t) of any Gaussian filter into the smoothed
moments p(x_t | y_0..y_{T-1}), batch first::

    result = ekf(observations, initial=initial, actions=actions)
    smoothed = smooth(ekf, result, actions=actions)          # smoothed.means [B, T, D]

The smoother needs, per step, the filtered moments (in the result) and the one-step prediction from
them. It recomputes that prediction from the filtered posterior with the process model (the
exact A of a linear model; the Jacobian at the filtered mean for the extended form; sigma points of
the filtered Gaussian for Särkkä's unscented form), so it works for every path that produced the
result: the general loop, the shared-covariance fast path, the filterpy adapters. Predictions depend
on the filtered moments only, so all of them are computed in one batched call; the backward
recursion is then a few small products per step. A masked step's filtered posterior is already
the prediction, so masks need nothing here.

Time convention (that of :class:`~filterkit.Filter`): ``actions[:, t]`` drives the transition
into step t, so the step from t to t+1 uses ``actions[:, t + 1]``; the filter's ``initial`` belief
is about x_{-1}, and passing it to :func:`smooth` also smooths x_{-1} (what EM needs to refit it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import check_tensor
from .beliefs import Ensemble, Gaussian, sample_covariance, symmetrize
from .filter import Filter
from .models.base import ProcessModel
from .prediction import (
    LinearizedPrediction,
    SamplePrediction,
    UnscentedPrediction,
)
from .result import FilterResult
from .rowwise import apply_rowwise, batched_noise
from .sigma_points import MerweScaledSigmaPoints

METHODS = ("auto", "extended", "unscented", "ensemble")


@dataclass
class SmootherResult:
    """A smoothed trajectory, batch first.

    * ``means`` [B, T, D], ``covariances`` [B, T, D, D]: moments of p(x_t | all observations).
    * ``gains`` [B, T-1, D, D]: the smoother gains G_t = C_t P_{t+1|t}^-1 (``C_t`` the cross
      covariance of x_t and x_{t+1} given y_0..y_t).
    * ``cross_covariances`` [B, T-1, D, D]: Cov(x_{t+1}, x_t | all) = P_{t+1|T} G_t^T, the lag-one
      covariances EM needs.
    * ``predicted_means`` [B, T-1, D], ``predicted_covariances`` [B, T-1, D, D]: the one-step
      predictions of x_{t+1} from the filtered x_t that the recursion used.
    * ``initial``: the smoothed belief about x_{-1} (when the filter's initial belief was given),
      with ``initial_gain`` [B, D, D] and ``initial_cross_covariance`` [B, D, D] = Cov(x_0, x_{-1} | all).
    * ``method``: ``"extended"``, ``"unscented"`` or ``"ensemble"``, the form that ran.
    * ``members`` [B, T, E, D]: the smoothed ensemble (the ensemble form only).

    Where the filter shared one covariance recursion over the batch, the covariance-like tensors
    are expanded views of one [1, ...] recursion (read them, do not write into them).
    """

    means: Tensor
    covariances: Tensor
    gains: Tensor
    cross_covariances: Tensor
    predicted_means: Tensor
    predicted_covariances: Tensor
    method: str
    initial: Gaussian | None = None
    initial_gain: Tensor | None = None
    initial_cross_covariance: Tensor | None = None
    members: Tensor | None = None

    @property
    def batch_size(self) -> int:
        """B."""
        return self.means.shape[0]

    @property
    def steps(self) -> int:
        """T."""
        return self.means.shape[1]


def _resolve(
    model: Filter | ProcessModel, method: str, sigma_points: MerweScaledSigmaPoints | None
) -> tuple[ProcessModel, str, MerweScaledSigmaPoints | None]:
    """The process model, the smoother form and the sigma points (for the unscented form)."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, got {method!r}")
    if isinstance(model, Filter):
        process, prediction = model.process_model, model.prediction
        if method == "auto":
            if isinstance(prediction, UnscentedPrediction):
                method = "unscented"
                sigma_points = sigma_points or prediction.sigma_points
            elif isinstance(prediction, LinearizedPrediction):
                method = "extended"
            elif isinstance(prediction, SamplePrediction) and model.update.belief_type is Ensemble:
                method = "ensemble"
            elif isinstance(prediction, SamplePrediction):
                raise ValueError(
                    "model: a particle filter has no Gaussian prediction to smooth with; "
                    "pass method='extended' or 'unscented' to smooth its moments with the process model"
                )
            else:
                raise ValueError(
                    f"model: cannot pick a smoother for prediction rule {type(prediction).__name__}; "
                    "pass method='extended' or 'unscented'"
                )
        elif method == "unscented" and sigma_points is None:
            sigma_points = getattr(prediction, "sigma_points", None)
    elif isinstance(model, ProcessModel):
        process = model
        method = "extended" if method == "auto" else method
    else:
        raise TypeError(f"model: expected a Filter or a ProcessModel, got {type(model).__name__}")
    if method == "unscented":
        if sigma_points is None:
            sigma_points = MerweScaledSigmaPoints(process.state_dim)
        if not isinstance(sigma_points, MerweScaledSigmaPoints):
            raise TypeError(
                f"sigma_points: expected MerweScaledSigmaPoints, got {type(sigma_points).__name__}"
            )
        if sigma_points.dim != process.state_dim:
            raise ValueError(
                f"sigma_points: expected points for state dimension {process.state_dim} "
                f"(the process model's), got {sigma_points.dim}"
            )
    return process, method, sigma_points


def _predict_with_cross(
    process: ProcessModel,
    method: str,
    points: MerweScaledSigmaPoints | None,
    mean: Tensor,
    cov: Tensor,
    action: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """One-step prediction of rows ``mean`` [N, D], ``cov`` [N, D, D] with ``action`` [N, Da].

    Returns the predicted mean [N, D], covariance [N, D, D] and the cross covariance
    Cov(x_t, x_{t+1}) [N, D, D]: the quantities of :class:`~filterkit.LinearizedPrediction` and
    :class:`~filterkit.UnscentedPrediction` (same formulas, same sigma points) plus the cross term
    those rules have no reason to return.
    """
    rows = mean.shape[0]
    noise = batched_noise(process.noise_covariance(mean, action), rows).to(cov.dtype)
    if method == "extended":
        predicted, jac = process.linearize(mean, action)
        jac = jac.to(cov.dtype)
        cross = cov @ jac.mT
        return predicted, symmetrize(jac @ cross + noise), cross
    sigmas = points.points(mean, cov)  # [N, S, D]
    propagated = apply_rowwise(process, sigmas, action, with_action=True)
    predicted, pred_cov, deviations = points.transform(propagated, noise=noise)
    _, wc = points.weights(sigmas)
    cross = ((sigmas - mean.unsqueeze(1)) * wc[:, None]).mT @ deviations
    return predicted, symmetrize(pred_cov), cross


def _check_inputs(
    process: ProcessModel,
    result: FilterResult,
    actions: Tensor | None,
    initial: Gaussian | None,
) -> Gaussian | None:
    """Validate the result, the actions and the initial belief; return the initial, batched."""
    if not isinstance(result, FilterResult):
        raise TypeError(f"result: expected a FilterResult, got {type(result).__name__}")
    dim = process.state_dim
    sizes: dict[str, int] = {}
    means = check_tensor("result.means", result.means, ("B", "T", dim), sizes=sizes)
    check_tensor(
        "result.covariances",
        result.covariances,
        ("B", "T", dim, dim),
        device=means.device,
        sizes=sizes,
    )
    if process.action_dim > 0:
        if actions is None:
            raise ValueError(
                f"actions: the process model takes a {process.action_dim}-d action, "
                f"expected [B, T, {process.action_dim}] (those given to the filter), got None"
            )
        check_tensor(
            "actions",
            actions,
            ("B", "T", process.action_dim),
            dtype=means.dtype,
            device=means.device,
            sizes=sizes,
        )
    elif actions is not None:
        raise ValueError(
            f"actions: the process model takes no action, expected None, got shape {list(actions.shape)}"
        )
    if initial is None:
        return None
    if not isinstance(initial, Gaussian):
        raise TypeError(
            f"initial: expected the filter's initial Gaussian (about x_-1), got {type(initial).__name__}"
        )
    initial = Gaussian.create(
        initial.mean.to(means.device),
        initial.covariance.to(means.device),
        batch_size=means.shape[0],
        name="initial",
    )
    if initial.dim != dim:
        raise ValueError(f"initial: expected state dimension {dim}, got {initial.dim}")
    return initial


def _is_shared(cov: Tensor) -> bool:
    """True when ``cov`` [B, ...] is one tensor expanded over the batch (the shared-covariance path)."""
    return cov.shape[0] == 1 or cov.stride(0) == 0


def smooth(
    model: Filter | ProcessModel,
    result: FilterResult,
    *,
    actions: Tensor | None = None,
    initial: Gaussian | None = None,
    method: str = "auto",
    sigma_points: MerweScaledSigmaPoints | None = None,
) -> SmootherResult:
    """Rauch-Tung-Striebel smoothing of a filtered trajectory.

    Args:
        model: the :class:`~filterkit.Filter` that produced ``result`` (its process model, and its
            prediction rule picks the form), or a bare process model (the filterpy adapters' results).
        result: the filtered trajectory, ``means`` [B, T, D] and ``covariances`` [B, T, D, D].
        actions: [B, T, Da], the actions given to the filter (``actions[:, t]`` drives step t).
        initial: the filter's initial belief about x_{-1} (mean [D] or [B, D]); when given, x_{-1} is
            smoothed too (``SmootherResult.initial``).
        method: ``"extended"`` (the Kalman RTS smoother for linear models, the extended RTS
            smoother linearised at the filtered means otherwise), ``"unscented"`` (Särkkä's
            unscented RTS smoother), ``"ensemble"`` (the ensemble RTS smoother over the filtered
            and predicted members; run the filter with ``keep_samples=True, keep_priors=True``) or
            ``"auto"``: the form matching the filter's prediction rule (ensemble filters get the
            ensemble form), ``"extended"`` for a bare process model.
        sigma_points: the unscented form's points (default: the filter's, else Merwe's defaults).

    Returns:
        A :class:`SmootherResult`; everything is differentiable with respect to the filtered
        moments and the process model's parameters.
    """
    process, method, points = _resolve(model, method, sigma_points)
    initial = _check_inputs(process, result, actions, initial)
    if method == "ensemble":
        if initial is not None:
            raise ValueError(
                "initial: the ensemble smoother smooths the kept members x_0..x_{T-1}; x_{-1} has "
                "none, expected None"
            )
        return _ensemble_smooth(process, result)
    means, covs = result.means, result.covariances
    batch, steps, dim = means.shape
    # The transitions the recursion smooths across: t -> t+1 inside the result, and x_{-1} -> x_0
    # in front of them when the initial belief is given.
    from_means, from_covs = means[:, :-1], covs[:, :-1]
    step_actions = None if actions is None else actions[:, 1:]
    if initial is not None:
        from_means = torch.cat([initial.mean.unsqueeze(1).to(means.dtype), from_means], dim=1)
        from_covs = torch.cat(
            [initial.covariance.unsqueeze(1).to(covs.dtype).expand(batch, 1, dim, dim), from_covs],
            dim=1,
        )
        step_actions = actions
    links = from_means.shape[1]
    if links == 0:
        empty = means.new_zeros(batch, 0, dim, dim)
        return SmootherResult(means, covs, empty, empty, means[:, :0], empty.to(covs.dtype), method)

    flat_actions = None if step_actions is None else step_actions.reshape(batch * links, -1)
    shared = (
        process.is_linear
        and _is_shared(covs)
        and (initial is None or _is_shared(initial.covariance))
    )
    if shared:
        # One linear model and one covariance recursion for the whole batch: the covariance half
        # (predicted covariances, cross terms, gains) runs on a batch of one; only means are batched.
        # For a linear model the unscented transform is exact, so its mean prediction is f(m) too.
        one_action = None if flat_actions is None else step_actions[0]
        _, pred_cov, cross = _predict_with_cross(
            process, method, points, from_means[0], from_covs[0], one_action
        )
        pred_mean = process(from_means.reshape(batch * links, dim), flat_actions)
        pred_cov, cross = pred_cov.unsqueeze(0), cross.unsqueeze(0)  # [1, L, D, D]
    else:
        pred_mean, pred_cov, cross = _predict_with_cross(
            process,
            method,
            points,
            from_means.reshape(batch * links, dim),
            from_covs.reshape(batch * links, dim, dim),
            flat_actions,
        )
        pred_cov = pred_cov.reshape(batch, links, dim, dim)
        cross = cross.reshape(batch, links, dim, dim)
    pred_mean = pred_mean.reshape(batch, links, dim)
    # G = C P^-1 with P symmetric: G^T = P^-1 C^T, one batched solve for every link at once.
    gains = torch.linalg.solve(pred_cov, cross.mT).mT
    mean_gains = gains.to(means.dtype)
    cov_batch = pred_cov.shape[0]
    cov_from = from_covs[:1] if shared else from_covs

    smoothed_mean, smoothed_cov = means[:, -1], covs[:cov_batch, -1]
    out_means, out_covs, out_cross = [smoothed_mean], [smoothed_cov], []
    for k in range(links - 1, -1, -1):
        gain = gains[:, k]
        out_cross.append(smoothed_cov @ gain.mT)
        smoothed_mean = from_means[:, k] + (
            mean_gains[:, k] @ (smoothed_mean - pred_mean[:, k]).unsqueeze(-1)
        ).squeeze(-1)
        smoothed_cov = symmetrize(cov_from[:, k] + gain @ (smoothed_cov - pred_cov[:, k]) @ gain.mT)
        out_means.append(smoothed_mean)
        out_covs.append(smoothed_cov)
    out_means.reverse()
    out_covs.reverse()
    out_cross.reverse()
    all_means = torch.stack(out_means, dim=1)
    all_covs = torch.stack(out_covs, dim=1)
    all_cross = torch.stack(out_cross, dim=1)

    def batched(value: Tensor) -> Tensor:
        return value.expand(batch, *value.shape[1:]) if shared else value

    offset = 0 if initial is None else 1
    smoothed_initial = initial_gain = initial_cross = None
    if initial is not None:
        smoothed_initial = Gaussian(all_means[:, 0], batched(all_covs[:, 0]))
        initial_gain, initial_cross = batched(gains[:, 0]), batched(all_cross[:, 0])
    return SmootherResult(
        means=all_means[:, offset:],
        covariances=batched(all_covs[:, offset:]),
        gains=batched(gains[:, offset:]),
        cross_covariances=batched(all_cross[:, offset:]),
        predicted_means=pred_mean[:, offset:],
        predicted_covariances=batched(pred_cov[:, offset:]),
        method=method,
        initial=smoothed_initial,
        initial_gain=initial_gain,
        initial_cross_covariance=initial_cross,
    )


def _ensemble_smooth(process: ProcessModel, result: FilterResult) -> SmootherResult:
    """The ensemble RTS smoother (Raanes 2016) over the filtered members [B, T, E, D].

    Backwards from the last step: ``X^s_t = X^a_t + (X^s_{t+1} - X^f_{t+1}) J_t^T`` with the
    filter's own forecast members ``X^f_{t+1}`` of the analysed ``X^a_t`` (member e's forecast is
    what member e's analysis at t+1 started from, which keeps the correction member-wise coherent)
    and the gain ``J_t = C_t P_{t+1}^+`` from the sample cross-covariance of ``X^a_t`` and
    ``X^f_{t+1}`` and the forecast's sample covariance (a pseudo-inverse when E <= D).
    """
    members, forecast = result.members, result.prior_members
    if members is None or forecast is None:
        raise ValueError(
            "result.members / result.prior_members: the ensemble smoother needs the filtered and "
            "the predicted members; run the filter with keep_samples=True, keep_priors=True"
        )
    sizes: dict[str, int] = {}
    batch, steps, count, dim = check_tensor(
        "result.members", members, ("B", "T", "E", process.state_dim), sizes=sizes
    ).shape
    check_tensor("result.prior_members", forecast, ("B", "T", "E", dim), sizes=sizes)
    if count < 2:
        raise ValueError(f"result.members: expected at least 2 members, got {count}")
    links = steps - 1
    analysed, forecast = members[:, :-1], forecast[:, 1:]  # X^a_t and its forecast X^f_{t+1}
    cross = sample_covariance(analysed, forecast)  # [B, L, D, D]
    pred_cov = sample_covariance(forecast)
    gains = cross @ torch.linalg.pinv(pred_cov, hermitian=True)
    smoothed = members[:, -1]
    out = [smoothed]
    for k in range(links - 1, -1, -1):
        smoothed = analysed[:, k] + (smoothed - forecast[:, k]) @ gains[:, k].mT
        out.append(smoothed)
    out.reverse()
    smoothed_members = torch.stack(out, dim=1)  # [B, T, E, D]
    means = smoothed_members.mean(dim=2)
    covs = sample_covariance(smoothed_members)
    # Cov(x_{t+1}, x_t | all)
    lag_one = sample_covariance(smoothed_members[:, 1:], smoothed_members[:, :-1])
    return SmootherResult(
        means=means,
        covariances=covs,
        gains=gains,
        cross_covariances=lag_one,
        predicted_means=forecast.mean(dim=2),
        predicted_covariances=pred_cov,
        method="ensemble",
        members=smoothed_members,
    )
