"""A linear time-varying system over whole sequences, evaluated a chunk of steps per product.

For matrices shared by the batch,

    x_t = A_t x_{t-1} + G_t u_t        (state, [B, D])
    r_t = F_t x_{t-1} + E_t u_t        (readout, [B, R])

every state and readout of a chunk of K steps is linear in the state before the chunk and the
chunk's inputs. Stacking them gives the chunk's *lifted* matrices: block lower-triangular
[K D, K W] and [K R, K W] matrices on the inputs and [K D, D], [K R, D] "carries" on the state
before. With them a run is one large matrix product per group of chunks that share their
matrices, a [B, D] product per chunk for the states at the chunk boundaries (the only sequential
part), and one product per group for the carries, instead of T small products. BLAS sees
[B n, K W] x [K W, K D] products instead of [B, D] x [D, D] ones, which is what makes it fast.

Once the system stops changing (``constant_from``), all later chunks share one set of lifted
matrices. This is what the shared-covariance Kalman filter runs once its gains are known
(:mod:`filterkit.shared_kalman`); the state is the posterior mean and the readouts are the
innovations and their whitened values.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# Steps per chunk: the input products grow with K (K W x K D blocks, half of them zero) and the
# sequential boundary products shrink with 1 / K; 8 is the faster of 8 and 16 at B = 1024, D = 4.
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
    lifted: LiftedChunks,
    *,
    varying_chunks: int,
) -> tuple[Tensor, Tensor]:
    """States [B, T, D] and readouts [B, T, R] from ``initial`` x_{-1} [B, D] and ``inputs``
    u [B, T, W].

    ``lifted`` holds the matrices of the first ``varying_chunks`` chunks and, if there are more
    chunks, after them those shared by every later chunk. Each chunk is two products per output,
    read from and written to the batch-major tensors in place (strided 2-d views, no copies):
    fresh memory is what a run of large batches pays for most, so nothing is allocated beyond
    the results. Under autograd the chunks are concatenated instead (``out=`` has no gradient).
    """
    batch, steps, width = inputs.shape
    dim = initial.shape[-1]
    chunk = lifted.states.shape[1] // dim
    rdim = lifted.readouts.shape[1] // chunk
    tracked = torch.is_grad_enabled() and any(
        t.requires_grad for t in (initial, inputs, lifted.states, lifted.readouts)
    )
    flat_inputs = inputs.reshape(batch, steps * width)
    states = None if tracked else inputs.new_empty(batch, steps * dim)
    readouts = None if tracked else inputs.new_empty(batch, steps * rdim)
    state_parts, readout_parts = [], []
    # Each lifted matrix transposed and split into its input and carry columns, once.
    columns = chunk * width
    split = [
        (s[:, :columns].mT, s[:, columns:].mT, r[:, :columns].mT, r[:, columns:].mT)
        for s, r in zip(lifted.states, lifted.readouts)
    ]
    before = initial
    for c, begin in enumerate(range(0, steps, chunk)):
        k = min(chunk, steps - begin)
        u = flat_inputs[:, begin * width : (begin + k) * width]
        state_in, state_carry, readout_in, readout_carry = split[min(c, varying_chunks)]
        if k < chunk:  # the top-left blocks (the matrices are block lower-triangular)
            state_in, state_carry = state_in[: k * width, : k * dim], state_carry[:, : k * dim]
            readout_in = readout_in[: k * width, : k * rdim]
            readout_carry = readout_carry[:, : k * rdim]
        if tracked:
            state = torch.addmm(before @ state_carry, u, state_in)
            state_parts.append(state)
            readout_parts.append(torch.addmm(before @ readout_carry, u, readout_in))
        else:
            state = states[:, begin * dim : (begin + k) * dim]
            torch.mm(before, state_carry, out=state).addmm_(u, state_in)
            readout = readouts[:, begin * rdim : (begin + k) * rdim]
            torch.mm(before, readout_carry, out=readout).addmm_(u, readout_in)
        before = state[:, -dim:]
    if tracked:
        states, readouts = torch.cat(state_parts, dim=1), torch.cat(readout_parts, dim=1)
    return states.view(batch, steps, dim), readouts.view(batch, steps, rdim)


def chunked_maps(maps: Tensor, chunk: int, count: int) -> Tensor:
    """Per-step maps [T, ...] as ``count`` chunks [C, K, ...] for :func:`lift_chunks`, padded
    with the last step's map. With ``constant_from`` in chunk ``count - 1`` or before, the last
    chunk is that of the constant tail (the padding rows are never read)."""
    head = maps[: count * chunk]
    pad = count * chunk - head.shape[0]
    padded = torch.cat([head, maps[-1:].expand(pad, *maps.shape[1:])]) if pad else head
    return padded.reshape(count, chunk, *maps.shape[1:])
