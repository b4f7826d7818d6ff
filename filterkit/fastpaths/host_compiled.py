"""The EKF and UKF compiled on the host, for models that can write themselves symbolically.

When the process model and the sensors give casadi expressions of themselves
(:meth:`~filterkit.models.base.ProcessModel.symbolic`) with constant noise, the data are float64
on the CPU and nothing needs a gradient, a whole filter step is one casadi expression per
system: the prediction and the Joseph-form (EKF) or sigma-point (UKF) update of each sensor, with
the same arithmetic as the torch rules, a 0/1 flag per sensor for the masks. A chunk of steps is
folded into one function (``mapaccum``) and mapped over the batch. The models' numeric constants
and Q and R are inputs of that function, not part of it: a model whose parameters change every
call (a damping in a fit, a noise level in a grid search) reuses the step built for its
structure, and the values are read from the models at every call. casadi's virtual machine runs
it until compiling it pays: a filter's second run, or a first run of many systems and steps,
compiles it to C with casadi's JIT and the system's C compiler (a few tenths of a second, once
per structure and process). A step then costs a fraction of a microsecond per system
compiled, about a microsecond interpreted, where the torch rules dispatch about a hundred small
operators per step.

The :class:`~filterkit.Filter` takes this path at its boundary (:func:`host_kernels`), as it
takes :mod:`filterkit.fastpaths.shared_covariance` for shared linear models; the torch rules remain the
reference and what runs whenever a gradient, another device or another dtype is involved.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from .._checks import records_gradient
from ..beliefs import Gaussian
from ..prediction import LinearizedPrediction, UnscentedPrediction
from ..result import FilterResult
from ..updates.base import masked_observation
from ..updates.kalman import KalmanUpdate
from ..updates.unscented import UnscentedUpdate
from .host_step import step_function
from .jit import compilation_enabled, compile_chunk
from .keys import rules_key
from .symbolic_models import SymbolicModels, symbolic_models

if TYPE_CHECKING:
    import casadi as ca

# Steps folded into one compiled call; the batch is mapped inside it.
CHUNK_STEPS = 32
# Systems x steps from which a first run is compiled at once: the virtual machine takes some
# 6 ns per instruction, a compile some 5 µs per instruction of the 32-step chunk, so from about
# 25,000 systems x steps the compile pays within the run.
_COMPILE_FROM = 25_000
# The largest state or observation dimension on the host: the step's instructions grow as D^3
# (about 1,200 per step at D = 4, 6,000 at D = 8) and a compile with them (1 s at D = 8, 13 s
# at D = 16).
MAX_DIM = 8
# Batch x instructions per step beyond which the compiled step is expected to be slower than
# the torch rules' ~1 ms per step (some 2 ms per step compiled).
_HOST_INSTRUCTIONS_PER_STEP = 2_000_000
_RULES = {
    (KalmanUpdate, LinearizedPrediction): "ekf",
    (UnscentedUpdate, UnscentedPrediction): "ukf",
}
# step key (see _kernels_for) -> its compiled chunk (None: no working compiler)
_lock = threading.Lock()


def host_kernels(
    filt,
    belief,
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    measurement_noise: Mapping[str, Tensor],
) -> HostStep | None:
    """The host step of this run, built or cached by content, or None where the host path
    cannot give the torch rules' numbers (another rule, device or dtype; a gradient; models
    without a symbolic form or with varying noise; dimensions over :data:`MAX_DIM`)."""
    kind = _RULES.get((type(filt.update), type(filt.prediction)))
    if kind is None or filt.compile or measurement_noise or not isinstance(belief, Gaussian):
        return None
    mean = belief.mean
    if mean.dtype != torch.float64 or mean.device.type != "cpu":
        return None
    names = [name for name in filt.sensors if name in observations]
    if any(filt.sensors[n].wrapped_observations for n in names):
        return None  # the casadi step's innovations are plain differences
    if max(filt.state_dim, *(filt.sensors[n].obs_dim for n in names)) > MAX_DIM:
        return None
    tensors = [mean, belief.covariance, *observations.values()]
    if actions is not None:
        tensors.append(actions)
    for module in filt._parts(names):
        tensors.extend(module.parameters())
        tensors.extend(module.buffers())
    if records_gradient(*tensors):
        return None
    models = symbolic_models(filt, names, mean[:1], None if actions is None else actions[:1, 0])
    if models is None:
        return None
    return _kernels_for(filt, kind, names, models)


def host_is_faster(kernels: HostStep, batch: int) -> bool:
    """Whether the host step (compiled) should beat the torch rules on this batch: its cost grows
    with the batch times the step's scalar instructions (about a nanosecond each), the torch
    rules' stays near a millisecond per step until the batch is large."""
    return batch * kernels.step_instructions <= _HOST_INSTRUCTIONS_PER_STEP


def _chunk_function(step: ca.Function) -> ca.Function:
    """``step`` folded over :data:`CHUNK_STEPS` steps: ``(state [n_x], inputs [n_u, K],
    parameters [p]) -> (states [n_x, K], extras [n_e, K])``, the parameters the same at every
    step (one copy in, repeated inside)."""
    import casadi as ca

    folded = step.mapaccum("chunk_steps", CHUNK_STEPS)
    state = ca.MX.sym("state", step.size1_in(0))
    inputs = ca.MX.sym("inputs", step.size1_in(1), CHUNK_STEPS)
    parameters = ca.MX.sym("parameters", step.size1_in(2))
    outputs = folded(state, inputs, ca.repmat(parameters, 1, CHUNK_STEPS))
    return ca.Function("chunk", [state, inputs, parameters], outputs)


class _ChunkRunner:
    """A chunk function mapped over a batch, bound to numpy arrays through casadi's buffers
    (casadi then reads and writes through pointers: no conversion to and from DM)."""

    def __init__(self, function: ca.Function) -> None:
        self.buffer, self.evaluate = function.buffer()
        self.lock = threading.Lock()

    def __call__(
        self, state: np.ndarray, inputs: np.ndarray, parameters: np.ndarray, out_state, out_extra
    ) -> None:
        """One chunk: ``state`` [B, n_x], ``inputs`` [B, K, n_u] and ``parameters`` [p] (the
        same for every system) -> ``out_state`` [B, K, n_x] and ``out_extra`` [B, K, n_e], all
        C-contiguous (casadi's column-major [n, B K])."""
        with self.lock:
            for i, array in enumerate((state, inputs, parameters)):
                self.buffer.set_arg(i, memoryview(array))
            for i, array in enumerate((out_state, out_extra)):
                self.buffer.set_res(i, memoryview(array))
            self.evaluate()


class _Step:
    """The chunk function of one step structure (kind, rules, sensors, the models' parametric
    expressions), shared by every filter with that structure, and its runners per batch size
    and function (map and buffers made once)."""

    def __init__(self, step: ca.Function) -> None:
        self.chunk = _chunk_function(step)
        self.interpreted = self.chunk.expand()
        self.step_instructions = self.interpreted.n_instructions() / CHUNK_STEPS
        self.lock = threading.Lock()
        self._runners: dict[tuple[int, int], tuple[ca.Function, _ChunkRunner]] = {}

    def runner(self, function: ca.Function, batch: int) -> _ChunkRunner:
        """``function`` (this step's chunk, interpreted or compiled) mapped over ``batch``
        systems, the parameters shared by all of them."""
        with self.lock:
            held = self._runners.get((batch, id(function)))
            if held is None or held[0] is not function:
                mapped = function.map("mapped", "serial", batch, [2], [])
                held = (function, _ChunkRunner(mapped))  # holding the function keeps its id
                self._runners[(batch, id(function))] = held
            return held[1]


# Step structure -> its _Step, the most recently used last: a model whose parameter values
# change (a fit, a grid search) builds no step. Keyed by what the step is built from.
_steps: OrderedDict = OrderedDict()
_STEPS_KEPT = 64


def _shared_step(key: tuple, build) -> _Step:
    with _lock:
        step = _steps.get(key)
        if step is not None:
            _steps.move_to_end(key)
            return step
    step = _Step(build())
    with _lock:
        step = _steps.setdefault(key, step)
        while len(_steps) > _STEPS_KEPT:
            _steps.popitem(last=False)
    return step


class _FilterKernels:
    """One filter's use of a step: run by casadi's virtual machine until compiling it pays (a
    large run, or the filter's second run with this structure).

    A compile costs a few tenths of a second, once per structure and process; the virtual
    machine about half a microsecond per system and step more than the compiled code: a filter
    over a new structure every call stays on the virtual machine, a filter run again is
    compiled, and one whose parameters change keeps its compiled step.
    """

    def __init__(self, step: _Step, key: tuple) -> None:
        self.step, self.key = step, key
        self.compiled: ca.Function | None = None
        self.runs = 0

    @property
    def interpreted(self) -> ca.Function:
        """The step's chunk on casadi's virtual machine."""
        return self.step.interpreted

    @property
    def step_instructions(self) -> float:
        """The step's scalar instructions."""
        return self.step.step_instructions

    def runner(self, batch: int, steps: int) -> _ChunkRunner:
        self.runs += 1
        if (
            self.compiled is None
            and compilation_enabled()
            and (self.runs > 1 or batch * steps >= _COMPILE_FROM)
        ):
            self.compiled = compile_chunk(self.step.chunk, self.key) or self.interpreted
        function = self.interpreted if self.compiled is None else self.compiled
        return self.step.runner(function, batch)


@dataclass(frozen=True)
class HostStep:
    """The host path of one call: a filter's kernels and the parameter values of its models
    at this call (:attr:`SymbolicModels.parameters`)."""

    kernels: _FilterKernels
    parameters: np.ndarray

    @property
    def step_instructions(self) -> float:
        """The step's scalar instructions (see :func:`host_is_faster`)."""
        return self.kernels.step_instructions


# Per filter: (structure key, kernels) of its last configuration. The key is what the step is
# built from (SymbolicModels.structure, the rules' options), never the identity of tensors;
# the parameter values are read from the models at every call.
_kernels: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _kernels_for(filt, kind: str, names: list[str], models: SymbolicModels) -> HostStep:
    key = (kind, tuple(names), rules_key(filt), models.structure)
    cached = _kernels.get(filt)
    if cached is None or cached[0] != key:
        step = _shared_step(key, lambda: step_function(filt, kind, models))
        cached = (key, _FilterKernels(step, key))
        _kernels[filt] = cached
    return HostStep(cached[1], models.parameters)


def run_host(
    filt,
    host: HostStep,
    belief: Gaussian,
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    masks: Mapping[str, Tensor],
) -> FilterResult:
    """Run the EKF or UKF compiled on the host (see the module docs); the torch path's result.
    ``host`` comes from :func:`host_kernels` for the same arguments."""
    names = [name for name in filt.sensors if name in observations]
    first = observations[names[0]]
    batch, steps = first.shape[:2]
    dim = filt.state_dim
    start = time.perf_counter()
    run = host.kernels.runner(batch, steps)
    parameters = np.ascontiguousarray(host.parameters)

    # Per system and step one input column [y^1..y^k, flags, a], zero where a sensor is masked
    # (a masked observation may hold NaN); padded with unflagged steps to whole chunks, and
    # chunk-major [chunks, B, K, n] so that each call reads and writes contiguous blocks.
    parts = [masked_observation(observations[n], masks[n]) for n in names]
    parts += [masks[n].to(torch.float64).unsqueeze(-1) for n in names]
    if filt.process_model.action_dim:
        parts.append(actions)
    inputs = torch.cat(parts, dim=-1).numpy()
    chunk = CHUNK_STEPS
    chunks = -(-steps // chunk)
    padded = np.zeros((chunks, batch, chunk, inputs.shape[-1]))
    for c in range(chunks):
        window = inputs[:, c * chunk : (c + 1) * chunk]
        padded[c, :, : window.shape[1]] = window
    state = np.concatenate(
        [
            belief.mean.numpy(),
            belief.covariance.expand(batch, dim, dim).mT.reshape(batch, -1).numpy(),
        ],
        axis=1,
    )  # [B, D + D^2], the covariance column-major
    out_state = np.empty((chunks, batch, chunk, state.shape[1]))
    obs_dims = [filt.sensors[n].obs_dim for n in names]
    extra_size = 1 + sum(z + z * z + dim * z for z in obs_dims)  # see _step_function
    out_extra = np.empty((chunks, batch, chunk, extra_size))
    for c in range(chunks):
        run(state, padded[c], parameters, out_state[c], out_extra[c])
        state = np.ascontiguousarray(out_state[c, :, -1])
    states = out_state.transpose(1, 0, 2, 3).reshape(batch, chunks * chunk, -1)[:, :steps]
    extras = out_extra.transpose(1, 0, 2, 3).reshape(batch, chunks * chunk, -1)[:, :steps]

    def tensor(array) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(array))

    means = tensor(states[..., :dim])
    # Column-major vec: reshape to [..., column, row] and swap.
    covariances = tensor(states[..., dim:].reshape(batch, steps, dim, dim).swapaxes(-1, -2))
    log_lik = tensor(extras[..., 0].sum(axis=1))
    diagnostics: dict[str, Tensor] = {}
    column = 1
    for name in names:
        z = filt.sensors[name].obs_dim
        residual = extras[..., column : column + z]
        s = extras[..., column + z : column + z + z * z].reshape(batch, steps, z, z)
        gain = extras[..., column + z + z * z : column + z + z * z + dim * z]
        diagnostics[f"innovation/{name}"] = tensor(residual)
        diagnostics[f"innovation_covariance/{name}"] = tensor(s.swapaxes(-1, -2))
        diagnostics[f"gain/{name}"] = tensor(gain.reshape(batch, steps, z, dim).swapaxes(-1, -2))
        column += z + z * z + dim * z
    return FilterResult(
        means=means,
        covariances=covariances,
        step_time_s=(time.perf_counter() - start) / max(steps, 1),
        log_likelihood=log_lik,
        diagnostics=diagnostics,
        masks=dict(masks),
    )
