"""Sensor encoders of the latent filters.

* :class:`LatentEnsembleEncoder` (α-MDF's s^m): a raw observation [N, ...] becomes a latent
  observation *ensemble* [N, E, d]: a deterministic trunk runs once (an image CNN; nothing for
  vectors), then stochastic layers run E times on repeated rows, one draw per member.
* :class:`GaussianEncoder` (the fusion baselines): features -> a diagonal Gaussian (mean and
  variances [N, d]) in the latent space, to be fused and sampled with the reparameterisation trick.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_choice, check_positive_int
from ..learned.layers import inverse_softplus, mlp, repeated_rows
from ..learned.sensors import ResNet18Encoder, SmallCNNEncoder


def image_trunk(kind: str, shape: Sequence[int], features: int) -> nn.Module:
    """Deterministic image trunk [N, C, H, W] -> [N, features] (after a ReLU).

    'small_cnn': stride-2 convolutions and a fully connected layer (square images);
    'resnet18': ResNet-18 then the paper's two fully connected layers of ``features`` (2048).
    """
    check_choice("image_encoder", kind, ("small_cnn", "resnet18"))
    channels, height, width = (check_positive_int("shape", s) for s in shape)
    if kind == "small_cnn":
        if height != width:
            raise ValueError(f"shape: the small CNN takes square images, got {height}x{width}")
        net: nn.Module = SmallCNNEncoder(features, channels=channels, size=height)
    else:
        net = ResNet18Encoder(features, channels=channels, fc=(features,), stochastic_hidden=())
    return nn.Sequential(net, nn.ReLU())


class LatentEnsembleEncoder(nn.Module):
    """``encoder(raw [N, ...], size) -> [N, size, latent_dim]``: trunk once, stochastic head ``size`` times.

    Args:
        head: rows [R, feature_dim] -> [R, latent_dim] (stochastic layers: a sample per row).
        trunk: raw [N, ...] -> [N, feature_dim], run once per observation; None for vectors.
    """

    def __init__(self, head: nn.Module, trunk: nn.Module | None = None) -> None:
        super().__init__()
        self.trunk = trunk
        self.head = head

    @classmethod
    def for_vectors(
        cls,
        input_dim: int,
        latent_dim: int,
        *,
        hidden: Sequence[int] = (128, 256, 512),
        stochastic: str | None = "flipout",
    ) -> LatentEnsembleEncoder:
        """α-MDF's low-dimensional encoder: stochastic ``input_dim -> hidden -> latent_dim``."""
        return cls(mlp((input_dim, *hidden, latent_dim), stochastic=stochastic))

    @classmethod
    def for_images(
        cls,
        shape: Sequence[int],
        latent_dim: int,
        *,
        kind: str = "small_cnn",
        features: int = 256,
        hidden: Sequence[int] = (64,),
        stochastic: str | None = "flipout",
    ) -> LatentEnsembleEncoder:
        """An image encoder: :func:`image_trunk`, then stochastic ``features -> hidden -> latent_dim``."""
        return cls(
            mlp((features, *hidden, latent_dim), stochastic=stochastic),
            image_trunk(kind, shape, features),
        )

    def forward(self, raw: Tensor, size: int) -> Tensor:
        """Latent observation ensemble [N, size, d] from raw observations [N, ...] (each row drawn ``size`` times)."""
        rows = raw.shape[0]
        features = raw if self.trunk is None else self.trunk(raw)
        if features.dim() != 2:
            raise ValueError(
                f"raw: expected vectors [N, D] (or an image trunk), got features of shape {list(features.shape)}"
            )
        out = repeated_rows(self.head, features, size)
        return out.reshape(rows, size, out.shape[-1])


class GaussianEncoder(nn.Module):
    """Features [N, F] -> (mean [N, d], variances [N, d]) with ``variances >= min_std^2``."""

    def __init__(
        self, feature_dim: int, latent_dim: int, *, min_std: float = 1e-3, init_std: float = 0.1
    ) -> None:
        super().__init__()
        self.latent_dim = check_positive_int("latent_dim", latent_dim)
        if not 0 < min_std < init_std:
            raise ValueError(
                f"min_std, init_std: expected 0 < min_std < init_std, got {min_std!r}, {init_std!r}"
            )
        self.min_std = float(min_std)
        self.mean = nn.Linear(check_positive_int("feature_dim", feature_dim), latent_dim)
        self.std = nn.Linear(feature_dim, latent_dim)
        with torch.no_grad():
            self.std.weight.mul_(1e-2)
            self.std.bias.fill_(inverse_softplus(init_std - min_std))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean [N, d], variances [N, d])`` from ``features`` [N, F]; variances >= ``min_std^2``."""
        std = self.min_std + F.softplus(self.std(features))
        return self.mean(features), std.square()


def feature_extractor(
    spec, *, hidden: Sequence[int], kind: str, image_features: int
) -> tuple[nn.Module, int]:
    """Deterministic per-modality features for the fusion baselines: (module, feature width).

    ``spec`` is a vector size (an MLP with ``hidden`` widths) or [C, H, W] (an image trunk).
    """
    if isinstance(spec, tuple):
        return image_trunk(kind, spec, image_features), image_features
    hidden = tuple(hidden)
    if not hidden:
        return nn.Identity(), spec
    return mlp((spec, *hidden), final_activation=True), hidden[-1]
