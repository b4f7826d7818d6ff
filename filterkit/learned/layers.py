"""Stochastic linear layers (Flipout, MC dropout) and the MLPs built from them.

Learned filters need a network that gives every ensemble member or particle its own sample of the
weights, at training *and* test time (α-MDF's "stochastic layers"). The filter flattens members
into rows, so a layer here perturbs every row of its input batch independently:

* ``kind='flipout'``: a Gaussian weight posterior N(mean, softplus(rho)^2) sampled with Flipout
  (Wen et al. 2018): one weight perturbation per call, decorrelated across rows by random sign
  flips of the row's inputs and outputs, so a whole batch costs two matrix products, not one weight
  sample per row.
* ``kind='dropout'``: MC dropout (Gal & Ghahramani 2016), dropping layer inputs, i.e. weight
  columns, independently per row.
* ``kind='none'``: a plain affine layer, so that one layer type serves every configuration.

Stochastic layers ignore ``train()`` / ``eval()``; sampling stops only under :func:`deterministic`
(or with ``layer.deterministic = True``), which uses the mean weights. They draw from torch's
global generator, or from ``layer.generator`` when set (:func:`sampling_generator` sets it for a
whole model, which is how a filter's ``generator=`` reaches them).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_choice, check_positive_int
from ..draws import draw

LAYER_KINDS = ("flipout", "dropout", "none")

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,
}


def inverse_softplus(value: float) -> float:
    """``y`` with ``softplus(y) = value`` (for initialising softplus-parameterised scales)."""
    if value <= 0:
        raise ValueError(f"value: expected a positive number, got {value!r}")
    # log(expm1(v)) overflows for large v, where softplus is the identity to double precision.
    return value if value > 30.0 else math.log(math.expm1(value))


_SIGN_BIT = -(2**31)  # 0x80000000 as an int32
_FLOAT32_ONE = 0x3F800000  # the bit pattern of 1.0f


def _rademacher(
    shape: torch.Size, like: Tensor, generator: torch.Generator | None = None
) -> Tensor:
    """Independent ±1 signs of ``like``'s dtype and device, ``shape`` [..., n].

    The CPU generator's cost is per number drawn, so 32 signs come from the bits of each random
    32-bit integer; each bit is moved to the sign bit of 1.0f, which gives float32 ±1 with no
    conversion pass. Together a fifth of the time of one integer draw per sign (at batch 32 the
    sign draws were α-MDF's largest cost).
    """
    *lead, n = shape
    words = draw("bits", (*lead, (n + 31) // 32), like, generator)
    to_sign_bit = 31 - torch.arange(32, dtype=torch.int32, device=like.device)
    patterns = (
        (words.unsqueeze(-1) << to_sign_bit).bitwise_and_(_SIGN_BIT).bitwise_or_(_FLOAT32_ONE)
    )
    signs = patterns.flatten(-2)[..., :n].view(torch.float32)
    return signs if like.dtype == torch.float32 else signs.to(like.dtype)


class StochasticLinear(nn.Module):
    """Affine layer ``[..., in_features] -> [..., out_features]`` whose weights are sampled per row.

    Every index of the leading axes (a row) gets its own perturbation. ``weight`` [out, in] and
    ``bias`` [out] are the means for every kind; Flipout adds ``weight_rho`` and ``bias_rho``, the
    posterior standard deviations through softplus.

    Args:
        in_features: input width.
        out_features: output width.
        kind: 'flipout', 'dropout' or 'none'.
        prior_std: standard deviation of the zero-mean Gaussian prior in :meth:`kl_divergence`.
        dropout: drop probability for ``kind='dropout'``.
        init_std: initial posterior standard deviation for Flipout; ``None`` gives a tenth of the
            mean's initial scale ``1/sqrt(in_features)``, so an untrained layer is a mild
            perturbation of a deterministic one rather than noise-dominated.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        kind: str = "flipout",
        prior_std: float = 1.0,
        dropout: float = 0.1,
        init_std: float | None = None,
    ) -> None:
        super().__init__()
        self.in_features = check_positive_int("in_features", in_features)
        self.out_features = check_positive_int("out_features", out_features)
        self.kind = check_choice("kind", kind, LAYER_KINDS)
        if not prior_std > 0:
            raise ValueError(f"prior_std: expected a positive number, got {prior_std!r}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {dropout!r}")
        if init_std is not None and not init_std > 0:
            raise ValueError(f"init_std: expected a positive number or None, got {init_std!r}")
        self.prior_std = float(prior_std)
        self.dropout = float(dropout)
        self.deterministic = False
        self.generator: torch.Generator | None = None
        self.weight = nn.Parameter(torch.empty(out_features, in_features))
        self.bias = nn.Parameter(torch.empty(out_features))
        # The mean's initialisation is nn.Linear's, so kind='none' behaves like nn.Linear.
        bound = 1.0 / math.sqrt(in_features)
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5.0))
        nn.init.uniform_(self.bias, -bound, bound)
        if kind == "flipout":
            std = 0.1 * bound if init_std is None else init_std
            rho = inverse_softplus(std)
            self.weight_rho = nn.Parameter(torch.full((out_features, in_features), rho))
            self.bias_rho = nn.Parameter(torch.full((out_features,), rho))

    @property
    def stochastic(self) -> bool:
        """Whether the next call samples (a stochastic kind, not switched to its mean)."""
        return self.kind != "none" and not self.deterministic

    def forward(self, x: Tensor) -> Tensor:
        """``x`` [..., in_features] -> [..., out_features]; every row draws its own weights
        (Flipout) or dropout mask, also in ``eval()``, unless the layer is deterministic.
        """
        if not self.stochastic:
            return F.linear(x, self.weight, self.bias)
        if self.kind == "dropout":
            keep = draw("uniform", tuple(x.shape), x, self.generator) >= self.dropout
            return F.linear(x * keep / (1.0 - self.dropout), self.weight, self.bias)
        weight_noise = draw("normal", tuple(self.weight_rho.shape), self.weight_rho, self.generator)
        bias_noise = draw("normal", tuple(self.bias_rho.shape), self.bias_rho, self.generator)
        perturbation = F.softplus(self.weight_rho) * weight_noise
        bias_perturbation = F.softplus(self.bias_rho) * bias_noise
        signs = _rademacher(
            x.shape[:-1] + (self.in_features + self.out_features,), x, self.generator
        )
        sign_in, sign_out = signs.split((self.in_features, self.out_features), dim=-1)
        # The bias is a weight on a constant input, so it is flipped with the row's output signs
        # like the weights: each row still sees N(bias, std^2) with one draw for the whole batch.
        flipped = F.linear(x * sign_in, perturbation, bias_perturbation) * sign_out
        return F.linear(x, self.weight, self.bias) + flipped

    def repeated(self, x: Tensor, size: int) -> Tensor:
        """The layer on every row of ``x`` [N, in] repeated ``size`` times -> [N * size, out].

        Output rows ``n * size .. (n + 1) * size - 1`` belong to input row n, each with its own
        sample, as ``self(x.repeat_interleave(size, dim=0))``. For Flipout it is cheaper and
        exact: a repetition with its own weight draw gives an output
        ``N(W x + b, softplus(rho)^2 x^2 + softplus(rho_b)^2)`` independent of the others, so the
        mean and the variance are computed once per distinct row and only the noise per
        repetition (the local reparameterisation trick); Flipout's shared perturbation would
        only approximate that independence.
        """
        size = check_positive_int("size", size)
        if not self.stochastic:
            return F.linear(x, self.weight, self.bias).repeat_interleave(size, dim=0)
        if self.kind == "dropout":
            return self(x.repeat_interleave(size, dim=0))
        mean = F.linear(x, self.weight, self.bias)
        variance = F.linear(
            x.square(), F.softplus(self.weight_rho).square(), F.softplus(self.bias_rho).square()
        )
        noise = draw("normal", (*x.shape[:-1], size, self.out_features), x, self.generator)
        out = mean.unsqueeze(-2) + variance.sqrt().unsqueeze(-2) * noise
        return out.reshape(-1, self.out_features)

    def kl_divergence(self) -> Tensor:
        """KL(posterior || N(0, prior_std^2)) summed over weights and bias; 0 for non-Bayesian kinds."""
        if self.kind != "flipout":
            return self.weight.new_zeros(())
        total = self.weight.new_zeros(())
        for mean, rho in ((self.weight, self.weight_rho), (self.bias, self.bias_rho)):
            std = F.softplus(rho)
            ratio = (std / self.prior_std) ** 2
            total = (
                total + 0.5 * (ratio + (mean / self.prior_std) ** 2 - 1.0 - torch.log(ratio)).sum()
            )
        return total

    def extra_repr(self) -> str:
        """The sizes and kind shown by ``repr``."""
        extra = f", dropout={self.dropout}" if self.kind == "dropout" else ""
        return f"in_features={self.in_features}, out_features={self.out_features}, kind={self.kind!r}{extra}"


def activation_module(name: str) -> nn.Module:
    """A fresh activation module by name (see ``ACTIVATIONS``)."""
    return ACTIVATIONS[check_choice("activation", name, tuple(ACTIVATIONS))]()


def mlp(
    sizes: Sequence[int],
    *,
    activation: str = "relu",
    stochastic: str | None = None,
    final_activation: bool = False,
    dropout: float = 0.1,
    prior_std: float = 1.0,
    init_std: float | None = None,
) -> nn.Sequential:
    """Multilayer perceptron ``[..., sizes[0]] -> [..., sizes[-1]]`` of :class:`StochasticLinear` layers.

    ``stochastic`` (None, 'flipout' or 'dropout') is the kind of every layer; ``final_activation``
    also puts the activation after the last layer. The other options go to each layer.
    """
    sizes = list(sizes)
    if len(sizes) < 2:
        raise ValueError(f"sizes: expected at least an input and an output size, got {sizes}")
    for size in sizes:
        check_positive_int("sizes", size)
    kind = (
        "none"
        if stochastic is None
        else check_choice("stochastic", stochastic, ("flipout", "dropout"))
    )
    check_choice("activation", activation, tuple(ACTIVATIONS))
    layers: list[nn.Module] = []
    for index, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(
            StochasticLinear(
                n_in, n_out, kind=kind, prior_std=prior_std, dropout=dropout, init_std=init_std
            )
        )
        if index < len(sizes) - 2 or final_activation:
            layers.append(activation_module(activation))
    return nn.Sequential(*layers)


def repeated_rows(network: nn.Module, x: Tensor, size: int) -> Tensor:
    """``network(x.repeat_interleave(size, dim=0))`` for ``x`` [N, in], every repetition its own sample.

    When the network is an ``nn.Sequential`` starting with a :class:`StochasticLinear` (as
    :func:`mlp` builds them), that layer runs through :meth:`StochasticLinear.repeated`, once per
    distinct row; the rest runs on the repeated rows.
    """
    if (
        isinstance(network, nn.Sequential)
        and len(network)
        and isinstance(network[0], StochasticLinear)
    ):
        return network[1:](network[0].repeated(x, size))
    return network(x.repeat_interleave(size, dim=0))


def stochastic_layers(module: nn.Module) -> Iterator[StochasticLinear]:
    """All :class:`StochasticLinear` layers inside ``module`` (itself included)."""
    return (m for m in module.modules() if isinstance(m, StochasticLinear))


@contextmanager
def _layers_set(module: nn.Module, name: str, value: object) -> Iterator[nn.Module]:
    """Within the block, attribute ``name`` of every stochastic layer of ``module`` is ``value``;
    the previous values are restored on exit, so blocks nest."""
    layers = list(stochastic_layers(module))
    saved = [getattr(layer, name) for layer in layers]
    for layer in layers:
        setattr(layer, name, value)
    try:
        yield module
    finally:
        for layer, previous in zip(layers, saved):
            setattr(layer, name, previous)


@contextmanager
def sampling_generator(module: nn.Module, generator: torch.Generator | None) -> Iterator[nn.Module]:
    """Within the block, every stochastic layer of ``module`` draws from ``generator``.

    ``None`` leaves the layers as they are (the global generator unless one is already set). The
    previous generators are restored on exit, so blocks nest.
    """
    if generator is None:
        yield module
        return
    with _layers_set(module, "generator", generator):
        yield module


@contextmanager
def deterministic(module: nn.Module, enabled: bool = True) -> Iterator[nn.Module]:
    """Within the block, every stochastic layer of ``module`` uses its mean weights (no sampling).

    The previous settings are restored on exit, so blocks nest. ``enabled=False`` forces sampling.
    """
    with _layers_set(module, "deterministic", enabled):
        yield module
