"""The shared-covariance path's fast parts against independent references.

* ``riccati.kalman_covariance_recursion`` (casadi, on the host) against a textbook numpy Kalman
  filter in Joseph form, with two sensors and absent steps; its steady state against
  python-control's discrete Riccati solution (``dlqe``).
* The shared path with the casadi recursion against the same path with the rules' own torch
  recursion (taken when a model matrix needs a gradient), and its gradients.
* ``filterkit.fastpaths.lifted``'s chunked evaluation of a linear time-varying system against a plain
  loop, and its gradients (``gradcheck``).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from _kalman_reference import assert_rel_close
from _problems import data

from filterkit import Filter, Gaussian, KalmanUpdate, UnscentedUpdate
from filterkit.fastpaths import riccati, shared_covariance, shared_plan
from filterkit.fastpaths.lifted import (
    LARGE_BATCH_CHUNK_STEPS,
    SMALL_BATCH_CHUNK_STEPS,
    chunked_maps,
    lift_chunks,
    run_lifted,
)
from filterkit.models import LinearMeasurementModel, LinearProcessModel

EPS = np.finfo(np.float64).eps


def _random_system(seed: int, dim: int = 3, obs_dims: tuple[int, ...] = (1, 2)):
    rng = np.random.default_rng(seed)
    A = 0.9 * np.linalg.qr(rng.standard_normal((dim, dim)))[0] + 0.05 * rng.standard_normal(
        (dim, dim)
    )

    def spd(n, scale):
        m = rng.standard_normal((n, n))
        return scale * (m @ m.T + n * np.eye(n))

    Hs = tuple(rng.standard_normal((z, dim)) for z in obs_dims)
    Rs = tuple(spd(z, 0.1) for z in obs_dims)
    return riccati.LinearGaussianMatrices(A, spd(dim, 0.01), Hs, Rs), spd(dim, 1.0)


def _textbook(matrices, initial, pattern):
    """Covariances and gains of the numpy Kalman filter, Joseph form, one sensor after another."""
    A, Q = matrices.transition, matrices.process_noise
    P, covs, gains = initial, [], [[] for _ in matrices.observation]
    for present in pattern:
        P = A @ P @ A.T + Q
        for i, (H, R, here) in enumerate(
            zip(matrices.observation, matrices.measurement_noise, present)
        ):
            if not here:
                gains[i].append(np.zeros((A.shape[0], H.shape[0])))
                continue
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            IKH = np.eye(A.shape[0]) - K @ H
            P = IKH @ P @ IKH.T + K @ R @ K.T
            gains[i].append(K)
        covs.append(P)
    return np.stack(covs), [np.stack(g) for g in gains]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recursion_matches_textbook_kalman_filter_with_absent_steps(seed):
    matrices, initial = _random_system(seed)
    rng = np.random.default_rng(100 + seed)
    pattern = [tuple(bool(b) for b in rng.random(2) < 0.6) for _ in range(70)]
    result = riccati.kalman_covariance_recursion(
        matrices, initial, pattern, steady_tolerance=16 * EPS
    )
    covs, gains = _textbook(matrices, initial, pattern)
    np.testing.assert_allclose(result.covariances, covs, rtol=0, atol=1e-12 * np.abs(covs).max())
    for got, want in zip(result.gains, gains):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    # Absent steps: NaN innovation covariance and zero gain.
    absent = np.array([not p[0] for p in pattern])
    assert np.isnan(result.innovation_covs[0][absent]).all()
    assert not np.isnan(result.innovation_covs[0][~absent]).any()


def test_recursion_reaches_the_riccati_steady_state():
    control = pytest.importorskip("control")
    matrices, initial = _random_system(3, obs_dims=(2,))
    pattern = [(True,)] * 400
    result = riccati.kalman_covariance_recursion(
        matrices, initial, pattern, steady_tolerance=16 * EPS
    )
    A, Q = matrices.transition, matrices.process_noise
    H, R = matrices.observation[0], matrices.measurement_noise[0]
    _, prior, _ = control.dlqe(A, np.eye(3), H, Q, R)  # steady-state prior covariance
    posterior = prior - prior @ H.T @ np.linalg.inv(H @ prior @ H.T + R) @ H @ prior
    assert result.constant_from < 400
    np.testing.assert_allclose(result.covariances[-1], posterior, rtol=1e-9)
    # From constant_from on, every record is the converged one.
    tail = result.covariances[result.constant_from :]
    assert (tail == tail[0]).all()
    # python-control's gain is the predictor form A K of the update gain K.
    L, _, _ = control.dlqe(A, np.eye(3), H, Q, R)
    np.testing.assert_allclose(A @ result.gains[0][-1], L, rtol=1e-9)


@pytest.mark.parametrize("controls", [0, 2])
def test_recursion_step_maps_match_the_torch_step_maps(controls):
    """The host recursion's mean maps, precisions and log-determinants are those the torch step
    maps compute from the same records (two sensors, absent steps, actions)."""
    base, initial = _random_system(5)
    rng = np.random.default_rng(7)
    control = rng.standard_normal((3, controls)) if controls else None
    matrices = riccati.LinearGaussianMatrices(
        base.transition, base.process_noise, base.observation, base.measurement_noise, control
    )
    pattern = [tuple(bool(b) for b in rng.random(2) < 0.6) for _ in range(40)]
    host = riccati.kalman_covariance_recursion(
        matrices, initial, pattern, steady_tolerance=16 * EPS
    )
    names = ["a", "b"]
    rec = {
        "covariances": torch.tensor(host.covariances),
        "gains": {n: torch.tensor(g) for n, g in zip(names, host.gains)},
        "innovation_covs": {n: torch.tensor(s) for n, s in zip(names, host.innovation_covs)},
    }
    maps = shared_plan._LinearMaps(
        torch.tensor(matrices.transition),
        None if control is None else torch.tensor(control),
        {n: torch.tensor(h) for n, h in zip(names, matrices.observation)},
    )
    mean, inputs, readout_state, readout_input, log_dets, precisions = shared_plan._step_maps(
        maps, rec, {n: h.shape[0] for n, h in zip(names, matrices.observation)}
    )
    dim = 3
    want = {
        "state maps": torch.cat([mean, inputs], -1),
        "readouts": torch.cat([readout_state, readout_input], -1),
        "log-determinants": log_dets,
        **{f"precision {n}": precisions[n] for n in names},
    }
    got = {
        "state maps": host.state_maps,
        "readouts": host.readouts,
        "log-determinants": host.log_dets,
        **{f"precision {n}": w for n, w in zip(names, host.precisions)},
    }
    assert host.state_maps.shape == (40, dim, dim + 3 + controls)
    for what, value in want.items():
        assert_rel_close(torch.tensor(got[what]), value, 1e-12, what)
    # Absent steps: no gain, no precision, no log-determinant.
    absent = np.array([not p[0] for p in pattern])
    assert (host.precisions[0][absent] == 0).all() and (host.log_dets[absent, 0] == 0).all()
    assert (host.log_dets[~absent, 0] != 0).all()


@pytest.mark.parametrize("scratch", [True, False], ids=["scratch", "fresh"])
@pytest.mark.parametrize("library", ["numpy", "torch"])
def test_mahalanobis_terms_match_a_dense_sum(library, scratch, monkeypatch):
    """The log-likelihood's sum_t e_t^T S_t^-1 e_t from the plan's weights against a dense einsum
    over the block-diagonal precisions: sensors of 1, 3 and 2 dimensions, absent steps (zero
    precision) and a run longer than the recorded steps (the last one repeats); the products in
    the thread's scratch memory (after a larger run has grown it) or, beyond its size, fresh."""
    if scratch:
        shared_covariance._mahalanobis(torch.ones(9, 20, 6, dtype=torch.float64), [])
    else:
        monkeypatch.setattr(shared_covariance, "SCRATCH_BYTES", 0)
    gen = torch.Generator().manual_seed(11)
    dims = {"a": 1, "b": 3, "c": 2}
    used, steps, batch = 7, 12, 5
    precisions = {}
    for name, z in dims.items():
        root = torch.randn(used, z, z, generator=gen, dtype=torch.float64)
        here = (torch.rand(used, generator=gen) < 0.7).to(torch.float64)
        precisions[name] = (root @ root.mT + torch.eye(z, dtype=torch.float64)) * here[
            :, None, None
        ]
    total = sum(dims.values())
    joint = torch.zeros(steps, total, total, dtype=torch.float64)
    column = 0
    for name, z in dims.items():
        block = torch.cat([precisions[name], precisions[name][-1:].expand(steps - used, -1, -1)])
        joint[:, column : column + z, column : column + z] = block
        column += z
    innovations = torch.randn(batch, steps, total, generator=gen, dtype=torch.float64)
    want = torch.einsum("btz,tzw,btw->b", innovations, joint, innovations)
    given = precisions if library == "torch" else {n: p.numpy() for n, p in precisions.items()}
    weights = shared_plan.quadratic_weights(given, dims, steps)
    # Offsets beyond every sensor's own block carry no weight and are left out.
    assert [offset for offset, _ in weights] == [0, 1, 2]
    tensors = [(offset, torch.as_tensor(w)) for offset, w in weights]
    assert_rel_close(shared_covariance._mahalanobis(innovations, tensors), want, 1e-13, "sum")


def test_mahalanobis_scratch_is_per_thread():
    """Two threads summing at once each use their own scratch memory: the same sums as alone."""
    gen = torch.Generator().manual_seed(3)
    runs = [torch.randn(64, 50, 2, generator=gen, dtype=torch.float64) for _ in range(2)]
    weights = [(0, torch.rand(100, dtype=torch.float64)), (1, torch.rand(50, dtype=torch.float64))]
    alone = [shared_covariance._mahalanobis(e, weights) for e in runs]
    results: dict[int, list[torch.Tensor]] = {0: [], 1: []}

    def work(i):
        for _ in range(200):
            results[i].append(shared_covariance._mahalanobis(runs[i], weights))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for i in range(2):
        assert all(torch.equal(r, alone[i]) for r in results[i])


def _linear_filter(matrices, update, dtype=torch.float64):
    process = LinearProcessModel(
        torch.tensor(matrices.transition, dtype=dtype),
        noise_covariance=torch.tensor(matrices.process_noise, dtype=dtype),
    )
    sensors = {
        f"s{i}": LinearMeasurementModel(
            torch.tensor(H, dtype=dtype), noise_covariance=torch.tensor(R, dtype=dtype)
        )
        for i, (H, R) in enumerate(zip(matrices.observation, matrices.measurement_noise))
    }
    return Filter(process, sensors, update=update)


def _assert_host_run_equals_torch_run(matrices, initial, update, batch, steps, seed):
    """The shared path with the host recursion against the same path with the rules' torch
    recursion (taken when a model matrix needs a gradient), random observations and shared
    masks with absent steps: means, covariances, log-likelihood and diagnostics at 1e-12."""
    filt = _linear_filter(matrices, update)
    gen = torch.Generator().manual_seed(seed)
    obs = {
        name: torch.randn(batch, steps, s.obs_dim, generator=gen, dtype=torch.float64)
        for name, s in filt.sensors.items()
    }
    masks = {name: (torch.rand(1, steps, generator=gen) < 0.7).expand(batch, -1) for name in obs}
    start = Gaussian(
        torch.randn(batch, matrices.dim, generator=gen, dtype=torch.float64),
        torch.tensor(initial).expand(batch, -1, -1),
    )
    with torch.no_grad():
        fast = filt(obs, initial=start, masks=masks)
    # A matrix that needs a gradient takes the rules' torch recursion.
    filt.process_model.A.requires_grad_(True)
    slow = filt(obs, initial=start, masks=masks)
    for what in ("means", "covariances", "log_likelihood"):
        assert_rel_close(getattr(fast, what), getattr(slow, what).detach(), 1e-12, what)
    for key in slow.diagnostics:
        # Absent steps hold NaN innovation covariances on both paths.
        got, want = fast.diagnostics[key], slow.diagnostics[key].detach()
        assert torch.equal(got.isnan(), want.isnan()), key
        here = ~want.isnan()
        assert_rel_close(got[here], want[here], 1e-12, key)


@pytest.mark.parametrize("batch", [2, 300], ids=["small", "large"])
@pytest.mark.parametrize("rule", ["kalman", "unscented"])
def test_host_recursion_equals_torch_recursion(batch, rule, no_host_path):
    matrices, initial = _random_system(4)
    update = KalmanUpdate() if rule == "kalman" else UnscentedUpdate()
    _assert_host_run_equals_torch_run(matrices, initial, update, batch, steps=90, seed=0)


def test_larger_models_leave_the_step_maps_to_numpy_with_the_same_numbers(no_host_path):
    """Beyond riccati.MAPS_MAX_DIM the host recursion records no step maps and the plan builds
    them in numpy: the run still equals the torch recursion's (two sensors, absent steps)."""
    matrices, initial = _random_system(6, dim=8, obs_dims=(4, 3))
    assert not riccati.maps_here(8, (4, 3)) and riccati.maps_here(3, (1, 2))
    recursion = riccati.kalman_covariance_recursion(
        matrices, initial, [(True, True)] * 5, steady_tolerance=16 * EPS
    )
    assert recursion.state_maps is None
    _assert_host_run_equals_torch_run(matrices, initial, KalmanUpdate(), 5, steps=60, seed=3)


def test_gradients_through_the_host_recursion():
    """Observations and the initial mean keep their gradients (the maps are constants)."""
    task, seq, masks, initial = data("cv", batch=2, steps=30, shared_masks=True)
    filt = Filter(task.process_model, task.sensors, update=KalmanUpdate())
    obs = {k: v.clone().requires_grad_(True) for k, v in seq.observations.items()}
    mean = initial.mean.clone().requires_grad_(True)
    out = filt(obs, initial=Gaussian(mean, initial.covariance), masks=masks)
    grads = torch.autograd.grad(out.log_likelihood.sum(), [*obs.values(), mean])
    filt.process_model.A.requires_grad_(True)  # forces the torch recursion
    ref = filt(obs, initial=Gaussian(mean, initial.covariance), masks=masks)
    ref_grads = torch.autograd.grad(ref.log_likelihood.sum(), [*obs.values(), mean])
    for got, want in zip(grads, ref_grads):
        assert_rel_close(got, want, 1e-11, "gradient")


def _lifted_system(steps, constant_from, dim=3, width=2, readout=2, seed=0):
    gen = torch.Generator().manual_seed(seed)

    def maps(rows, cols, scale):
        m = scale * torch.randn(steps, rows, cols, generator=gen, dtype=torch.float64)
        m[constant_from:] = m[min(constant_from, steps - 1)]
        return m

    return (
        maps(dim, dim, 0.4),
        maps(dim, width, 1.0),
        maps(readout, dim, 1.0),
        maps(readout, width, 1.0),
    )


CHUNKS = pytest.mark.parametrize("chunk", [SMALL_BATCH_CHUNK_STEPS, LARGE_BATCH_CHUNK_STEPS])


def _run(initial, inputs, A, G, F, E, constant_from, chunk):
    steps = inputs.shape[1]
    varying = -(-constant_from // chunk)
    count = varying + int(varying * chunk < steps)
    chunks = lift_chunks(*(chunked_maps(m, chunk, count) for m in (A, G, F, E)))
    return run_lifted(initial, inputs, [chunks.states, chunks.readouts], varying_chunks=varying)


@CHUNKS
@pytest.mark.parametrize("batch", [1, 3, 200])
@pytest.mark.parametrize(
    ("steps", "constant_from"), [(100, 0), (100, 37), (100, 100), (101, 40), (5, 5), (21, 16)]
)
def test_lifted_system_matches_a_loop(batch, steps, constant_from, chunk):
    A, G, F, E = _lifted_system(steps, constant_from, seed=batch + constant_from)
    gen = torch.Generator().manual_seed(1)
    inputs = torch.randn(batch, steps, G.shape[2], generator=gen, dtype=torch.float64)
    start = torch.randn(batch, A.shape[1], generator=gen, dtype=torch.float64)
    state, want_states, want_readouts = start, [], []
    for t in range(steps):
        want_readouts.append(state @ F[t].T + inputs[:, t] @ E[t].T)
        state = state @ A[t].T + inputs[:, t] @ G[t].T
        want_states.append(state)
    states, readouts = _run(start, inputs, A, G, F, E, constant_from, chunk)
    assert_rel_close(states, torch.stack(want_states, dim=1), 1e-12, "states")
    assert_rel_close(readouts, torch.stack(want_readouts, dim=1), 1e-12, "readouts")


@CHUNKS
@pytest.mark.parametrize(("steps", "constant_from"), [(64, 20), (21, 16), (100, 100)])
def test_the_lifted_chunks_are_the_same_in_numpy_and_torch(steps, constant_from, chunk):
    """Plans without gradients are built in numpy, with them in torch, by the same code
    (filterkit.fastpaths.arrays): both libraries must give the same lifted matrices."""
    maps = _lifted_system(steps, constant_from, seed=steps)
    varying = -(-constant_from // chunk)
    count = varying + int(varying * chunk < steps)

    def lifted(arrays):
        chunks = lift_chunks(*(chunked_maps(m, chunk, count) for m in arrays))
        return [chunks.states, chunks.readouts]

    for got, want in zip(lifted([m.numpy() for m in maps]), lifted(maps)):
        assert isinstance(got, np.ndarray)
        assert_rel_close(torch.from_numpy(got), want, 1e-14, "lifted chunks")


@CHUNKS
def test_lifted_system_gradients(chunk):
    steps, constant_from = 19, 9  # varying chunks, a constant one and a partial one
    A, G, F, E = _lifted_system(steps, constant_from, dim=2, width=1, readout=1)
    gen = torch.Generator().manual_seed(2)
    inputs = torch.randn(2, steps, 1, generator=gen, dtype=torch.float64, requires_grad=True)
    start = torch.randn(2, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    A.requires_grad_(True)

    def outputs(start, inputs, A):
        # The constant tail must stay constant under the perturbation: take its map from one row.
        A = torch.cat(
            [A[:constant_from], A[constant_from:].mean(0).expand(steps - constant_from, -1, -1)]
        )
        return _run(start, inputs, A, G, F, E, constant_from, chunk)

    assert torch.autograd.gradcheck(outputs, (start, inputs, A))


def test_the_cached_plan_follows_the_models_and_the_initial_covariance(no_host_path):
    """A filter keeps the data-independent half of its last run; an in-place edit of a model, or
    another initial covariance, must give what a filter without that cache gives."""
    task, seq, masks, initial = data("cv", batch=3, steps=40, shared_masks=True)

    def run(start):
        cached = filt(seq.observations, initial=start, masks=masks)
        fresh = Filter(task.process_model, task.sensors, update=KalmanUpdate())
        want = fresh(seq.observations, initial=start, masks=masks)
        for what in ("means", "covariances", "log_likelihood"):
            assert_rel_close(getattr(cached, what), getattr(want, what), 1e-13, what)
        return cached

    filt = Filter(task.process_model, task.sensors, update=KalmanUpdate())
    with torch.no_grad():
        first = run(initial)
        assert_rel_close(run(initial).means, first.means, 0.0, "a repeated run")
        task.process_model.A.mul_(0.9)
        edited = run(initial)
        wider = run(Gaussian(initial.mean, 2.0 * initial.covariance))
    assert not torch.allclose(edited.means, first.means)
    assert not torch.allclose(wider.covariances, edited.covariances)
