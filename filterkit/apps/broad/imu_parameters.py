"""The noise parameters of the quaternion filters: :class:`NoiseParameters` and the tuned
:data:`TUNED_50HZ`.

Noise parameters (:class:`NoiseParameters`) -- tuned on training trials by :func:`tune_noise`:
``gyro_noise`` σ_g (rad/s/√Hz: Q_θ = σ_g² dt I), ``bias_noise`` σ_b (rad/s/√s: Q_b = σ_b² dt I),
``acc_noise`` σ_a (m/s², R_acc = σ_a² I), ``mag_noise`` σ_m (µT, R_mag = σ_m² I), ``acc_adapt`` κ_a
(R_acc × (1 + κ_a (|a| - g)²)) and ``mag_adapt`` κ_m (R_mag × (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²))).
Every parameter may be a float or a tensor [B] (one value per sequence, used by the batched tuner).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from torch import Tensor


@dataclass
class NoiseParameters:
    """Noise densities and adaptation gains of the quaternion filters (see the module docstring).

    The defaults come from a first run of :func:`tune_noise` (EKF, 50 Hz, the default training
    trials of :mod:`filterkit.apps.broad.benchmark`, started from σ_g = 0.01, σ_b = 1e-4, σ_a = 0.5,
    σ_m = 2, κ_a = 1, κ_m = 0.02 with log-steps 1, 0.5, 0.25 and moves ±1, ±2 -- a mean training
    total RMSE of 15.6 deg before and 3.13 deg after); the benchmark refines them further.
    """

    gyro_noise: float | Tensor = 0.003679
    bias_noise: float | Tensor = 3.679e-05
    acc_noise: float | Tensor = 2.241
    mag_noise: float | Tensor = 14.78
    acc_adapt: float | Tensor = 20.09
    mag_adapt: float | Tensor = 0.4017

    def as_dict(self) -> dict[str, float]:
        """``{name: value}`` of every parameter: a float, or a list for a per-sequence tensor [B]."""
        return {
            k: float(v) if not isinstance(v, Tensor) or v.dim() == 0 else v.tolist()
            for k, v in asdict(self).items()
        }

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The parameter names in field order (``gyro_noise``, ``bias_noise``, ``acc_noise``, ...)."""
        return tuple(f.name for f in fields(cls))


TUNED_50HZ = NoiseParameters(
    gyro_noise=0.002865,
    bias_noise=4.724e-05,
    acc_noise=2.241,
    mag_noise=11.51,
    acc_adapt=102.0,
    mag_adapt=0.4017,
)
"""EKF noise parameters from ``python -m filterkit.apps.broad.benchmark --rate 50`` (:func:`tune_noise`
at 50 Hz on the default training trials ``DEFAULT_TRAIN``, starting from the defaults): mean
training total RMSE 2.99 deg. A good start for the UKF, other rates and learned filters."""
