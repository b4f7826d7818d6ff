"""casadi-backed models against an equivalent torch model, autodiff and finite differences (float64)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from filterkit.models.base import autodiff_jacobian
from filterkit.models.casadi import CasadiMeasurementModel, CasadiProcessModel

DT, G, LENGTH, DAMPING = 0.05, 9.81, 1.3, 0.2
Q = torch.diag(torch.tensor([1e-4, 4e-4], dtype=torch.float64))
R = torch.diag(torch.tensor([1e-2, 2e-2, 3e-2], dtype=torch.float64))


def pendulum_casadi(x, u):
    acceleration = -G / LENGTH * ca.sin(x[0]) - DAMPING * x[1] + u[0]
    return ca.vertcat(x[0] + DT * x[1], x[1] + DT * acceleration)


def pendulum_torch(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    acceleration = -G / LENGTH * torch.sin(x[:, 0]) - DAMPING * x[:, 1] + u[:, 0]
    return torch.stack([x[:, 0] + DT * x[:, 1], x[:, 1] + DT * acceleration], dim=-1)


# three outputs for a two-dimensional state, so that a swapped [Dz, D] layout cannot pass
def sensor_casadi(x):
    return ca.vertcat(ca.sin(x[0]), x[0] * x[1], ca.exp(0.5 * x[1]) * x[0] ** 2)


def sensor_torch(x: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [torch.sin(x[:, 0]), x[:, 0] * x[:, 1], torch.exp(0.5 * x[:, 1]) * x[:, 0] ** 2], dim=-1
    )


def make_process(kind=ca.SX) -> CasadiProcessModel:
    x, u = kind.sym("x", 2), kind.sym("u", 1)
    return CasadiProcessModel(x, pendulum_casadi(x, u), action=u, noise_covariance=Q)


def make_sensor(kind=ca.SX) -> CasadiMeasurementModel:
    x = kind.sym("x", 2)
    return CasadiMeasurementModel(x, sensor_casadi(x), noise_covariance=R)


def random_rows(n: int, dim: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 4.0 * torch.rand(n, dim, generator=gen, dtype=torch.float64) - 2.0


def central_differences(fn, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """[N, Do, D] Jacobian of the row-wise ``fn`` by central differences."""
    columns = []
    for j in range(x.shape[1]):
        step = torch.zeros_like(x)
        step[:, j] = eps
        columns.append((fn(x + step) - fn(x - step)) / (2 * eps))
    return torch.stack(columns, dim=-1)


@pytest.fixture(params=[ca.SX, ca.MX], ids=["SX", "MX"])
def kind(request):
    return request.param


# ----- (a) Jacobians: casadi == torch autodiff == finite differences


def test_process_jacobian_matches_autodiff_and_finite_differences(kind):
    model = make_process(kind)
    x, u = random_rows(7, 2, seed=0), random_rows(7, 1, seed=1)
    jac = model.jacobian(x, u)
    assert jac.shape == (7, 2, 2) and jac.dtype == torch.float64
    torch.testing.assert_close(jac, autodiff_jacobian(pendulum_torch, x, u), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(
        jac, central_differences(lambda s: model(s, u), x), rtol=1e-6, atol=1e-9
    )
    # the closed form, so that all three cannot agree on a wrong answer
    expected = torch.zeros(7, 2, 2, dtype=torch.float64)
    expected[:, 0, 0], expected[:, 0, 1], expected[:, 1, 1] = 1.0, DT, 1.0 - DT * DAMPING
    expected[:, 1, 0] = -DT * G / LENGTH * torch.cos(x[:, 0])
    torch.testing.assert_close(jac, expected, rtol=1e-12, atol=1e-14)


def test_measurement_jacobian_matches_autodiff_and_finite_differences(kind):
    model = make_sensor(kind)
    x = random_rows(6, 2, seed=2)
    jac = model.jacobian(x)
    assert jac.shape == (6, 3, 2)
    torch.testing.assert_close(jac, autodiff_jacobian(sensor_torch, x), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(jac, central_differences(model, x), rtol=1e-6, atol=1e-9)


def test_jacobian_cache_serves_each_batch_size():
    model = make_sensor()
    for n, seed in [(5, 3), (1, 4), (5, 5), (9, 6)]:
        x = random_rows(n, 2, seed)
        torch.testing.assert_close(
            model.jacobian(x), autodiff_jacobian(sensor_torch, x), rtol=1e-12, atol=1e-14
        )
        torch.testing.assert_close(model(x), sensor_torch(x), rtol=1e-13, atol=1e-14)


# ----- (b) forward values and autograd


def test_forward_matches_torch_function(kind):
    x, u = random_rows(8, 2, seed=7), random_rows(8, 1, seed=8)
    torch.testing.assert_close(
        make_process(kind)(x, u), pendulum_torch(x, u), rtol=1e-13, atol=1e-14
    )
    torch.testing.assert_close(make_sensor(kind)(x), sensor_torch(x), rtol=1e-13, atol=1e-14)


def test_autograd_gives_torch_gradients_for_state_and_action():
    model = make_process()
    x, u = random_rows(5, 2, seed=9).requires_grad_(), random_rows(5, 1, seed=10).requires_grad_()
    weights = random_rows(5, 2, seed=11)
    got = torch.autograd.grad((weights * model(x, u)).sum(), (x, u))
    want = torch.autograd.grad((weights * pendulum_torch(x, u)).sum(), (x, u))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-14)
    # d f / d u = [0, dt] for every row
    torch.testing.assert_close(got[1], DT * weights[:, 1:], rtol=1e-13, atol=0.0)


def test_gradient_only_for_inputs_that_ask():
    model = make_process()
    x, u = random_rows(3, 2, seed=12).requires_grad_(), random_rows(3, 1, seed=13)
    (grad,) = torch.autograd.grad(model(x, u).sum(), x)
    # the gradient of the summed outputs is the column sum of the Jacobian
    first = 1.0 - DT * G / LENGTH * torch.cos(x[:, 0])
    expected = torch.stack([first, torch.full_like(first, 1.0 + DT - DT * DAMPING)], dim=-1)
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-14)


def test_float32_rows_come_back_float32():
    x = random_rows(4, 2, seed=14).float().requires_grad_()
    model = make_sensor()
    y = model(x)
    assert y.dtype == torch.float32 and model.jacobian(x).dtype == torch.float32
    y.sum().backward()
    assert x.grad is not None and x.grad.dtype == torch.float32
    torch.testing.assert_close(y, sensor_torch(x.detach()), rtol=1e-5, atol=1e-6)


def test_empty_batch():
    x = torch.zeros(0, 2, dtype=torch.float64)
    assert make_sensor()(x).shape == (0, 3)
    assert make_sensor().jacobian(x).shape == (0, 3, 2)


# ----- (c) gradcheck


def test_gradcheck_process(kind):
    model = make_process(kind)
    x, u = random_rows(4, 2, seed=15).requires_grad_(), random_rows(4, 1, seed=16).requires_grad_()
    assert torch.autograd.gradcheck(model, (x, u))


def test_gradcheck_measurement(kind):
    model = make_sensor(kind)
    assert torch.autograd.gradcheck(model, (random_rows(4, 2, seed=17).requires_grad_(),))


# ----- from_function and uncontrolled models


def test_from_function_matches_expression_model(kind):
    x, u = kind.sym("x", 2), kind.sym("u", 1)
    f = ca.Function("pendulum", [x, u], [pendulum_casadi(x, u)])
    h = ca.Function("sensor", [x], [sensor_casadi(x)])
    process = CasadiProcessModel.from_function(f, noise_covariance=Q)
    sensor = CasadiMeasurementModel.from_function(h, noise_covariance=R)
    assert (process.state_dim, process.action_dim, sensor.obs_dim) == (2, 1, 3)
    xs, us = random_rows(5, 2, seed=18), random_rows(5, 1, seed=19)
    torch.testing.assert_close(process(xs, us), pendulum_torch(xs, us), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(
        process.jacobian(xs, us), make_process().jacobian(xs, us), rtol=1e-13, atol=1e-14
    )
    torch.testing.assert_close(
        sensor.jacobian(xs), autodiff_jacobian(sensor_torch, xs), rtol=1e-12, atol=1e-14
    )


def test_uncontrolled_process_ignores_actions():
    x = ca.SX.sym("x", 2)
    model = CasadiProcessModel(x, pendulum_casadi(x, [0.0]), noise_covariance=Q)
    xs = random_rows(3, 2, seed=20)
    zero = torch.zeros(3, 1, dtype=torch.float64)
    assert model.action_dim == 0
    torch.testing.assert_close(model(xs), pendulum_torch(xs, zero), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(
        model(xs, torch.ones(3, 5, dtype=torch.float64)), model(xs), rtol=0.0, atol=0.0
    )
    np.testing.assert_allclose(
        model.numpy_function()(xs[0].numpy(), None), pendulum_torch(xs[:1], zero[:1])[0].numpy()
    )
    assert model.noise_covariance(xs) is model.Q


# ----- (d) numpy_function


def test_numpy_functions_match_torch():
    f, h = make_process().numpy_function(), make_sensor().numpy_function()
    x, u = random_rows(4, 2, seed=21), random_rows(4, 1, seed=22)
    for i in range(4):
        fx = f(x[i].numpy(), u[i].numpy())
        assert isinstance(fx, np.ndarray) and fx.shape == (2,)
        np.testing.assert_allclose(
            fx, pendulum_torch(x[i : i + 1], u[i : i + 1])[0].numpy(), rtol=1e-13, atol=1e-14
        )
        np.testing.assert_allclose(
            h(x[i].numpy()), sensor_torch(x[i : i + 1])[0].numpy(), rtol=1e-13, atol=1e-14
        )
    with pytest.raises(ValueError, match="^a: .*control input"):
        f(x[0].numpy(), None)


# ----- (e) validation


def test_bad_rows_raise():
    process, sensor = make_process(), make_sensor()
    x, u = random_rows(3, 2, seed=23), random_rows(3, 1, seed=24)
    with pytest.raises(ValueError, match=r"^state: expected shape \[N, 2\], got \[3, 3\]"):
        sensor(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^state: expected 2 dimensions"):
        process(x[0], u)
    with pytest.raises(ValueError, match=r"^state: expected a floating-point"):
        sensor.jacobian(torch.zeros(3, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"^action: .*got None"):
        process(x)
    with pytest.raises(ValueError, match=r"^action: expected size N=3"):
        process.jacobian(x, u[:2])
    with pytest.raises(ValueError, match=r"^action: expected shape \[N, 1\]"):
        process(x, torch.zeros(3, 2, dtype=torch.float64))


def test_bad_symbols_and_expressions_raise():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    with pytest.raises(ValueError, match=r"^state: expected a purely symbolic column"):
        CasadiMeasurementModel(2 * x, sensor_casadi(x), noise_covariance=R)
    with pytest.raises(
        ValueError, match=r"^state: expected a non-empty column vector .*got SX of shape \[1, 2\]"
    ):
        CasadiMeasurementModel(ca.SX.sym("x", 1, 2), ca.SX.sym("y", 1), noise_covariance=R[:1, :1])
    with pytest.raises(TypeError, match=r"^state: expected a casadi SX or MX symbol"):
        CasadiMeasurementModel(np.zeros(2), sensor_casadi(x), noise_covariance=R)
    with pytest.raises(ValueError, match=r"^action: expected a non-empty column vector"):
        CasadiProcessModel(
            x, pendulum_casadi(x, [0.0]), action=ca.SX.sym("u", 0), noise_covariance=Q
        )
    with pytest.raises(ValueError, match=r"^expression: expected a column vector \[2, 1\]"):
        CasadiProcessModel(x, x[0], action=u, noise_covariance=Q)
    with pytest.raises(ValueError, match=r"^expression: .*of `state` and `action` only"):
        CasadiProcessModel(x, pendulum_casadi(x, ca.SX.sym("w", 1)), action=u, noise_covariance=Q)
    with pytest.raises(TypeError, match=r"^expression: expected a casadi MX"):
        CasadiMeasurementModel(ca.MX.sym("x", 2), sensor_casadi(x), noise_covariance=R)


def test_bad_noise_covariance_raises():
    x = ca.SX.sym("x", 2)
    with pytest.raises(ValueError, match=r"^noise_covariance: expected shape \[3, 3\]"):
        CasadiMeasurementModel(x, sensor_casadi(x), noise_covariance=Q)
    with pytest.raises(ValueError, match=r"^noise_covariance: expected a positive-definite"):
        CasadiProcessModel(x, pendulum_casadi(x, [0.0]), noise_covariance=-Q)


def test_bad_functions_raise():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    with pytest.raises(TypeError, match=r"^fn: expected a casadi.Function"):
        CasadiProcessModel.from_function(pendulum_torch, noise_covariance=Q)
    with pytest.raises(ValueError, match=r"^fn: expected inputs \(x\) and one output"):
        CasadiMeasurementModel.from_function(ca.Function("h", [x, u], [x]), noise_covariance=Q)
    with pytest.raises(
        ValueError, match=r"^fn: expected the output to be a column vector \[2, 1\]"
    ):
        CasadiProcessModel.from_function(
            ca.Function("f", [x, u], [sensor_casadi(x)]), noise_covariance=Q
        )
    with pytest.raises(ValueError, match=r"^fn: expected input 1 to be a non-empty column"):
        CasadiProcessModel.from_function(
            ca.Function("f", [x, ca.SX.sym("u", 1, 2)], [x]), noise_covariance=Q
        )
