"""The shared path's covariance recursion: covariances, gains and innovation covariances of
every step, once for a batch that shares one linear model (:mod:`filterkit.fastpaths.shared_covariance`).

Where nothing needs a gradient through it, it is the Kalman filter's arithmetic evaluated by
casadi on the host, a chunk of steps per call (:mod:`filterkit.fastpaths.riccati`); otherwise
the filter's own prediction and update rules run on a batch of one, differentiably. Both stop
recomputing once the posterior covariance no longer changes beyond round-off.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..beliefs import Gaussian
from ..linalg import covariance_work_dtype
from . import riccati

# Relative change of the posterior covariance below which the recursion counts as converged:
# a few units in the last place, so reusing the steady-state gain changes nothing measurable.
STEADY_RTOL = 16.0
# Convergence is tested every few steps only: each test reads a value back to the host.
_STEADY_CHECK_EVERY = 8


class SharedRecursion:
    """The data-independent half: covariances, gains and the affine mean maps of every step.

    It runs the filter's own prediction and update rules on a batch of one, about a zero mean
    (with linear models the covariance does not depend on the mean), and reads the gains back.
    """

    def __init__(
        self, filt, reference: Tensor, obs_names: list[str], action: Tensor | None
    ) -> None:
        process = filt.process_model
        self.dim = process.state_dim
        self.filt, self.action = filt, action
        self.zero = torch.zeros(1, self.dim, dtype=reference.dtype, device=reference.device)
        self.transition = process.jacobian(self.zero, action)[0]
        self.control = process.B if getattr(process, "B", None) is not None else None
        self.sensors = {name: filt.sensors[name] for name in obs_names}
        self.obs_matrix = {name: s.jacobian(self.zero)[0] for name, s in self.sensors.items()}

    def step(self, cov: Tensor, present: tuple[bool, ...]) -> dict:
        """One step from the posterior covariance [1, D, D]; ``present`` says which sensors update."""
        filt = self.filt
        cov = filt.prediction(Gaussian(self.zero, cov), filt.process_model, self.action).covariance
        gains: dict[str, Tensor] = {}
        innovation_covs: dict[str, Tensor] = {}
        for name, here in zip(self.sensors, present):
            if not here:
                continue
            # The measurement prediction and the correction without an observation: the
            # covariance, gain and S of a linear model do not depend on it.
            prior = Gaussian(self.zero, cov)
            prediction = filt.update.predict_measurement(prior, self.sensors[name])
            posterior, gain, _ = filt.update.correct(prior, prediction, None)
            cov = posterior.covariance
            gains[name] = gain[0]
            innovation_covs[name] = prediction.covariance[0].to(self.zero.dtype)
        return {"cov": cov, "gains": gains, "innovation_covs": innovation_covs}


def _stack_per_sensor(
    records: list[dict], key: str, name: str, shape: tuple[int, int], fill: float
) -> Tensor:
    """[T, *shape]: the per-step matrices of ``name`` under ``key``, ``fill`` where it was absent."""
    like = records[0]["cov"]
    blank = torch.full(shape, fill, dtype=like.dtype, device=like.device)
    return torch.stack([r[key].get(name, blank) for r in records])


def torch_recursion(
    recursion: SharedRecursion,
    initial_covariance: Tensor,
    pattern: list[tuple[bool, ...]],
    steady_tolerance: float,
) -> dict:
    """The recursion as the rules' own torch operators on a batch of one (differentiable).

    Returns {"covariances": [T, D, D]; "gains", "innovation_covs": {sensor: [T, ...]}}, in the
    rules' covariance precision, and "constant_from", the first step from which every record is
    the same (T if none).
    """
    records: list[dict] = []
    cov = initial_covariance
    steady: dict | None = None
    constant_from = len(pattern)
    for t in range(len(pattern)):
        if steady is not None and pattern[t] == pattern[t - 1]:
            constant_from = min(constant_from, t - 1)
            records.append(steady)
            continue
        constant_from = len(pattern)
        record = recursion.step(cov, pattern[t])
        if t % _STEADY_CHECK_EVERY == 0 and t > 0 and pattern[t] == pattern[t - 1]:
            change = (record["cov"] - cov).abs().max()
            steady = (
                record if bool(change <= steady_tolerance * record["cov"].abs().max()) else None
            )
        else:
            steady = None
        cov = record["cov"]
        records.append(record)
    out = {
        "covariances": torch.stack([r["cov"][0] for r in records]),
        "gains": {},
        "innovation_covs": {},
        "constant_from": constant_from,
    }
    dim = recursion.dim
    for name, sensor in recursion.sensors.items():
        z = sensor.obs_dim
        out["gains"][name] = _stack_per_sensor(records, "gains", name, (dim, z), 0.0)
        out["innovation_covs"][name] = _stack_per_sensor(
            records, "innovation_covs", name, (z, z), float("nan")
        )
    return out


def host_matrices(recursion: SharedRecursion) -> list[Tensor]:
    """A, Q and, per sensor, H and R of the shared linear models (2-d tensors)."""
    process, zero, dim = recursion.filt.process_model, recursion.zero, recursion.dim
    matrices = [
        recursion.transition,
        process.noise_covariance(zero, recursion.action).reshape(-1, dim, dim)[0],
    ]
    matrices += list(recursion.obs_matrix.values())
    for sensor in recursion.sensors.values():
        z = sensor.obs_dim
        matrices.append(sensor.noise_covariance(zero).reshape(-1, z, z)[0])
    return matrices


def host_recursion_possible(
    filt, recursion: SharedRecursion, matrices: list[Tensor], initial_covariance: Tensor
) -> bool:
    """The casadi recursion gives the torch one's numbers when it runs in the rules' precision
    (float64), is small enough to be worth it and nothing asks for a gradient through it."""
    work = {
        covariance_work_dtype(rule.covariance_dtype, recursion.zero)
        for rule in (filt.update, filt.prediction)
    }
    if work != {torch.float64}:
        return False
    if not riccati.supports(recursion.dim, tuple(s.obs_dim for s in recursion.sensors.values())):
        return False
    if torch.is_grad_enabled() and any(m.requires_grad for m in (*matrices, initial_covariance)):
        return False
    return True


def host_recursion(
    recursion: SharedRecursion,
    arrays: list[np.ndarray],
    initial_covariance: Tensor,
    pattern: list[tuple[bool, ...]],
    steady_tolerance: float,
) -> dict:
    """The recursion evaluated by casadi on the host (see :mod:`filterkit.fastpaths.riccati`):
    the keys of :func:`torch_recursion`, as float64 numpy arrays, from the float64 ``arrays``
    of :func:`host_matrices`, and, for the small models whose recursion computes them
    (:func:`filterkit.fastpaths.riccati.maps_here`), "step_maps", every step's maps as
    :func:`filterkit.fastpaths.shared_plan._step_maps` returns them."""
    k = len(recursion.sensors)
    control = recursion.control
    system = riccati.LinearGaussianMatrices(
        arrays[0],
        arrays[1],
        tuple(arrays[2 : 2 + k]),
        tuple(arrays[2 + k :]),
        None if control is None else control.detach().to("cpu", torch.float64).numpy(),
    )
    initial = initial_covariance[0].detach().to("cpu", torch.float64).numpy()
    result = riccati.kalman_covariance_recursion(
        system, initial, pattern, steady_tolerance=steady_tolerance
    )
    names, dim = list(recursion.sensors), recursion.dim
    out = {
        "covariances": result.covariances,
        "gains": dict(zip(names, result.gains)),
        "innovation_covs": dict(zip(names, result.innovation_covs)),
        "constant_from": result.constant_from,
    }
    if result.state_maps is not None:
        out["step_maps"] = (
            result.state_maps[..., :dim],
            result.state_maps[..., dim:],
            result.readouts[..., :dim],
            result.readouts[..., dim:],
            result.log_dets,
            dict(zip(names, result.precisions)),
        )
    return out
