"""Property tests: every execution path of the Kalman and unscented rules gives the same numbers.

Hypothesis draws linear and nonlinear models (state and observation dimensions 1-8), one to three
sensors, actions or none, per-sequence or shared masks and lengths; the torch rules (the
reference), the compiled host path and, for linear models with shared masks, the shared-covariance
path must agree to 1e-10 (relative to each quantity's scale) in means, covariances,
log-likelihoods, innovations, innovation covariances and gains.
"""

from __future__ import annotations

import casadi as ca
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from filterkit import (
    Filter,
    FunctionMeasurementModel,
    FunctionProcessModel,
    Gaussian,
    KalmanUpdate,
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)
from filterkit.fastpaths.lifted import LARGE_BATCH, chunk_steps
from filterkit.models import LinearMeasurementModel, LinearProcessModel

DT = torch.float64
TOLERANCE = 1e-10
SETTINGS = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,  # the same examples on every run: the suite is deterministic
    suppress_health_check=[HealthCheck.too_slow],
)


def _spd(gen, n: int, scale: float) -> torch.Tensor:
    m = torch.randn(n, n, generator=gen, dtype=DT)
    return scale * (m @ m.T / n + torch.eye(n, dtype=DT))


def _stable(gen, n: int) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=DT))
    return 0.95 * q + 0.02 * torch.randn(n, n, generator=gen, dtype=DT)


def _process(gen, dim: int, action_dim: int, linear: bool):
    A = _stable(gen, dim)
    Q = _spd(gen, dim, 0.01)
    B = torch.randn(dim, action_dim, generator=gen, dtype=DT) * 0.1 if action_dim else None
    if linear:
        return LinearProcessModel(A, noise_covariance=Q, control_matrix=B)
    W = 0.5 * torch.randn(dim, dim, generator=gen, dtype=DT)
    An, Wn = A.numpy(), W.numpy()
    Bn = None if B is None else B.numpy()

    def f(x, a):
        out = x @ A.mT + 0.1 * torch.sin(x @ W.mT)
        return out if B is None else out + a @ B.mT

    def f_symbolic(x, a):
        out = ca.DM(An) @ x + 0.1 * ca.sin(ca.DM(Wn) @ x)
        return out if Bn is None else out + ca.DM(Bn) @ a

    return FunctionProcessModel(
        f, state_dim=dim, action_dim=action_dim, noise_covariance=Q, symbolic_fn=f_symbolic
    )


def _sensor(gen, dim: int, obs_dim: int, linear: bool):
    H = torch.randn(obs_dim, dim, generator=gen, dtype=DT)
    R = _spd(gen, obs_dim, 0.1)
    if linear:
        return LinearMeasurementModel(H, noise_covariance=R)
    Hn = H.numpy()
    return FunctionMeasurementModel(
        lambda x: x @ H.mT + 0.05 * torch.tanh(x @ H.mT) ** 2,
        state_dim=dim,
        obs_dim=obs_dim,
        noise_covariance=R,
        symbolic_fn=lambda x: ca.DM(Hn) @ x + 0.05 * ca.tanh(ca.DM(Hn) @ x) ** 2,
    )


@st.composite
def problems(draw):
    dim = draw(st.integers(1, 8))
    obs_dims = draw(st.lists(st.integers(1, 8), min_size=1, max_size=3))
    action_dim = draw(st.sampled_from([0, 0, 1, 3]))
    linear = draw(st.booleans())
    shared_masks = draw(st.booleans())
    batch = draw(st.integers(1, 5))
    steps = draw(st.integers(1, 45))
    rule = draw(st.sampled_from(["ekf", "ukf"]))
    seed = draw(st.integers(0, 2**31 - 1))
    return dim, tuple(obs_dims), action_dim, linear, shared_masks, batch, steps, rule, seed


def _build(problem):
    dim, obs_dims, action_dim, linear, shared_masks, batch, steps, rule, seed = problem
    gen = torch.Generator().manual_seed(seed)
    process = _process(gen, dim, action_dim, linear)
    sensors = {f"s{i}": _sensor(gen, dim, z, linear) for i, z in enumerate(obs_dims)}
    observations = {
        name: torch.randn(batch, steps, s.obs_dim, generator=gen, dtype=DT)
        for name, s in sensors.items()
    }
    masks = {}
    for name in sensors:
        pattern = torch.rand(1 if shared_masks else batch, steps, generator=gen) < 0.7
        masks[name] = pattern.expand(batch, steps).clone()
    actions = torch.randn(batch, steps, action_dim, generator=gen, dtype=DT) if action_dim else None
    cov = _spd(gen, dim, 0.5)
    initial = Gaussian(
        torch.randn(batch, dim, generator=gen, dtype=DT),
        cov.expand(batch, dim, dim) if shared_masks else cov + 0.1 * _batch_spd(gen, batch, dim),
    )
    return process, sensors, rule, dict(initial=initial, actions=actions, masks=masks), observations


def _batch_spd(gen, batch: int, dim: int) -> torch.Tensor:
    return torch.stack([_spd(gen, dim, 1.0) for _ in range(batch)])


def _filter(process, sensors, rule: str, path: str) -> Filter:
    update = (
        KalmanUpdate()
        if rule == "ekf"
        else UnscentedUpdate(
            MerweScaledSigmaPoints(process.state_dim, alpha=1.0, beta=2.0, kappa=0.0)
        )
    )
    return Filter(process, sensors, update=update, path=path)


def _assert_agree(got, want, masks, what: str) -> None:
    pairs = {
        "means": (got.means, want.means),
        "covariances": (got.covariances, want.covariances),
        "log_likelihood": (got.log_likelihood, want.log_likelihood),
    }
    for key, value in want.diagnostics.items():
        kind, name = key.split("/")
        if kind in ("innovation", "innovation_covariance", "gain"):
            here = masks[name]  # diagnostics of masked steps carry no meaning on any path
            pairs[key] = (got.diagnostics[key][here], value[here])
    for key, (a, b) in pairs.items():
        scale = float(b.abs().max()) if b.numel() else 0.0
        error = float((a - b).abs().max()) if b.numel() else 0.0
        assert error <= TOLERANCE * max(scale, 1.0), f"{what}: {key} differs by {error:.3g}"


@SETTINGS
@given(problems())
def test_host_and_shared_paths_agree_with_the_torch_rules(problem):
    process, sensors, rule, kwargs, observations = _build(problem)
    linear, shared_masks, batch = problem[3], problem[4], problem[5]
    # One sequence shares its masks and initial covariance with itself.
    can_share = linear and (shared_masks or batch == 1)
    with torch.no_grad():
        reference = _filter(process, sensors, rule, "torch")(observations, **kwargs)
        host = _filter(process, sensors, rule, "host")
        assert host.path(observations, **kwargs) == "host"
        _assert_agree(host(observations, **kwargs), reference, kwargs["masks"], "host")
        auto = _filter(process, sensors, rule, "auto")
        expected = "shared" if can_share else "host"
        chosen = auto.path(observations, **kwargs)
        if chosen == "torch":  # the host step only where it is expected to pay
            assert expected == "host"
        else:
            assert chosen == expected
        if can_share:
            shared = _filter(process, sensors, rule, "shared")(observations, **kwargs)
            _assert_agree(shared, reference, kwargs["masks"], "shared")


@st.composite
def large_shared_problems(draw):
    """Linear models with shared masks at batches that take the large-batch chunks."""
    dim = draw(st.integers(1, 8))
    obs_dims = draw(st.lists(st.integers(1, 8), min_size=1, max_size=3))
    action_dim = draw(st.sampled_from([0, 1, 3]))
    batch = draw(st.sampled_from([LARGE_BATCH, LARGE_BATCH + 37]))
    steps = draw(st.integers(1, 45))
    rule = draw(st.sampled_from(["ekf", "ukf"]))
    seed = draw(st.integers(0, 2**31 - 1))
    return dim, tuple(obs_dims), action_dim, True, True, batch, steps, rule, seed


@settings(SETTINGS, max_examples=15)
@given(large_shared_problems())
def test_the_shared_path_agrees_with_the_torch_rules_at_large_batches(problem):
    """Large batches run the lifted system in shorter chunks (lifted.chunk_steps)."""
    process, sensors, rule, kwargs, observations = _build(problem)
    assert chunk_steps(problem[5]) != chunk_steps(1)
    with torch.no_grad():
        reference = _filter(process, sensors, rule, "torch")(observations, **kwargs)
        shared = _filter(process, sensors, rule, "shared")(observations, **kwargs)
    _assert_agree(shared, reference, kwargs["masks"], "shared")
