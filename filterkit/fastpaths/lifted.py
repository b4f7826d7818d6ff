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
innovations and their whitened values.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import records_gradient

# Steps per chunk: the products grow with K (K W x K D blocks, half of them zero) and their
# number shrinks with 1 / K; 8 and 16 measured the same at B = 1024, D = 4, and 16 halves the
# calls for small batches.
CHUNK_STEPS = 16


@dataclass
class LiftedChunks:
    """The lifted matrices of ``count`` chunks of ``steps`` steps each ([count, ...] leading).

    ``states`` [C, K D, K W + D] and ``readouts`` [C, K R, K W + D] map a chunk's inputs
    [u_s; ...; u_{s+K-1}] and the state before it, x_{s-1}, to its states and readouts; block i
    of the rows is the chunk's (i+1)-th step.
    """

    states: Tensor
    readouts: Tensor

    def readout_groups(self, sizes: list[int]) -> list[Tensor]:
        """The readout rows split into groups of ``sizes`` readouts per step ([C, K R_g, n]
        each), so that each group fills its own contiguous result."""
        count, rows, columns = self.readouts.shape
        per_step = self.readouts.reshape(count, -1, sum(sizes), columns)
        return [part.reshape(count, -1, columns) for part in per_step.split(sizes, dim=2)]


def lift_chunks(
    state_maps: Tensor, input_maps: Tensor, readout_state: Tensor, readout_input: Tensor
) -> LiftedChunks:
    """Lift chunks of K steps (K a power of two): ``state_maps`` A [C, K, D, D], ``input_maps``
    G [C, K, D, W], ``readout_state`` F [C, K, R, D] and ``readout_input`` E [C, K, R, W].

    By doubling, all chunks at once: one step is its own lift ([G | A] and [E | F]), and two
    adjacent lifts of k steps make one of 2k. The second half's states and readouts depend on
    the first half's inputs and on the state before through the first half's last state, so its
    carry columns times that last row give its new columns; log2 K rounds of a few operators.
    """
    count, steps, dim, width = input_maps.shape
    if steps & (steps - 1):
        raise ValueError(f"lift_chunks: expected a power of two steps per chunk, got {steps}")
    states = torch.cat([input_maps, state_maps], dim=-1).reshape(count * steps, dim, -1)
    readouts = torch.cat([readout_input, readout_state], dim=-1).reshape(
        count * steps, -1, dim + width
    )
    k = 1
    while k < steps:
        states, readouts = _join_halves(states, readouts, k * width)
        k *= 2
    return LiftedChunks(states, readouts)


def _join_halves(states: Tensor, readouts: Tensor, inputs: int) -> tuple[Tensor, Tensor]:
    """Lifts of 2k steps from adjacent pairs of lifts of k steps ([2P, k n, k W + D] each, with
    ``inputs`` = k W input columns before the D carry columns)."""
    first_s, second_s = states[0::2], states[1::2]
    first_r, second_r = readouts[0::2], readouts[1::2]
    dim = states.shape[-1] - inputs
    last = first_s[:, -dim:]  # the first half's last state: [P, D, k W + D]
    blank = states.new_zeros(first_s.shape[0], 1, inputs)

    def join(first: Tensor, second: Tensor) -> Tensor:
        through = second[..., inputs:] @ last  # the second half's dependence via that state
        top = torch.cat(
            [first[..., :inputs], blank.expand(-1, first.shape[1], -1), first[..., inputs:]],
            dim=-1,
        )
        bottom = torch.cat(
            [through[..., :inputs], second[..., :inputs], through[..., inputs:]], dim=-1
        )
        return torch.cat([top, bottom], dim=1)

    return join(first_s, second_s), join(first_r, second_r)


def run_lifted(
    initial: Tensor,
    inputs: Tensor,
    maps: list[Tensor],
    *,
    varying_chunks: int,
    squares: Tensor | None = None,
    squares_chunks: int | None = None,
) -> list[Tensor]:
    """States [B, T, D] and readouts [B, T, R_g] from ``initial`` x_{-1} [B, D] and ``inputs``
    u [B, T, W]; ``maps`` are the lifted state matrices [C, K D, K W + D] (first) and those of
    each readout group [C, K R_g, K W + D] (:meth:`LiftedChunks.readout_groups`). With
    ``squares`` [C, K R_s, K W + D], also the sum over steps of the squares of that readout
    group, [B], without keeping it (a chunk's worth at a time: the whitened innovations of the
    log-likelihood), over the first ``squares_chunks`` chunks (default: all).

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
    squared = [] if squares is None else [squares]
    tracked = records_gradient(initial, inputs, *maps, *squared)
    total = initial.new_zeros(batch) if squares is not None else None
    flat_inputs = inputs.reshape(batch, steps * width)
    results = [None if tracked else inputs.new_empty(batch, steps * n) for n in sizes]
    parts: list[list[Tensor]] = [[] for _ in maps]
    columns = chunk * width
    before = initial
    for c, begin in enumerate(range(0, steps, chunk)):
        k = min(chunk, steps - begin)
        chunk_maps = [m[min(c, varying_chunks)] for m in (*maps, *squared)]
        if k < chunk:  # the top-left blocks (the matrices are block lower-triangular)
            keep = torch.cat([torch.arange(k * width), torch.arange(columns, columns + dim)])
            keep = keep.to(inputs.device)
            rows = [*sizes, *(m.shape[1] // chunk for m in squared)]
            chunk_maps = [m[: k * n, keep] for m, n in zip(chunk_maps, rows)]
        # One operand [u_s..u_{s+k-1}, x_{s-1}] per chunk: a single product per output, with
        # an inner size BLAS handles well (an extra [B, D] x [D, k D] product is slow).
        operand = torch.cat([flat_inputs[:, begin * width : (begin + k) * width], before], dim=1)
        if squared and (squares_chunks is None or c < squares_chunks):
            total = total + (operand @ chunk_maps[-1].mT).square().sum(dim=1)
        for i, (m, n) in enumerate(zip(chunk_maps, sizes)):
            if tracked:
                parts[i].append(operand @ m.mT)
            else:
                torch.mm(operand, m.mT, out=results[i][:, begin * n : (begin + k) * n])
        state = parts[0][-1] if tracked else results[0][:, begin * dim : (begin + k) * dim]
        before = state[:, -dim:]
    if tracked:
        results = [torch.cat(p, dim=1) for p in parts]
    outputs = [r.view(batch, steps, n) for r, n in zip(results, sizes)]
    return outputs if squares is None else [*outputs, total]


def chunked_maps(maps: Tensor, chunk: int, count: int) -> Tensor:
    """Per-step maps [T, ...] as ``count`` chunks [C, K, ...] for :func:`lift_chunks`, padded
    with the last step's map. With ``constant_from`` in chunk ``count - 1`` or before, the last
    chunk is that of the constant tail (the padding rows are never read)."""
    head = maps[: count * chunk]
    pad = count * chunk - head.shape[0]
    padded = torch.cat([head, maps[-1:].expand(pad, *maps.shape[1:])]) if pad else head
    return padded.reshape(count, chunk, *maps.shape[1:])
