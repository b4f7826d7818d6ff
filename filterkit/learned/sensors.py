"""Learned sensors: encoders from raw observations, their heteroscedastic noise, and h(x).

An :class:`Encoder` maps a raw observation [N, ...] (a vector or an image) to z [N, Dz] through
``features`` [N, F] (everything but the last layer) and ``head`` (the last layer). A
:class:`LearnedSensor` adds R(features) or R(z) and the measurement model h(x) that the update
rule compares z with; it is what :class:`filterkit.Filter` takes as ``encoders[modality]``,
with ``sensor.measurement`` as ``sensors[modality]``.

The ResNet-18 trunk (He et al. 2016) is written out here because torchvision is not available.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from .._checks import check_choice, check_floating, check_positive_int, check_tensor
from ..models.base import MeasurementModel
from .layers import StochasticLinear, activation_module, mlp
from .noise import NOISE_STRUCTURES, NoiseModel


def _layer_kind(stochastic: str | None) -> str:
    return (
        "none"
        if stochastic is None
        else check_choice("stochastic", stochastic, ("flipout", "dropout"))
    )


def _check_images(name: str, raw: Tensor, channels: int, size: int | None = None) -> None:
    shape = (None, channels, size, size)
    check_tensor(name, raw, shape)
    check_floating(name, raw)


class Encoder(nn.Module):
    """Raw observation [N, ...] -> z [N, output_dim]; ``features`` [N, feature_dim] feed the last layer."""

    output_dim: int
    feature_dim: int
    head: StochasticLinear

    def features(self, raw: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Input of the last layer, [N, feature_dim] (also the input of a learned R)."""
        raise NotImplementedError

    def forward(self, raw: Tensor) -> Tensor:
        """z [N, output_dim] from the raw observation [N, ...]: the last layer applied to :meth:`features`."""
        return self.head(self.features(raw))


class MLPEncoder(Encoder):
    """Vector observations [N, input_dim] -> [N, output_dim] through an MLP.

    α-MDF's low-dimensional encoder is ``hidden=(128, 256, 512), stochastic='flipout'``.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        *,
        hidden: Sequence[int] = (64, 64),
        stochastic: str | None = None,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.input_dim = check_positive_int("input_dim", input_dim)
        self.output_dim = check_positive_int("output_dim", output_dim)
        hidden = tuple(hidden)
        self.body = (
            mlp(
                (input_dim, *hidden),
                activation=activation,
                stochastic=stochastic,
                final_activation=True,
            )
            if hidden
            else nn.Identity()
        )
        self.feature_dim = hidden[-1] if hidden else input_dim
        self.head = StochasticLinear(self.feature_dim, output_dim, kind=_layer_kind(stochastic))

    def features(self, raw: Tensor) -> Tensor:
        """Hidden features [N, feature_dim] of vector observations ``raw`` [N, input_dim]."""
        check_tensor("raw", raw, (None, self.input_dim))
        return self.body(raw)


class SmallCNNEncoder(Encoder):
    """Images [N, channels, size, size] (64x64 by default) -> [N, output_dim].

    Stride-2 3x3 convolutions (each halves the resolution) with ReLU, then a fully connected
    feature layer and the output layer; ``stochastic`` applies to those two fully connected layers.
    """

    def __init__(
        self,
        output_dim: int,
        *,
        channels: int = 3,
        size: int = 64,
        widths: Sequence[int] = (32, 64, 128, 256),
        feature_dim: int = 256,
        stochastic: str | None = None,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.output_dim = check_positive_int("output_dim", output_dim)
        self.channels = check_positive_int("channels", channels)
        self.size = check_positive_int("size", size)
        self.feature_dim = check_positive_int("feature_dim", feature_dim)
        widths = tuple(check_positive_int("widths", w) for w in widths)
        if not widths:
            raise ValueError("widths: expected at least one convolution width, got ()")
        kind = _layer_kind(stochastic)
        layers: list[nn.Module] = []
        spatial, previous = size, channels
        for width in widths:
            layers += [
                nn.Conv2d(previous, width, kernel_size=3, stride=2, padding=1),
                activation_module(activation),
            ]
            spatial, previous = (
                (spatial + 1) // 2,
                width,
            )  # 3x3, stride 2, padding 1: ceil(size / 2)
        self.convs = nn.Sequential(*layers, nn.Flatten())
        self.fc = nn.Sequential(
            StochasticLinear(previous * spatial * spatial, feature_dim, kind=kind),
            activation_module(activation),
        )
        self.head = StochasticLinear(feature_dim, output_dim, kind=kind)

    def features(self, raw: Tensor) -> Tensor:
        """Features [N, feature_dim] of images ``raw`` [N, C, size, size] (float)."""
        _check_images("raw", raw, self.channels, self.size)
        return self.fc(self.convs(raw))


class _BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convolutions with batch norm, plus the (projected) shortcut."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        # A 1x1 projection only where the shape changes (He et al.'s option B).
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + self.shortcut(x))


class ResNet18Backbone(nn.Module):
    """The ResNet-18 trunk without its classifier: images [N, channels, H, W] -> [N, 512].

    A 7x7/2 convolution and 3x3/2 max pooling, four stages of two basic blocks (64, 128, 256, 512
    channels; stride 2 from the second stage on) and global average pooling. Any H, W works; the
    design resolution is 224x224.
    """

    out_features = 512

    def __init__(self, channels: int = 3) -> None:
        super().__init__()
        self.channels = check_positive_int("channels", channels)
        self.stem = nn.Sequential(
            nn.Conv2d(channels, 64, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages: list[nn.Module] = []
        previous = 64
        for width, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages.append(
                nn.Sequential(_BasicBlock(previous, width, stride), _BasicBlock(width, width, 1))
            )
            previous = width
        self.stages = nn.Sequential(*stages)
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: Tensor) -> Tensor:
        """Pooled features [N, 512] of ``images`` [N, C, H, W] (float)."""
        _check_images("images", images, self.channels)
        return self.pool(self.stages(self.stem(images)))


class ResNet18Encoder(Encoder):
    """Images [N, channels, 224, 224] -> [N, output_dim]: ResNet-18, then α-MDF's image head.

    The head (paper's table): fully connected layers ``fc`` (2048, 2048), stochastic layers
    ``stochastic_hidden`` (512,), and the stochastic output layer. ``stochastic`` is the kind of the
    stochastic layers (None makes them plain).
    """

    def __init__(
        self,
        output_dim: int,
        *,
        channels: int = 3,
        fc: Sequence[int] = (2048, 2048),
        stochastic_hidden: Sequence[int] = (512,),
        stochastic: str | None = None,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.output_dim = check_positive_int("output_dim", output_dim)
        self.backbone = ResNet18Backbone(channels)
        fc, stochastic_hidden = tuple(fc), tuple(stochastic_hidden)
        width = ResNet18Backbone.out_features
        self.fc = (
            mlp((width, *fc), activation=activation, final_activation=True) if fc else nn.Identity()
        )
        width = fc[-1] if fc else width
        self.stochastic_hidden = (
            mlp(
                (width, *stochastic_hidden),
                activation=activation,
                stochastic=stochastic,
                final_activation=True,
            )
            if stochastic_hidden
            else nn.Identity()
        )
        self.feature_dim = stochastic_hidden[-1] if stochastic_hidden else width
        self.head = StochasticLinear(self.feature_dim, output_dim, kind=_layer_kind(stochastic))

    def features(self, raw: Tensor) -> Tensor:
        """Features [N, feature_dim] of images ``raw`` [N, C, H, W]: backbone, ``fc``, stochastic layers."""
        return self.stochastic_hidden(self.fc(self.backbone(raw)))


class LearnedMeasurementModel(MeasurementModel):
    """Learned ``h(x)``: ``state`` [N, D] -> [N, Dz], with a constant fallback R.

    Args:
        state_dim: D.
        obs_dim: Dz.
        indices: when given (Dz state indices), ``h(x) = x[:, indices]`` ("z reads these state
            components"), which is linear; otherwise an MLP with ``hidden`` widths (``()``: affine).
        hidden: the MLP's hidden widths.
        activation: the MLP's activation.
        noise: the fallback R used when the update gets no per-step noise; default a learned
            constant diagonal. It must be constant: h(x) does not see the raw observation.
    """

    def __init__(
        self,
        state_dim: int,
        obs_dim: int,
        *,
        indices: Sequence[int] | None = None,
        hidden: Sequence[int] = (64,),
        activation: str = "relu",
        noise: NoiseModel | None = None,
    ) -> None:
        super().__init__(state_dim, obs_dim)
        if indices is not None:
            indices = [int(i) for i in indices]
            if len(indices) != obs_dim or any(not 0 <= i < state_dim for i in indices):
                raise ValueError(
                    f"indices: expected {obs_dim} (obs_dim) state indices in [0, {state_dim}), got {indices}"
                )
            # A plain list, not an integer buffer: the numpy adapters infer the dtype from buffers.
            self.indices: list[int] | None = indices
            self.net = None
            # A selection has a constant Jacobian and no offset: Kalman filters may share covariances.
            self.is_linear = True
        else:
            self.indices = None
            self.net = mlp((state_dim, *hidden, obs_dim), activation=activation)
        if noise is None:
            noise = NoiseModel(obs_dim)
        if not isinstance(noise, NoiseModel) or noise.kind != "constant" or noise.dim != obs_dim:
            got = (
                f"{noise.kind} NoiseModel of dim {noise.dim}"
                if isinstance(noise, NoiseModel)
                else type(noise).__name__
            )
            raise ValueError(
                f"noise: expected a constant NoiseModel of dim {obs_dim} (obs_dim), got {got}"
            )
        self.noise = noise

    def forward(self, state: Tensor) -> Tensor:
        """Predicted observation [N, Dz] from ``state`` [N, D] (selected components or the MLP)."""
        check_tensor("state", state, (None, self.state_dim))
        if self.net is None:
            return state[:, self.indices]
        return self.net(state)

    def noise_covariance(self, state: Tensor) -> Tensor:
        """The constant fallback R, [1, Dz, Dz]."""
        return self.noise()


class LearnedSensor(nn.Module):
    """One modality's learned sensor: encoder, heteroscedastic R, and h(x) as ``.measurement``.

    Args:
        encoder: raw observation [N, ...] -> z [N, Dz]; ``Dz = encoder.output_dim``.
        state_dim: D of the filter's state, the input of h.
        observation_model: 'learned' (h is an MLP with ``measurement_hidden`` widths, ``()`` for an
            affine map) or 'select' (z is a noisy reading of ``state[:, indices]``).
        indices: the Dz state indices for 'select'.
        noise_input: R is a function of the encoder's 'features' or of the 'observation' z.
        noise_structure: 'diagonal' or 'full' R.
        noise_hidden: hidden width(s) of R's MLP.
        min_std: lower bound of R's standard deviations (and the fallback's), in z's units.
        init_std: starting value of R's standard deviations (and the fallback's), in z's units.
    """

    def __init__(
        self,
        encoder: Encoder,
        state_dim: int,
        *,
        observation_model: str = "learned",
        indices: Sequence[int] | None = None,
        measurement_hidden: Sequence[int] = (64,),
        noise_input: str = "features",
        noise_structure: str = "diagonal",
        noise_hidden: int | Sequence[int] = 64,
        min_std: float = 1e-3,
        init_std: float = 0.1,
    ) -> None:
        super().__init__()
        if not isinstance(encoder, Encoder):
            raise TypeError(
                f"encoder: expected a filterkit.learned Encoder, got {type(encoder).__name__}"
            )
        check_choice("observation_model", observation_model, ("learned", "select"))
        if (observation_model == "select") != (indices is not None):
            raise ValueError(
                f"indices: expected state indices exactly when observation_model='select', "
                f"got observation_model={observation_model!r} and indices={indices!r}"
            )
        self.noise_input = check_choice("noise_input", noise_input, ("features", "observation"))
        check_choice("noise_structure", noise_structure, NOISE_STRUCTURES)
        self.encoder = encoder
        self.obs_dim = encoder.output_dim
        self.noise = NoiseModel(
            self.obs_dim,
            kind="heteroscedastic",
            structure=noise_structure,
            input_dim=encoder.feature_dim if noise_input == "features" else self.obs_dim,
            hidden=noise_hidden,
            min_std=min_std,
            init_std=init_std,
        )
        self.measurement = LearnedMeasurementModel(
            state_dim,
            self.obs_dim,
            indices=indices,
            hidden=measurement_hidden,
            noise=NoiseModel(self.obs_dim, min_std=min_std, init_std=init_std),
        )

    def encode(self, raw: Tensor) -> tuple[Tensor, Tensor]:
        """``raw`` [N, ...] -> (z [N, Dz], R [N, Dz, Dz]), one encoder sample per row."""
        features = self.encoder.features(raw)
        z = self.encoder.head(features)
        return z, self.noise(features if self.noise_input == "features" else z)

    forward = encode

    def encode_ensemble(self, raw: Tensor, size: int) -> tuple[Tensor, Tensor]:
        """``size`` encoder samples per observation: (Z [N, size, Dz], R [N, Dz, Dz]).

        The latent observation ensemble of α-MDF and the perturbed observations of the dEnKF. R
        comes from the noise input averaged over the samples (one R per observation). The raw rows
        are repeated, so a stochastic encoder draws independently for every sample.
        """
        check_positive_int("size", size)
        rows = raw.shape[0]
        features = self.encoder.features(raw.repeat_interleave(size, dim=0))
        z = self.encoder.head(features)
        source = features if self.noise_input == "features" else z
        mean_source = source.reshape(rows, size, -1).mean(dim=1)
        return z.reshape(rows, size, self.obs_dim), self.noise(mean_source)
