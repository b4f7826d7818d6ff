"""The ensemble Kalman update with perturbed observations (EnKF), and the one correction every
ensemble Kalman gain applies (:func:`ensemble_kalman_correction`: this rule, the latent EnKF of
α-MDF's comparison, the BROAD dEnKF on quaternion members)."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import check_choice
from ..beliefs import Ensemble, symmetrize
from ..circular import about_circular_mean
from ..models.base import MeasurementModel
from ..rowwise import apply_rowwise
from .base import EnsembleRule, UpdateOutput, step_noise
from .densities import gaussian_log_density

LOCALIZATIONS = ("none", "diagonal")
"""Covariance localisations of :func:`ensemble_kalman_correction`."""


def ensemble_kalman_correction(
    anomalies: Tensor,
    spread: Tensor,
    innovations: Tensor,
    noise: Tensor,
    *,
    gain: str = "full",
    localization: str = "none",
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """The ensemble Kalman correction of every member.

    Args:
        anomalies: the members minus their mean [B, E, D] (the state part the gain corrects).
        spread: their predicted observations h(x_e) minus the mean prediction [B, E, Dz].
        innovations: each member's perturbed observation minus its prediction [B, E, Dz] (or
            [B, 1, Dz] when every member sees the same).
        noise: R as [B, Dz, Dz], or its diagonal [B, Dz].
        gain: return the gain 'full' [B, D, Dz], its 'diagonal' [B, D] (D = Dz) or 'none'.
        localization: 'none', or 'diagonal' (D = Dz, R diagonal): covariance localisation by
            the Schur product of ``P_xz`` and ``P_zz`` with the identity, so that component i is
            corrected by observation component i alone, ``K = diag(P_xz,ii / (P_zz,ii + r_i))``.
            With fewer members than dimensions the sample cross-covariances between components
            are mostly sampling noise (of order 1 / sqrt(E - 1) in correlation); localised, they
            are not used.

    ``K = P_xz (P_zz + R)^-1`` with ``P_xz = A^T HA / (E-1)``, ``P_zz = HA^T HA / (E-1)``; the
    corrections are ``innovations K^T`` [B, E, D]. With a diagonal R and no more members than
    observation dimensions, the Woodbury identity ``K = C_x^T G^-1 C_z R^-1`` with
    ``C = A / sqrt(E-1)`` and ``G = I_E + C_z R^-1 C_z^T`` (E x E, eigenvalues >= 1, a Cholesky
    that cannot fail) replaces the Dz x Dz solve: O(E^2 Dz) per step. Returns the corrections,
    the gain (None for 'none') and the innovation covariance ``P_zz + R`` [B, Dz, Dz] (None on the
    Woodbury path, which never forms it).
    """
    check_choice("gain", gain, ("full", "diagonal", "none"))
    check_choice("localization", localization, LOCALIZATIONS)
    count = anomalies.shape[1]
    if localization == "diagonal":
        if anomalies.shape[-1] != spread.shape[-1] or noise.dim() != 2:
            raise ValueError(
                "localization: 'diagonal' pairs state and observation components, expected "
                f"D = Dz and a diagonal R [B, Dz], got D {anomalies.shape[-1]}, Dz "
                f"{spread.shape[-1]} and R {list(noise.shape)}"
            )
        cross = (anomalies * spread).sum(dim=1) / (count - 1)  # diag P_xz [B, D]
        variances = spread.square().sum(dim=1) / (count - 1) + noise  # diag (P_zz + R)
        diagonal = cross / variances
        corrections = innovations * diagonal.unsqueeze(1)
        kept = (
            None
            if gain == "none"
            else diagonal
            if gain == "diagonal"
            else torch.diag_embed(diagonal)
        )
        return corrections, kept, torch.diag_embed(variances)
    c_x = anomalies / (count - 1) ** 0.5
    c_z = spread / (count - 1) ** 0.5
    if noise.dim() == 2 and count <= spread.shape[-1]:
        scaled = c_z / noise.unsqueeze(1)  # C_z R^-1
        eye = torch.eye(count, dtype=c_z.dtype, device=c_z.device)
        factor = torch.linalg.cholesky(eye + scaled @ c_z.mT)  # G
        projected = (innovations / noise.unsqueeze(1)) @ c_z.mT  # [B, E_in, E]
        solved = torch.cholesky_solve(projected.mT, factor)  # G^-1 (...)^T: [B, E, E_in]
        corrections = solved.mT @ c_x
        if gain == "none":
            return corrections, None, None
        if gain == "diagonal":
            return corrections, (c_x * torch.cholesky_solve(scaled, factor)).sum(dim=1), None
        return corrections, c_x.mT @ torch.cholesky_solve(scaled, factor), None
    covariance = torch.diag_embed(noise) if noise.dim() == 2 else noise
    innovation_cov = symmetrize(c_z.mT @ c_z + covariance)
    full = torch.linalg.solve(innovation_cov, (c_x.mT @ c_z).mT).mT  # symmetric S: K = P_xz S^-1
    kept = (
        None if gain == "none" else full.diagonal(dim1=-2, dim2=-1) if gain == "diagonal" else full
    )
    return innovations @ full.mT, kept, innovation_cov


class EnsembleKalmanUpdate(EnsembleRule):
    """EnKF gain from sample covariances; each member is updated towards its own perturbed observation.

    ``K = P_xz (P_zz + R)^-1`` with ``P_xz = A (HA)^T / (E-1)``, ``P_zz = HA (HA)^T / (E-1)``, and
    member i moves by ``K (y + e_i - h(x_i))``, ``e_i ~ N(0, R)``.
    """

    wraps_innovations = True

    def __init__(self, *, ensemble_size: int = 100) -> None:
        super().__init__(ensemble_size)

    def update_one(
        self,
        prior: Ensemble,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator=None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """Perturbed-observation EnKF update of every member [B, E, D] with ``observation`` [B, Dz].

        The gain comes from the ensemble's cross-covariances; the log-likelihood [B] is that of the
        innovation under the ensemble's innovation covariance; diagnostics ``innovation`` [B, Dz],
        ``innovation_covariance`` [B, Dz, Dz] and ``gain`` [B, D, Dz].
        """
        members = prior.members
        # Angles known modulo 2 pi: every member's reading on the branch within pi of their
        # circular mean, so that readings straddling the cut at pi have their mean and spread.
        projected = about_circular_mean(
            apply_rowwise(sensor, members, with_action=False), sensor.wrapped_observations
        )  # [B, E, Dz]
        noise = step_noise(sensor, prior.mean, noise)
        predicted = projected.mean(1)
        chol = torch.linalg.cholesky(noise)
        perturbation = torch.randn(
            projected.shape, dtype=members.dtype, device=members.device, generator=generator
        )
        perturbed = observation.unsqueeze(1) + perturbation @ chol.mT
        corrections, gain, innovation_cov = ensemble_kalman_correction(
            members - members.mean(1, keepdim=True),
            projected - predicted.unsqueeze(1),
            sensor.innovation(perturbed, projected),
            noise,
        )
        residual = sensor.innovation(observation, predicted)
        return UpdateOutput(
            Ensemble(members + corrections),
            gaussian_log_density(residual, innovation_cov),
            {"innovation": residual, "innovation_covariance": innovation_cov, "gain": gain},
        )
