"""A linear time-varying system over whole sequences, evaluated a chunk of steps per product.

For matrices shared by the batch,

    x_t = A_t x_{t-1} + G_t u_t        (state, [B, D])
    r_t = F_t x_{t-1} + E_t u_t        (readout, [B, R])

every state and readout of a chunk of K steps is linear in the chunk's inputs and the state
before the chunk. Stacking them gives the chunk's *lifted* matrices, [K D, K W + D] and
[K R, K W + D]: block lower-triangular on the inputs, then the "carry" columns on the state
before. A run is then one product per chunk and output, of the operand [u_s .. u_{s+K-1},
x_{s-1}] with the lifted matrix, chunk after chunk (the state before the next chunk is this
chunk's last state), instead of T small products: BLAS sees [B, K W + D] x [K W + D, K D]
products instead of [B, D] x [D, D] ones, which is what makes it fast.

Once the system stops changing (``constant_from``), all later chunks share one set of lifted
matrices. This is what the shared-covariance Kalman filter runs once its gains are known
(:mod:`filterkit.fastpaths.shared_covariance`); the state is the posterior mean and the readouts are the
innovations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import records_gradient
from .arrays import Array, namespace, zeros

# Steps per chunk: the products grow with K (K W x K D blocks, half of them zero) and their
# number shrinks with 1 / K. Large batches pay for the products, small ones for the calls:
# measured on the constant-velocity KF (D = 4, W = 2, T = 200, one thread, CPU time of a call),
# K = 8 against 16 at B = 1024 3.5 against 3.9 ms warm and 4.0 against 4.5 cold; at B = 512
# 1.97 against 2.10 warm; at B = 256 the same; at B = 32 0.65 against 0.58, at B = 1 the same.
SMALL_BATCH_CHUNK_STEPS = 16
LARGE_BATCH_CHUNK_STEPS = 8
LARGE_BATCH = 256


def chunk_steps(batch: int) -> int:
    """Steps per lifted chunk for a batch of ``batch`` sequences (see the measurements above)."""
    return LARGE_BATCH_CHUNK_STEPS if batch >= LARGE_BATCH else SMALL_BATCH_CHUNK_STEPS


@dataclass
class LiftedChunks:
    """The lifted matrices of ``count`` chunks of ``steps`` steps each ([count, ...] leading).

    ``states`` [C, K D, K W + D] and ``readouts`` [C, K R, K W + D] map a chunk's inputs
    [u_s; ...; u_{s+K-1}] and the state before it, x_{s-1}, to its states and readouts; block i
    of the rows is the chunk's (i+1)-th step.
    """

    states: Array
    readouts: Array


def lift_chunks(
    state_maps: Array, input_maps: Array, readout_state: Array, readout_input: Array
) -> LiftedChunks:
    """Lift chunks of K steps (K a power of two): ``state_maps`` A [C, K, D, D], ``input_maps``
    G [C, K, D, W], ``readout_state`` F [C, K, R, D] and ``readout_input`` E [C, K, R, W].

    By doubling, all chunks at once: one step is its own lift, [[G | A]; [E | F]] (its state
    rows, then its readout rows), and two adjacent lifts of k steps make one of 2k. The second
    half's rows depend on the first half's inputs and on the state before through the first
    half's last state, so its carry columns times that state's rows give its new columns;
    log2 K rounds of a few operators. Tensors or numpy arrays (:mod:`filterkit.fastpaths.arrays`).
    """
    count, steps, dim, width = input_maps.shape
    if steps & (steps - 1):
        raise ValueError(f"lift_chunks: expected a power of two steps per chunk, got {steps}")
    xp = namespace(input_maps)
    rows = dim + readout_state.shape[2]
    lifts = xp.concat(
        [
            xp.concat([input_maps, state_maps], -1),
            xp.concat([readout_input, readout_state], -1),
        ],
        2,
    ).reshape(count * steps, rows, width + dim)
    k = 1
    while k < steps:
        lifts = _join_halves(lifts, k * width, rows, dim)
        k *= 2
    per_step = lifts.reshape(count, steps, rows, -1)
    return LiftedChunks(
        per_step[:, :, :dim].reshape(count, steps * dim, -1),
        per_step[:, :, dim:].reshape(count, steps * (rows - dim), -1),
    )


def _join_halves(lifts: Array, inputs: int, rows: int, dim: int) -> Array:
    """Lifts of 2k steps from adjacent pairs of lifts of k steps ([2P, k ``rows``, k W + D],
    with ``inputs`` = k W input columns before the D carry columns, and each step's ``rows``
    its D state rows, then its readout rows)."""
    first, second = lifts[0::2], lifts[1::2]
    pairs, height, columns = first.shape
    last = first[:, height - rows : height - rows + dim]  # its last state: [P, D, k W + D]
    through = second[..., inputs:] @ last  # the second half's dependence via that state
    joined = zeros(lifts, (pairs, 2 * height, columns + inputs))
    joined[:, :height, :inputs] = first[..., :inputs]
    joined[:, :height, 2 * inputs :] = first[..., inputs:]
    joined[:, height:, :inputs] = through[..., :inputs]
    joined[:, height:, inputs : 2 * inputs] = second[..., :inputs]
    joined[:, height:, 2 * inputs :] = through[..., inputs:]
    return joined


def run_lifted(
    initial: Tensor, inputs: Tensor, maps: list[Tensor], *, varying_chunks: int
) -> list[Tensor]:
    """States [B, T, D] and readouts [B, T, R] from ``initial`` x_{-1} [B, D] and ``inputs``
    u [B, T, W]; ``maps`` are the lifted state matrices [C, K D, K W + D] (first) and then those
    of the readouts [C, K R, K W + D] (:class:`LiftedChunks`).

    The maps hold the matrices of the first ``varying_chunks`` chunks and, if there are more
    chunks, after them those shared by every later chunk. Each chunk is one product per output,
    written to the batch-major results in place (strided 2-d views): fresh memory is what a run
    of large batches pays for most, so little is allocated beyond the results. Under autograd
    the chunks are concatenated instead (``out=`` has no gradient).
    """
    batch, steps, width = inputs.shape
    dim = initial.shape[-1]
    chunk = maps[0].shape[1] // dim
    sizes = [m.shape[1] // chunk for m in maps]
    tracked = records_gradient(initial, inputs, *maps)
    # Every chunk's views made at once (one call each): per-chunk indexing is what a run of
    # small products pays for besides the products.
    transposed = [m.mT.unbind(0) for m in maps]
    input_chunks = inputs.reshape(batch, steps * width).split(chunk * width, dim=1)
    results = [None if tracked else inputs.new_empty(batch, steps * n) for n in sizes]
    targets = None if tracked else [r.split(chunk * n, dim=1) for r, n in zip(results, sizes)]
    parts: list[list[Tensor]] = [[] for _ in maps]
    before = initial
    for c, chunk_inputs in enumerate(input_chunks):
        k = chunk_inputs.shape[1] // width
        chunk_maps = [t[min(c, varying_chunks)] for t in transposed]
        if k < chunk:  # the top-left blocks (the matrices are block lower-triangular)
            keep = torch.cat(
                [torch.arange(k * width), torch.arange(chunk * width, chunk * width + dim)]
            ).to(inputs.device)
            chunk_maps = [m[keep, : k * n] for m, n in zip(chunk_maps, sizes)]
        # One operand [u_s..u_{s+k-1}, x_{s-1}] per chunk: a single product per output, with
        # an inner size BLAS handles well (an extra [B, D] x [D, k D] product is slow).
        operand = torch.cat([chunk_inputs, before], dim=1)
        for i, m in enumerate(chunk_maps):
            if tracked:
                parts[i].append(operand @ m)
            else:
                torch.mm(operand, m, out=targets[i][c])
        state = parts[0][-1] if tracked else targets[0][c]
        before = state[:, -dim:]
    if tracked:
        results = [torch.cat(p, dim=1) for p in parts]
    return [r.view(batch, steps, n) for r, n in zip(results, sizes)]


def chunked_maps(maps: Array, chunk: int, count: int) -> Array:
    """Per-step maps [T, ...] as ``count`` chunks [C, K, ...] for :func:`lift_chunks`, padded
    with the last step's map. With ``constant_from`` in chunk ``count - 1`` or before, the last
    chunk is that of the constant tail (the padding rows are never read)."""
    head = maps[: count * chunk]
    pad = count * chunk - head.shape[0]
    if pad:
        xp = namespace(maps)
        head = xp.concat([head, xp.broadcast_to(maps[-1:], (pad, *maps.shape[1:]))], 0)
    return head.reshape(count, chunk, *maps.shape[1:])
