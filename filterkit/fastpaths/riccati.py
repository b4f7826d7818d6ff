"""The Kalman covariance recursion of a linear-Gaussian model and its mean maps, on the host by casadi.

On the shared-covariance path (:mod:`filterkit.fastpaths.shared_covariance`) the covariances and gains do not
depend on the data, so they are computed once for the whole batch. Run as torch operators on a
batch of one, each step costs a few dozen dispatches of microseconds each for a handful of flops:
at small batches that recursion is most of the filter's time. Here one step (prediction, then a
Kalman update per sensor, skipped where the sensor is absent) is a casadi expression of the
model's matrices, built once per set of sizes (a new model builds nothing) and evaluated for a chunk of steps in one call
(``Function.mapaccum``), in float64, in microseconds per step.

For small models each step also records what the shared path's mean recursion needs from it
(the affine maps of the posterior mean and of the innovations, and the innovation covariances'
inverses and log-determinants), so that a new model's plan is one evaluation per chunk
rather than some hundred small numpy operations after it: on a cold call those were most of
the plan's time. Their symbolic cost grows as D Z (D + W) per step, numpy's hardly at all, so
larger models leave the maps to numpy (:data:`MAPS_MAX_DIM`).

It is the Kalman filter's own arithmetic, so it serves both rules that are exact on linear models:
the Kalman rule, and the unscented rule, whose transform is exact there (its covariances agree
with the Kalman form to round-off). It has no gradients: the shared path uses it only when no
model matrix, no initial covariance and no mode needs one.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import numpy as np

# Steps evaluated per casadi call: long enough to amortise the call, short enough that little
# work is wasted past the steady state (the recursion stops there).
CHUNK = 16
# The symbolic step grows as D^3; beyond this size the torch recursion is as fast.
MAX_DIM = 12
# The step maps are computed with the recursion up to this state size and total observation
# size; beyond, numpy's batched products cost less than the symbolic ones. With the plan alone
# timed (one thread, 200 steps, random models with Z = D / 2) the host maps were faster at
# D = 4, level at D = 6 and slower from D = 8; `python benchmarks/cold_plan_cost.py --sizes`
# times the plan inside cold calls of such models.
MAPS_MAX_DIM = 6


@dataclass(frozen=True)
class LinearGaussianMatrices:
    """A [D, D], Q [D, D], per sensor in fusion order H [Dz, D] and R [Dz, Dz], and the control
    matrix B [D, U] (None without actions), float64."""

    transition: np.ndarray
    process_noise: np.ndarray
    observation: tuple[np.ndarray, ...]
    measurement_noise: tuple[np.ndarray, ...]
    control: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """D, the state dimension."""
        return self.transition.shape[0]

    @property
    def obs_dims(self) -> tuple[int, ...]:
        """Dz of each sensor, in fusion order."""
        return tuple(h.shape[0] for h in self.observation)

    @property
    def controls(self) -> int:
        """U, the action dimension (0 without a control matrix)."""
        return 0 if self.control is None else self.control.shape[1]


@dataclass
class CovarianceRecursion:
    """Per step t of the run (all [T, ...], float64): what the shared path's mean recursion needs.

    ``covariances`` P_t and per sensor ``gains`` K_t and ``innovation_covs`` S_t; gains are zero
    and innovation covariances NaN at steps where the sensor is absent. ``constant_from`` is the first step from
    which every record is the same (the converged one), ``T`` if the last steps differ.

    For models within :data:`MAPS_MAX_DIM` (None otherwise), the mean maps, with input u_t = [y_t^1; ...; a_t] of width W: ``state_maps`` [T, D, D + W],
    the posterior mean m_t as a matrix on [m_{t-1}; u_t]; ``readouts`` [T, Z, D + W], every
    sensor's innovation e_t; ``precisions`` per sensor S^-1 [T, Dz, Dz] and ``log_dets`` [T, k],
    log det S (both zero where absent). The same quantities as ``shared_plan``'s torch step maps.
    """

    covariances: np.ndarray
    gains: tuple[np.ndarray, ...]
    innovation_covs: tuple[np.ndarray, ...]
    constant_from: int
    state_maps: np.ndarray | None = None
    readouts: np.ndarray | None = None
    precisions: tuple[np.ndarray, ...] | None = None
    log_dets: np.ndarray | None = None


def supports(dim: int, obs_dims: tuple[int, ...]) -> bool:
    """Whether the casadi step is worth building for these sizes."""
    return dim <= MAX_DIM and all(z <= MAX_DIM for z in obs_dims)


def maps_here(dim: int, obs_dims: tuple[int, ...]) -> bool:
    """Whether the step maps are computed with the recursion for these sizes."""
    return dim <= MAPS_MAX_DIM and sum(obs_dims) <= MAPS_MAX_DIM


def _record_sizes(dim: int, obs_dims: tuple[int, ...], controls: int) -> list[tuple[int, int]]:
    """The matrices packed into one step's output column, in order (shapes)."""
    sizes = [(dim, dim)]  # posterior covariance
    for z in obs_dims:
        sizes += [(dim, z), (z, z)]  # gain, innovation covariance
    if not maps_here(dim, obs_dims):
        return sizes
    width = dim + sum(obs_dims) + controls
    sizes.append((dim, width))  # the mean map
    sizes += [(z, width) for z in obs_dims]  # innovation maps
    sizes += [(z, z) for z in obs_dims]  # precisions S^-1
    sizes.append((len(obs_dims), 1))  # log-determinants
    return sizes


@functools.lru_cache(maxsize=32)
def _chunk_function(dim: int, obs_dims: tuple[int, ...], controls: int, with_absences: bool):
    """casadi Function: (P0 [D, D], present [k, CHUNK], A, Q, H_1, ..., H_k, R_1, ..., R_k[, B])
    -> records [L, CHUNK] of CHUNK steps (``B`` [D, U] where ``controls`` U > 0).

    The model's matrices are inputs, so one function serves every model of these sizes: a new
    model (a grid search, a fitting loop) builds nothing. Covariances are formed from their upper
    triangle (symmetric by construction, half the products), and the update is
    ``P - K (P H^T)^T``, which equals the Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` of
    the torch rules for the optimal gain (the tests hold both to a textbook Joseph-form filter
    at 1e-12). Without ``with_absences`` every sensor updates at every step and the presence
    input is ignored.
    """
    import casadi as ca

    P = ca.SX.sym("P", dim, dim)
    present = ca.SX.sym("present", len(obs_dims), 1)
    A, Q = ca.SX.sym("A", dim, dim), ca.SX.sym("Q", dim, dim)
    Hs = [ca.SX.sym(f"H{i}", z, dim) for i, z in enumerate(obs_dims)]
    Rs = [ca.SX.sym(f"R{i}", z, z) for i, z in enumerate(obs_dims)]
    control = [ca.SX.sym("B", dim, controls)] if controls else []
    total = sum(obs_dims)
    width = dim + total + controls

    def symmetric(m):
        # Only the upper triangle is computed; the lower one mirrors it.
        return ca.triu(m) + ca.triu(m, False).T

    def where_present(i, value):
        # An absent sensor's value is replaced, never blended.
        return ca.if_else(present[i], value, ca.SX.zeros(value.shape)) if with_absences else value

    with_maps = maps_here(dim, obs_dims)
    cov = symmetric(ca.mtimes([A, symmetric(P), A.T]) + Q)
    # The posterior mean as a matrix on [m_{t-1}; y_t^1; ...; a_t]: after the prediction
    # A m_{t-1} + B a_t, then each sensor's update adds K times its innovation.
    state = ca.horzcat(A, ca.SX.zeros(dim, total), *control)
    packed, innovations, precisions, log_dets = [], [], [], []
    column = dim
    for i, (H, R) in enumerate(zip(Hs, Rs)):
        z = H.shape[0]
        p_ht = ca.mtimes(cov, H.T)
        s = symmetric(ca.mtimes(H, p_ht) + R)
        gain = ca.mtimes(p_ht, ca.inv(s))
        updated = symmetric(cov - ca.mtimes(gain, p_ht.T))
        if with_absences:
            # An absent sensor leaves the covariance as it was.
            updated = ca.if_else(present[i], updated, cov)
        cov = updated
        gain = where_present(i, gain)
        packed += [gain, s]
        if not with_maps:
            continue
        select = ca.horzcat(
            ca.SX.zeros(z, column), ca.SX.eye(z), ca.SX.zeros(z, width - column - z)
        )
        innovation = select - ca.mtimes(H, state)
        factor = ca.chol(s).T  # lower: S = L L^T
        inverse = ca.inv(factor)
        innovations.append(innovation)
        precisions.append(where_present(i, symmetric(ca.mtimes(inverse.T, inverse))))
        log_dets.append(where_present(i, 2.0 * ca.sum1(ca.log(ca.diag(factor)))))
        state = state + ca.mtimes(gain, innovation)
        column += z
    maps = [state, *innovations, *precisions, ca.vertcat(*log_dets)] if with_maps else []
    # Dense: the buffers below are read as full columns (the maps have structural zeros).
    record = ca.densify(ca.vertcat(ca.vec(cov), *(ca.vec(m) for m in packed + maps)))
    matrices = [A, Q, *Hs, *Rs, *control]
    step = ca.Function("kalman_covariance_step", [P, present, *matrices], [cov, record])
    folded = step.mapaccum("kalman_covariance_steps", CHUNK)
    # The matrices are the same at every step of a chunk: one copy in, repeated inside.
    P0 = ca.MX.sym("P", dim, dim)
    flags = ca.MX.sym("present", len(obs_dims), CHUNK)
    inputs = [ca.MX.sym(f"m{i}", *m.shape) for i, m in enumerate(matrices)]
    outputs = folded(P0, flags, *(ca.repmat(m, 1, CHUNK) for m in inputs))
    chunk = ca.Function("kalman_covariance_chunk", [P0, flags, *inputs], outputs)
    return chunk.expand()


class _ChunkEvaluators:
    """The chunk functions of one set of sizes bound to arrays they read and write in place.

    ``cov`` [D, D], ``flags`` [k, CHUNK] and the model's matrices (B too where ``controls`` > 0) are the inputs of both
    functions (every sensor present, or some absent); ``run(with_absences)`` evaluates one
    chunk into an output [L, CHUNK]. casadi then converts nothing: it reads and writes through
    pointers.
    """

    def __init__(self, dim: int, obs_dims: tuple[int, ...], controls: int) -> None:
        self.dim, self.obs_dims, self.controls = dim, obs_dims, controls
        self.cov = np.zeros((dim, dim), order="F")
        self.flags = np.zeros((len(obs_dims), CHUNK), order="F")
        shapes = [(dim, dim), (dim, dim), *((z, dim) for z in obs_dims)]
        shapes += [(z, z) for z in obs_dims]
        shapes += [(dim, controls)] if controls else []
        self.matrices = [np.zeros(shape, order="F") for shape in shapes]
        self.lock = threading.Lock()
        self._bound: dict[bool, tuple] = {}

    def set_model(self, matrices: LinearGaussianMatrices) -> None:
        """Copy the model's A, Q, H, R and B into the bound inputs."""
        arrays = (
            matrices.transition,
            matrices.process_noise,
            *matrices.observation,
            *matrices.measurement_noise,
            *(() if matrices.control is None else (matrices.control,)),
        )
        for bound, array in zip(self.matrices, arrays):
            bound[:] = array

    def run(self, with_absences: bool) -> np.ndarray:
        if with_absences not in self._bound:
            function = _chunk_function(self.dim, self.obs_dims, self.controls, with_absences)
            buffer, evaluate = function.buffer()
            accumulated = np.zeros(function.size_out(0), order="F")
            out = np.zeros(function.size_out(1), order="F")
            # Flat buffers: the transposes of Fortran-ordered arrays are C-contiguous.
            for i, array in enumerate((self.cov, self.flags, *self.matrices)):
                buffer.set_arg(i, memoryview(array.T))
            buffer.set_res(0, memoryview(accumulated.T))
            buffer.set_res(1, memoryview(out.T))
            # The buffer holds only pointers: keep the arrays alive beside it.
            self._bound[with_absences] = (buffer, evaluate, accumulated, out)
        _, evaluate, _, out = self._bound[with_absences]
        evaluate()
        return out


@functools.lru_cache(maxsize=32)
def _evaluators(dim: int, obs_dims: tuple[int, ...], controls: int) -> _ChunkEvaluators:
    return _ChunkEvaluators(dim, obs_dims, controls)


def _unpack(
    records: np.ndarray, dim: int, obs_dims: tuple[int, ...], controls: int
) -> list[np.ndarray]:
    """Packed columns [L, T] -> the matrices of ``_record_sizes``, each [T, rows, cols]."""
    out, row = [], 0
    steps = records.shape[1]
    for rows, cols in _record_sizes(dim, obs_dims, controls):
        block = records[row : row + rows * cols]  # column-major vec, as casadi's vec
        out.append(block.T.reshape(steps, cols, rows).transpose(0, 2, 1))
        row += rows * cols
    return out


def _run_chunks(
    evaluators: _ChunkEvaluators,
    initial_covariance: np.ndarray,
    pattern: list[tuple[bool, ...]],
    flags: np.ndarray | None,
    steady_tolerance: float,
) -> tuple[np.ndarray, int]:
    """Packed records [L, T] of every step, and the first step from which they are constant
    (``flags`` [k, T] says which sensors update at each step; None: all, at every step)."""
    cov, chunk_flags = evaluators.cov, evaluators.flags
    dim, steps = cov.shape[0], len(pattern)
    cov[:] = initial_covariance
    records = None
    done, constant_from = 0, steps
    while done < steps:
        taken = min(CHUNK, steps - done)
        if flags is None:
            out = evaluators.run(False)
        else:
            chunk_flags[:, :taken] = flags[:, done : done + taken]
            chunk_flags[:, taken:] = flags[:, done + taken - 1 : done + taken]  # padding, dropped
            out = evaluators.run(not chunk_flags.all())
        if records is None:
            records = np.empty((out.shape[0], steps), order="F")
        records[:, done : done + taken] = out[:, :taken]
        cov[:] = out[: dim * dim, taken - 1].reshape(dim, dim, order="F")
        done += taken
        if taken < 2 or done >= steps:
            continue
        last, before = out[: dim * dim, taken - 1], out[: dim * dim, taken - 2]
        same_pattern = pattern[done] == pattern[done - 1] == pattern[done - 2]
        if same_pattern and np.abs(last - before).max() <= steady_tolerance * np.abs(last).max():
            # The converged record serves every later step with the same pattern.
            run = done
            while run < steps and pattern[run] == pattern[done - 1]:
                run += 1
            records[:, done:run] = out[:, taken - 1 : taken]
            if run == steps:
                constant_from = done - 1
            done = run
    return records, constant_from


def kalman_covariance_recursion(
    matrices: LinearGaussianMatrices,
    initial_covariance: np.ndarray,
    pattern: list[tuple[bool, ...]],
    *,
    steady_tolerance: float,
) -> CovarianceRecursion:
    """The recursion from posterior covariance ``initial_covariance`` [D, D] over the steps of
    ``pattern`` (which sensors update at each step), stopping once it has converged.

    Converged means: two consecutive posterior covariances under one pattern differ by at most
    ``steady_tolerance`` times the covariance's scale (a few units of the data's round-off); from
    there on, as long as the pattern stays the same, each step's record is the converged one.
    """
    dim, obs_dims = matrices.dim, matrices.obs_dims
    steps = len(pattern)
    complete = all(map(all, pattern))  # the common case: no flags to pass, no S to blank
    flags = None if complete else np.asarray(pattern, dtype=float).reshape(steps, -1).T  # [k, T]
    evaluators = _evaluators(dim, obs_dims, matrices.controls)
    with evaluators.lock:  # the bound arrays serve one recursion at a time
        evaluators.set_model(matrices)
        records, constant_from = _run_chunks(
            evaluators, initial_covariance, pattern, flags, steady_tolerance
        )
    parts = _unpack(records, dim, obs_dims, matrices.controls)
    k = len(obs_dims)
    covariances, gains = parts[0], tuple(parts[1 : 2 * k + 1 : 2])
    innovation_covs = tuple(
        s if flags is None else np.where(flags.T[:, i, None, None] > 0, s, np.nan)
        for i, s in enumerate(parts[2 : 2 * k + 1 : 2])
    )
    if not maps_here(dim, obs_dims):
        return CovarianceRecursion(covariances, gains, innovation_covs, constant_from)
    state_maps, maps = parts[2 * k + 1], parts[2 * k + 2 :]
    return CovarianceRecursion(
        covariances,
        gains,
        innovation_covs,
        constant_from,
        state_maps=state_maps,
        readouts=np.concatenate(maps[:k], axis=1),
        precisions=tuple(maps[k : 2 * k]),
        log_dets=maps[2 * k][..., 0],
    )
