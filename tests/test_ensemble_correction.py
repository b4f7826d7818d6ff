"""One ensemble Kalman correction serves the EnKF, the latent EnKF and the BROAD dEnKF: its
Woodbury path (diagonal R, E <= Dz) equals the dense K = P_xz (P_zz + R)^-1."""

from __future__ import annotations

import pytest
import torch

from filterkit.updates.ensemble import ensemble_kalman_correction


def test_woodbury_and_dense_paths_agree_with_the_textbook_gain():
    g = torch.Generator().manual_seed(0)
    members = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)  # E = 5 members, D = 4
    projected = torch.randn(3, 5, 7, generator=g, dtype=torch.float64)  # Dz = 7 > E
    targets = torch.randn(3, 5, 7, generator=g, dtype=torch.float64)
    variances = 0.1 + torch.rand(3, 7, generator=g, dtype=torch.float64)
    a = members - members.mean(1, keepdim=True)
    s = projected - projected.mean(1, keepdim=True)
    p_xz = a.mT @ s / 4
    p_zz = s.mT @ s / 4
    gain = p_xz @ torch.linalg.inv(p_zz + torch.diag_embed(variances))
    expected = (targets - projected) @ gain.mT
    woodbury, k, cov = ensemble_kalman_correction(a, s, targets - projected, variances)
    assert cov is None  # the Woodbury path never forms the Dz x Dz innovation covariance
    torch.testing.assert_close(woodbury, expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(k, gain, rtol=1e-10, atol=1e-12)
    dense, k_dense, cov = ensemble_kalman_correction(
        a, s, targets - projected, torch.diag_embed(variances)
    )
    torch.testing.assert_close(dense, expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cov, p_zz + torch.diag_embed(variances))
    square = a[..., :4]
    _, diagonal, _ = ensemble_kalman_correction(
        a, square, targets[..., :4], variances[:, :4], gain="diagonal"
    )
    full = (
        a.mT
        @ square
        / 4
        @ torch.linalg.inv(square.mT @ square / 4 + torch.diag_embed(variances[:, :4]))
    )
    torch.testing.assert_close(diagonal, full.diagonal(dim1=-2, dim2=-1), rtol=1e-10, atol=1e-12)
    assert ensemble_kalman_correction(a, s, targets - projected, variances, gain="none")[1] is None
    with pytest.raises(ValueError, match="gain"):
        ensemble_kalman_correction(a, s, targets - projected, variances, gain="diag")


def test_diagonal_localization_is_the_schur_product_with_the_identity():
    # K = (P_xz ∘ I) (P_zz ∘ I + R)^-1, formed densely, with fewer members than dimensions.
    g = torch.Generator().manual_seed(2)
    members = torch.randn(3, 4, 6, generator=g, dtype=torch.float64)  # E = 4, D = Dz = 6
    projected = members + 0.3 * torch.randn(3, 4, 6, generator=g, dtype=torch.float64)
    targets = torch.randn(3, 4, 6, generator=g, dtype=torch.float64)
    variances = 0.1 + torch.rand(3, 6, generator=g, dtype=torch.float64)
    a = members - members.mean(1, keepdim=True)
    s = projected - projected.mean(1, keepdim=True)
    eye = torch.eye(6, dtype=torch.float64)
    p_xz = (a.mT @ s / 3) * eye
    p_zz = (s.mT @ s / 3) * eye
    innovation_cov = p_zz + torch.diag_embed(variances)
    gain = p_xz @ torch.linalg.inv(innovation_cov)
    corrections, k, cov = ensemble_kalman_correction(
        a, s, targets - projected, variances, gain="full", localization="diagonal"
    )
    torch.testing.assert_close(corrections, (targets - projected) @ gain.mT, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(k, gain, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(cov, innovation_cov, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="localization: 'diagonal' pairs"):
        ensemble_kalman_correction(
            a, s[..., :5], targets[..., :5], variances[:, :5], localization="diagonal"
        )
    with pytest.raises(ValueError, match="localization"):
        ensemble_kalman_correction(a, s, targets, variances, localization="banded")
