"""Tasks: reproducible sampling, the time convention, and each system checked against an independent truth."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

from filterkit.beliefs import Gaussian
from filterkit.models.linear import LinearMeasurementModel
from filterkit.tasks import TASKS, Task, constant_velocity, get_task, linear_gaussian, pendulum

NAMES = sorted(TASKS)


def _assert_same(a, b) -> None:
    assert torch.equal(a.states, b.states)
    assert a.observations.keys() == b.observations.keys()
    for key in a.observations:
        assert torch.equal(a.observations[key], b.observations[key])
    assert (a.actions is None) == (b.actions is None)
    if a.actions is not None:
        assert torch.equal(a.actions, b.actions)


def _assert_covariance_close(
    samples: np.ndarray, expected: np.ndarray, *, sigmas: float = 5.0
) -> None:
    """Zero-mean ``samples`` [n, d] have covariance ``expected`` up to ``sigmas`` standard errors per entry.

    For Gaussian data the plug-in estimate S_ij has variance (C_ij^2 + C_ii C_jj) / n.
    """
    n = samples.shape[0]
    estimate = samples.T @ samples / n
    stderr = np.sqrt((expected**2 + np.outer(np.diag(expected), np.diag(expected))) / n)
    np.testing.assert_array_less(np.abs(estimate - expected), sigmas * stderr)


# --- registry ---------------------------------------------------------------------------------------


def test_registry_builds_every_task_under_its_name():
    for name in NAMES:
        task = get_task(name)
        assert isinstance(task, Task) and task.name == name


def test_unknown_task_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="name") as info:
        get_task("kalman")
    for name in NAMES:
        assert repr(name) in str(info.value)


def test_unknown_option_is_named():
    with pytest.raises(ValueError, match="lenght"):
        get_task("pendulum", lenght=1.2)
    assert get_task("pendulum", length=1.2).description != get_task("pendulum").description


# --- sampling: shapes and reproducibility -------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_dtypes(name):
    task = get_task(name)
    data = task.sample(3, 7, seed=0)
    assert data.states.shape == (3, 7, task.state_dim)
    assert data.states.dtype == torch.float64 and not data.states.requires_grad
    assert data.observations.keys() == task.sensors.keys()
    for modality, sensor in task.sensors.items():
        assert data.observations[modality].shape == (3, 7, sensor.obs_dim)
        assert data.masks[modality].all()
    if task.action_dim:
        assert data.actions.shape == (3, 7, task.action_dim)
    else:
        assert data.actions is None
    belief = task.initial_belief(5)
    assert belief.mean.shape == (5, task.state_dim) and belief.covariance.shape == (
        5,
        task.state_dim,
        task.state_dim,
    )
    assert torch.equal(belief.mean[4], task.initial.mean[0])
    assert len(task.state_names) == task.state_dim


@pytest.mark.parametrize("name", NAMES)
def test_float32_tasks_sample_float32(name):
    data = get_task(name, dtype=torch.float32).sample(2, 4, seed=0)
    assert data.states.dtype == torch.float32
    assert all(obs.dtype == torch.float32 for obs in data.observations.values())


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_data_and_seed_equals_generator(name):
    task = get_task(name, **({"action_dim": 2} if name == "linear" else {}))
    first = task.sample(4, 10, seed=11)
    _assert_same(first, task.sample(4, 10, seed=11))
    _assert_same(first, task.sample(4, 10, generator=torch.Generator().manual_seed(11)))
    other = task.sample(4, 10, seed=12)
    assert not torch.equal(first.states, other.states)
    if task.action_dim:
        assert not torch.equal(first.actions, other.actions)


def test_unseeded_sampling_follows_the_global_generator():
    task = pendulum()
    torch.manual_seed(3)
    first = task.sample(2, 5)
    torch.manual_seed(3)
    _assert_same(first, task.sample(2, 5))


def test_task_matrices_are_deterministic_in_seed():
    a, b, c = linear_gaussian(seed=4), linear_gaussian(seed=4), linear_gaussian(seed=5)
    for name in ("A", "Q"):
        assert torch.equal(getattr(a.process_model, name), getattr(b.process_model, name))
        assert not torch.equal(getattr(a.process_model, name), getattr(c.process_model, name))
    assert torch.equal(a.sensors["y"].H, b.sensors["y"].H)
    # Adding actions must not change the rest of the system drawn for the seed.
    forced = linear_gaussian(seed=4, action_dim=3)
    assert torch.equal(forced.process_model.A, a.process_model.A)
    assert torch.equal(forced.sensors["y"].R, a.sensors["y"].R)


def test_given_actions_are_used():
    task = pendulum(process_std=1e-3)
    actions = torch.zeros(2, 6, 1, dtype=torch.float64)
    data = task.sample(2, 6, seed=0, actions=actions)
    assert data.actions is actions
    pushed = task.sample(2, 6, seed=0, actions=actions + 50.0)
    assert (pushed.states[:, -1, 1] > data.states[:, -1, 1]).all()


def test_is_linear():
    assert linear_gaussian().is_linear and constant_velocity().is_linear
    assert not pendulum().is_linear


# --- linear-Gaussian: noise statistics and stability ------------------------------------------------


@pytest.mark.parametrize("action_dim", [0, 2])
def test_linear_noise_covariances_match_the_model(action_dim):
    task = linear_gaussian(state_dim=3, obs_dim=2, action_dim=action_dim, seed=2)
    data = task.sample(400, 26, seed=1)
    A = task.process_model.A.numpy()
    x = data.states.numpy()
    mean_next = x[:, :-1] @ A.T
    if action_dim:
        mean_next = mean_next + data.actions.numpy()[:, 1:] @ task.process_model.B.numpy().T
    process_residual = (x[:, 1:] - mean_next).reshape(-1, 3)
    _assert_covariance_close(process_residual, task.process_model.Q.numpy())

    sensor = task.sensors["y"]
    measurement_residual = (data.observations["y"].numpy() - x @ sensor.H.numpy().T).reshape(-1, 2)
    _assert_covariance_close(measurement_residual, sensor.R.numpy())


@pytest.mark.parametrize("state_dim", [1, 2, 5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_system_is_stable_with_the_requested_spectral_radius(state_dim, seed):
    task = linear_gaussian(state_dim=state_dim, seed=seed, spectral_radius=0.9)
    radius = np.abs(np.linalg.eigvals(task.process_model.A.numpy())).max()
    assert radius < 1.0
    assert radius == pytest.approx(0.9, abs=1e-9)


def test_linear_prior_is_stationary():
    task = linear_gaussian(state_dim=4, seed=3)
    A, Q = task.process_model.A.numpy(), task.process_model.Q.numpy()
    P = task.initial.covariance[0].numpy()
    np.testing.assert_allclose(A @ P @ A.T + Q, P, atol=1e-12)


# --- constant velocity: the white-noise-acceleration discretisation ----------------------------------


@pytest.mark.parametrize("dims", [1, 2, 3])
def test_cv_matrices_match_the_continuous_model(dims):
    dt, std = 0.3, 0.7
    task = constant_velocity(dims=dims, dt=dt, process_std=std, obs_std=0.1)
    eye, zero = np.eye(dims), np.zeros((dims, dims))
    F = np.block([[zero, eye], [zero, zero]])
    G = np.vstack([zero, eye])  # white acceleration enters the velocities

    def integrand(s: float) -> np.ndarray:
        phi = scipy.linalg.expm(F * s)
        return phi @ G @ G.T @ phi.T

    # Q is built in closed form; check it against the defining integral computed numerically.
    Q_numerical = std**2 * scipy.integrate.quad_vec(integrand, 0.0, dt, epsabs=1e-13)[0]
    np.testing.assert_allclose(task.process_model.Q.numpy(), Q_numerical, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(task.process_model.A.numpy(), scipy.linalg.expm(F * dt), atol=1e-12)
    assert task.process_model.B is None and task.action_dim == 0
    sensor = task.sensors["position"]
    assert isinstance(sensor, LinearMeasurementModel)
    np.testing.assert_array_equal(sensor.H.numpy(), np.hstack([eye, zero]))
    np.testing.assert_allclose(sensor.R.numpy(), 0.01 * eye)
    assert task.state_names[:dims] == tuple(f"p{a}" for a in "xyz"[:dims])


def test_first_state_is_one_transition_after_the_prior():
    # Time convention: `initial` is x_{-1}, so x_0 ~ N(A m, A P A^T + Q), not N(m, P).
    mean = torch.tensor([1.0, 2.0], dtype=torch.float64)
    prior = Gaussian.create(mean, torch.eye(2, dtype=torch.float64))
    task = dataclasses.replace(constant_velocity(dims=1, dt=0.5, process_std=0.5), initial=prior)
    x0 = task.sample(20000, 1, seed=0).states[:, 0].numpy()
    A, Q = task.process_model.A.numpy(), task.process_model.Q.numpy()
    expected_mean, expected_cov = A @ mean.numpy(), A @ A.T + Q
    np.testing.assert_array_less(
        np.abs(x0.mean(axis=0) - expected_mean), 5 * np.sqrt(expected_cov.diagonal() / 20000)
    )
    _assert_covariance_close(x0 - expected_mean, expected_cov)


# --- pendulum: physics checks on the noise-free transition -------------------------------------------


def _rollout(task: Task, state: torch.Tensor, steps: int) -> torch.Tensor:
    """Noise-free, torque-free trajectory [steps + 1, N, 2] of the task's transition."""
    zero = torch.zeros(state.shape[0], 1, dtype=state.dtype)
    out = [state]
    for _ in range(steps):
        out.append(task.process_model(out[-1], zero))
    return torch.stack(out)


def test_pendulum_conserves_energy_without_damping():
    length, gravity, dt = 1.3, 9.81, 1e-3
    task = pendulum(dt=dt, length=length, gravity=gravity, damping=0.0)
    start = torch.tensor([[0.3, 0.0], [1.0, 0.5], [2.0, -1.0]], dtype=torch.float64)
    path = _rollout(task, start, 2000).numpy()  # 2 s, longer than one period
    energy = 0.5 * length**2 * path[..., 1] ** 2 + gravity * length * (1.0 - np.cos(path[..., 0]))
    drift = np.abs(energy - energy[0]).max(axis=0) / energy[0]
    assert (drift < 3e-3).all(), drift


def test_pendulum_damping_dissipates_energy():
    task = pendulum(dt=1e-2, damping=0.5)
    path = _rollout(task, torch.tensor([[1.0, 0.0]], dtype=torch.float64), 500).numpy()[:, 0]
    energy = 0.5 * path[:, 1] ** 2 + 9.81 * (1.0 - np.cos(path[:, 0]))
    assert energy[-1] < 0.2 * energy[0]


@pytest.mark.parametrize("length", [0.5, 1.0, 1.2])
def test_pendulum_small_angle_period(length):
    gravity, dt = 9.81, 1e-3
    task = pendulum(dt=dt, length=length, gravity=gravity, damping=0.0)
    angle = _rollout(task, torch.tensor([[0.01, 0.0]], dtype=torch.float64), 6000).numpy()[:, 0, 0]
    # Downward zero crossings, located by linear interpolation between steps.
    idx = np.nonzero((angle[:-1] > 0) & (angle[1:] <= 0))[0]
    crossings = (idx + angle[idx] / (angle[idx] - angle[idx + 1])) * dt
    assert len(crossings) >= 3
    period = np.diff(crossings).mean()
    assert period == pytest.approx(2 * math.pi * math.sqrt(length / gravity), rel=2e-3)


def test_pendulum_numpy_function_matches_torch():
    task = pendulum(length=0.8, damping=0.3)
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(6, 2, dtype=torch.float64, generator=gen)
    torques = torch.randn(6, 1, dtype=torch.float64, generator=gen)
    expected = task.process_model(states, torques).numpy()
    f, h = task.process_model.numpy_function(), task.sensors["angle"].numpy_function()
    for i in range(6):
        np.testing.assert_allclose(
            f(states[i].numpy(), torques[i].numpy()), expected[i], rtol=1e-12
        )
        np.testing.assert_array_equal(h(states[i].numpy()), states[i, :1].numpy())
    np.testing.assert_allclose(
        f(states[0].numpy(), None), task.process_model(states[:1], None)[0].numpy()
    )


def test_pendulum_measurement_noise_and_smooth_torques():
    dt, std, timescale = 0.05, 2.0, 0.5
    task = pendulum(dt=dt, angle_std=0.1, torque_std=std, torque_timescale=timescale)
    data = task.sample(300, 60, seed=0)
    residual = (data.observations["angle"] - data.states[..., :1]).reshape(-1, 1).numpy()
    _assert_covariance_close(residual, np.array([[0.01]]))
    # The torques are AR(1) with coefficient exp(-dt / timescale); correlated samples carry less
    # information, so the tolerance on their std uses the effective sample size n (1 - c) / (1 + c).
    torques = data.actions[..., 0].numpy()
    c = math.exp(-dt / timescale)
    effective = torques.size * (1 - c) / (1 + c)
    assert torques.std() == pytest.approx(std, rel=5 / math.sqrt(2 * effective))
    lag1 = (torques[:, 1:] * torques[:, :-1]).mean() / torques.var()
    assert lag1 == pytest.approx(c, abs=0.02)


def test_wrong_length_model_differs_from_truth():
    truth, wrong = pendulum(length=1.0), pendulum(length=1.2)
    state, torque = (
        torch.tensor([[0.5, 0.2]], dtype=torch.float64),
        torch.zeros(1, 1, dtype=torch.float64),
    )
    assert not torch.allclose(
        truth.process_model(state, torque), wrong.process_model(state, torque)
    )


# --- argument validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "factory, options, name",
    [
        (linear_gaussian, {"state_dim": 0}, "state_dim"),
        (linear_gaussian, {"obs_dim": 1.5}, "obs_dim"),
        (linear_gaussian, {"action_dim": -1}, "action_dim"),
        (linear_gaussian, {"seed": -3}, "seed"),
        (linear_gaussian, {"spectral_radius": 1.0}, "spectral_radius"),
        (linear_gaussian, {"spectral_radius": 0.0}, "spectral_radius"),
        (linear_gaussian, {"dtype": torch.int64}, "dtype"),
        (constant_velocity, {"dims": 4}, "dims"),
        (constant_velocity, {"dt": 0.0}, "dt"),
        (constant_velocity, {"process_std": -1.0}, "process_std"),
        (constant_velocity, {"obs_std": float("nan")}, "obs_std"),
        (pendulum, {"length": 0.0}, "length"),
        (pendulum, {"gravity": -9.81}, "gravity"),
        (pendulum, {"damping": -0.1}, "damping"),
        (pendulum, {"angle_std": 0.0}, "angle_std"),
        (pendulum, {"torque_std": -1.0}, "torque_std"),
        (pendulum, {"dt": float("inf")}, "dt"),
    ],
)
def test_bad_factory_arguments_are_named(factory, options, name):
    with pytest.raises(ValueError, match=name):
        factory(**options)


def test_bad_sample_arguments_are_named():
    cv, pend = constant_velocity(), pendulum()
    with pytest.raises(ValueError, match="batch_size"):
        cv.sample(0, 5)
    with pytest.raises(ValueError, match="steps"):
        cv.sample(2, -1)
    with pytest.raises(ValueError, match="seed"):
        cv.sample(2, 3, seed=1, generator=torch.Generator())
    with pytest.raises(ValueError, match="actions"):
        cv.sample(2, 3, actions=torch.zeros(2, 3, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="actions"):
        pend.sample(2, 3, actions=torch.zeros(2, 4, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="batch_size"):
        pend.initial_belief(0)


def test_inconsistent_task_is_rejected():
    task = pendulum()
    wrong_sensor = LinearMeasurementModel(
        torch.eye(3, dtype=torch.float64), noise_covariance=torch.eye(3, dtype=torch.float64)
    )
    base = dict(
        name="x",
        process_model=task.process_model,
        initial=task.initial,
        dt=0.1,
        state_names=("a", "b"),
    )
    with pytest.raises(ValueError, match="sensors"):
        Task(sensors={"y": wrong_sensor}, **base)
    with pytest.raises(ValueError, match="sensors"):
        Task(sensors={}, **base)
    with pytest.raises(ValueError, match="state_names"):
        Task(**{**base, "state_names": ("a",)}, sensors=task.sensors)
    with pytest.raises(ValueError, match="initial"):
        Task(**{**base, "initial": task.initial_belief(2)}, sensors=task.sensors)
    with pytest.raises(ValueError, match="actions"):
        Task(sensors=task.sensors, **base).sample(2, 3)  # needs actions but has no sampler
    assert task.observation_angles == {"angle": (0,)} and task.angles == (0,)
    wrong_angles = copy.deepcopy(task.sensors["angle"])
    wrong_angles.observation_angles = (1,)  # a 1-d observation has no column 1
    with pytest.raises(ValueError, match=r"sensors\['angle'\].observation_angles"):
        Task(sensors={"angle": wrong_angles}, **base)
    # Replacing the sensors replaces their declarations with them.
    plain = LinearMeasurementModel(
        torch.eye(2, dtype=torch.float64)[:1], noise_covariance=torch.eye(1, dtype=torch.float64)
    )
    assert dataclasses.replace(task, sensors={"x": plain}).observation_angles == {}


def test_pendulum_closed_form_jacobians_match_finite_differences():
    """The pendulum's linearize_fn (used by the EKF instead of autodiff) against central
    differences of the step itself, and the angle sensor's against its selection row."""
    task = pendulum(dt=0.05, length=1.3, gravity=9.81, damping=0.2)
    gen = torch.Generator().manual_seed(3)
    state = 3.0 * torch.randn(40, 2, generator=gen, dtype=torch.float64)
    action = torch.randn(40, 1, generator=gen, dtype=torch.float64)
    value, jac = task.process_model.linearize(state, action)
    torch.testing.assert_close(value, task.process_model(state, action), rtol=0, atol=0)
    h = 1e-6
    columns = []
    for j in range(2):
        step = torch.zeros(2, dtype=torch.float64)
        step[j] = h
        forward = task.process_model(state + step, action)
        backward = task.process_model(state - step, action)
        columns.append((forward - backward) / (2 * h))
    torch.testing.assert_close(jac, torch.stack(columns, dim=-1), rtol=1e-8, atol=1e-9)
    sensor = task.sensors["angle"]
    value, jac = sensor.linearize(state)
    torch.testing.assert_close(value, state[:, :1], rtol=0, atol=0)
    expected = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64).expand(40, 1, 2)
    torch.testing.assert_close(jac, expected, rtol=0, atol=0)
