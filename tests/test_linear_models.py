"""Linear models: python-control discretisation against matrix exponentials, values and validation."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
import torch

from filterkit.models.linear import LinearMeasurementModel, LinearProcessModel

MASS, STIFFNESS, DAMPING, DT = 1.5, 4.0, 0.6, 0.1
A_CONT = np.array([[0.0, 1.0], [-STIFFNESS / MASS, -DAMPING / MASS]])
B_CONT = np.array([[0.0], [1.0 / MASS]])
C = np.array([[1.0, 0.0]])
Q = np.diag([1e-4, 1e-3])
R = np.array([[0.05]])


def mass_spring_damper(feedthrough: float = 0.0) -> control.StateSpace:
    return control.ss(A_CONT, B_CONT, C, [[feedthrough]])


def zoh_truth(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold from one matrix exponential: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    block = np.zeros((3, 3))
    block[:2, :2], block[:2, 2:] = A_CONT, B_CONT
    full = scipy.linalg.expm(block * dt)
    return full[:2, :2], full[:2, 2:]


def random_rows(n: int, dim: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, dim, generator=gen, dtype=torch.float64)


def test_from_control_matches_c2d_and_matrix_exponential():
    model = LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=Q, dt=DT)
    sys_d = control.c2d(mass_spring_damper(), DT, "zoh")
    ad, bd = zoh_truth(DT)
    np.testing.assert_allclose(model.A.numpy(), sys_d.A, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(model.B.numpy(), sys_d.B, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(
        model.A.numpy(), scipy.linalg.expm(A_CONT * DT), rtol=1e-12, atol=1e-14
    )
    np.testing.assert_allclose(model.A.numpy(), ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(model.B.numpy(), bd, rtol=1e-12, atol=1e-14)
    assert (model.state_dim, model.action_dim, model.is_linear) == (2, 1, True)
    assert model.A.dtype == torch.float64
    np.testing.assert_array_equal(model.noise_covariance(None).numpy(), Q)


def test_from_control_float32():
    model = LinearProcessModel.from_control(
        mass_spring_damper(), noise_covariance=Q, dt=DT, dtype=torch.float32
    )
    assert model.A.dtype == model.B.dtype == model.Q.dtype == torch.float32
    np.testing.assert_allclose(model.A.numpy(), scipy.linalg.expm(A_CONT * DT), rtol=1e-6)


def test_forward_jacobian_and_numpy_function():
    model = LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=Q, dt=DT)
    ad, bd = zoh_truth(DT)
    x, u = random_rows(5, 2, seed=0), random_rows(5, 1, seed=1)
    expected = x.numpy() @ ad.T + u.numpy() @ bd.T
    np.testing.assert_allclose(model(x, u).numpy(), expected, rtol=1e-12, atol=1e-14)
    jac = model.jacobian(x, u)
    assert jac.shape == (5, 2, 2)
    np.testing.assert_allclose(jac.numpy(), np.broadcast_to(ad, (5, 2, 2)), rtol=1e-12, atol=1e-14)
    f = model.numpy_function()
    for i in range(5):
        np.testing.assert_allclose(
            f(x[i].numpy(), u[i].numpy()), expected[i], rtol=1e-12, atol=1e-14
        )


def test_action_required_when_there_are_inputs():
    model = LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=Q, dt=DT)
    with pytest.raises(ValueError, match="^action: .*got None"):
        model(random_rows(2, 2, seed=2))


def test_system_without_inputs_has_no_action():
    sys = control.ss(A_CONT, np.zeros((2, 1)), C, [[0.0]])
    model = LinearProcessModel.from_control(sys, noise_covariance=Q, dt=DT)
    assert model.B is None and model.action_dim == 0
    x = random_rows(3, 2, seed=3)
    expected = x.numpy() @ scipy.linalg.expm(A_CONT * DT).T
    np.testing.assert_allclose(model(x).numpy(), expected, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(
        model.numpy_function()(x[0].numpy(), None), expected[0], rtol=1e-12, atol=1e-14
    )


@pytest.mark.parametrize("dt", [None, DT])
def test_discrete_system_passes_through(dt):
    ad, bd = zoh_truth(DT)
    sys = control.ss(ad, bd, C, [[0.0]], DT)
    model = LinearProcessModel.from_control(sys, noise_covariance=Q, dt=dt)
    np.testing.assert_array_equal(model.A.numpy(), ad)
    np.testing.assert_array_equal(model.B.numpy(), bd)


def test_discretisation_errors():
    with pytest.raises(
        ValueError, match="^dt: a continuous-time system needs a positive sampling time, got None"
    ):
        LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=Q)
    with pytest.raises(ValueError, match="^dt: .*positive"):
        LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=Q, dt=-0.1)
    discrete = control.c2d(mass_spring_damper(), DT)
    with pytest.raises(ValueError, match="^dt: the system is already discrete"):
        LinearProcessModel.from_control(discrete, noise_covariance=Q, dt=2 * DT)
    with pytest.raises(TypeError, match="^system: expected a control.StateSpace"):
        LinearProcessModel.from_control(control.tf([1.0], [1.0, 1.0]), noise_covariance=Q, dt=DT)


def test_measurement_from_control():
    model = LinearMeasurementModel.from_control(mass_spring_damper(), noise_covariance=R)
    assert (model.state_dim, model.obs_dim, model.is_linear) == (2, 1, True)
    np.testing.assert_array_equal(model.H.numpy(), C)
    x = random_rows(4, 2, seed=4)
    np.testing.assert_allclose(model(x).numpy(), x.numpy() @ C.T, rtol=1e-14, atol=0.0)
    np.testing.assert_array_equal(model.jacobian(x).numpy(), np.broadcast_to(C, (4, 1, 2)))
    h = model.numpy_function()
    for i in range(4):
        np.testing.assert_allclose(h(x[i].numpy()), x[i].numpy() @ C.T, rtol=1e-14, atol=0.0)
    np.testing.assert_array_equal(model.noise_covariance(x).numpy(), R)


def test_measurement_feedthrough_rejected():
    with pytest.raises(ValueError, match="^system: expected a zero feedthrough"):
        LinearMeasurementModel.from_control(mass_spring_damper(feedthrough=0.5), noise_covariance=R)


def test_constructor_shape_errors():
    eye = torch.eye(2, dtype=torch.float64)
    q = torch.as_tensor(Q)
    with pytest.raises(ValueError, match=r"^transition: expected shape \[3, 3\], got \[2, 3\]"):
        LinearProcessModel(
            torch.zeros(2, 3, dtype=torch.float64),
            noise_covariance=torch.eye(3, dtype=torch.float64),
        )
    with pytest.raises(ValueError, match=r"^control_matrix: expected shape \[2, \*\]"):
        LinearProcessModel(
            eye, noise_covariance=q, control_matrix=torch.zeros(3, 1, dtype=torch.float64)
        )
    with pytest.raises(ValueError, match=r"^control_matrix: expected dtype torch.float64"):
        LinearProcessModel(
            eye, noise_covariance=q, control_matrix=torch.zeros(2, 1, dtype=torch.float32)
        )
    with pytest.raises(ValueError, match=r"^noise_covariance: expected shape \[2, 2\]"):
        LinearProcessModel(eye, noise_covariance=torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^observation: expected a matrix \[Dz, D\]"):
        LinearMeasurementModel(
            torch.ones(2, dtype=torch.float64), noise_covariance=torch.as_tensor(R)
        )
    with pytest.raises(ValueError, match=r"^noise_covariance: expected shape \[1, 1\]"):
        LinearMeasurementModel(torch.as_tensor(C), noise_covariance=eye)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.array([[1.0, 0.2], [0.0, 1.0]]), "symmetric"),
        (np.array([[1.0, 0.0], [0.0, -1e-3]]), "positive-definite"),
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "positive-definite"),
        (np.array([[1.0, 0.0], [0.0, np.nan]]), "finite"),
    ],
)
def test_bad_noise_covariance(bad, message):
    with pytest.raises(ValueError, match=f"^noise_covariance: expected .*{message}"):
        LinearProcessModel.from_control(mass_spring_damper(), noise_covariance=bad, dt=DT)
    with pytest.raises(ValueError, match=f"^noise_covariance: expected .*{message}"):
        LinearMeasurementModel(
            torch.eye(2, dtype=torch.float64), noise_covariance=torch.as_tensor(bad)
        )
