"""KalmanNet's learned gain (architecture #2) as an update rule of the one :class:`~filterkit.Filter`.

    flt = Filter(process, sensors, update=KalmanNetUpdate())

Written from the description in Revach, Shlezinger, Ni, López Escoriza, van Sloun and Eldar,
"KalmanNet: Neural Network Aided Kalman Filtering for Partially Known Dynamics" (IEEE TSP 2022),
section IV and its architecture #2. At step t, for each modality with the prior mean
``x- = x_{t|t-1}`` [B, D] and the observation ``y_t`` [B, Dz], four difference features, each
L2-normalised per batch element (``F / ||F||``; a zero F stays zero), feed three GRUs:

* F1, observation difference ``y_t - y_{t-1}`` (zero before the modality's first observation);
* F2, innovation ``y_t - h(x-)``;
* F3, forward-evolution difference ``x_{t-1|t-1} - x_{t-1|t-2}``;
* F4, forward-update difference ``x_{t-1|t-1} - x_{t-2|t-2}``.

The cell (one per modality, ``m = D``, ``n = Dz``, ``c_in`` = ``input_multiplier``,
``c_out`` = ``output_multiplier``; every fully connected layer is followed by a ReLU but FC2's
output layer, which is linear)::

    h_Q      = GRU_Q(FC5(F4), h_Q)                              FC5: m -> c_in m,  hidden m^2
    Sigma    = GRU_Sigma([h_Q, FC6(F3)], h_Sigma)              FC6: m -> c_in m,  hidden m^2
    S        = GRU_S([FC1(Sigma), FC7([F1, F2])], h_S)          FC1: m^2 -> n^2, FC7: 2n -> 2 c_in n, hidden n^2
    K        = FC2([Sigma, S])                                  (m^2 + n^2) -> c_out (m^2 + n^2) -> m n (linear output)
    h_Sigma' = FC4([Sigma, FC3([S, K])])                        FC3: (n^2 + m n) -> m^2,  FC4: 2 m^2 -> m^2

and the update is ``x+ = x- + K (y_t - h(x-))`` with ``K`` [B, D, Dz] (``K`` read row-major from
FC2's output). FC3 and FC4 are the paper's backward flow: the prior-covariance GRU's next hidden
state is computed from its output, S and the gain, as ``Sigma - K S K^T`` would be. The initial
hidden states are learned vectors (zeros before training), one per GRU and modality.

Recurrent state: it lives in the belief, a :class:`~filterkit.beliefs.RecurrentGaussian`, whose
``recurrent`` holds ``hidden_q/<m>``, ``hidden_sigma/<m>``, ``hidden_s/<m>``, ``observation/<m>``,
``seen/<m>`` (per modality) and ``posterior``, ``prior``, ``posterior_before`` (the step
history F3 and F4 read). :class:`~filterkit.prediction.RecurrentPrediction` carries it through the
prediction, so the one ``Filter`` loop, its windows, resets (a new initial belief) and masks run
it unchanged: a masked modality skips its correction and keeps its hidden states and its last
observation (``where`` selects every entry); the step history moves on every step (with every
modality masked the posterior is the prior, so F3 is zero at the next step).

Covariance (stated, and checkable by NEES): the network outputs no covariance. The belief's
covariance is propagated with the learned gain as in a Kalman filter with a given gain,
``P- = F P F^T + Q`` (the process model's Jacobian and Q, :class:`LinearizedPrediction`) and the
Joseph form ``P+ = (I - K H) P- (I - K H)^T + K R K^T`` (H the sensor's Jacobian at ``x-``, R the
step's or the sensor's). It would be the error covariance of ``x+`` if the assumed Q, R, F and H
were right and K did not depend on the current noise; KalmanNet's K reads the current innovation
(F2), so it is an approximation even then, and under model mismatch only the assumed model's
estimate: NEES checks it (on the Lorenz benchmark, docs/learned-gains.md). It never enters the
gain.

No log-likelihood. Diagnostics per modality: ``gain`` [B, D, Dz] and ``innovation`` [B, Dz].
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from .._checks import check_choice, check_positive_int
from ..beliefs import Gaussian, RecurrentGaussian
from ..models.base import MeasurementModel
from ..prediction import RecurrentPrediction
from .base import RuleInputs, UpdateOutput, UpdateRule, lazy_sizes, step_noise
from .kalman import joseph_covariance

COVARIANCES = ("estimate", "none")
"""The values of ``KalmanNetUpdate(covariance=...)``."""

HISTORY = ("posterior", "prior", "posterior_before")
"""The step history a :class:`KalmanNetUpdate` belief carries (F3 and F4 read it)."""


def _dense(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, outputs), nn.ReLU())


def normalized(feature: Tensor) -> Tensor:
    """``feature`` [B, K] divided by its L2 norm per batch element; a zero vector stays zero,
    with a zero gradient (a first step's F3 = F4 = 0 exactly: dividing by a small floor instead
    would give it a gradient of 1/floor, which cancels only up to round-off times that)."""
    norm = torch.linalg.vector_norm(feature, dim=-1, keepdim=True)
    positive = norm > 0
    safe = torch.where(positive, norm, torch.ones_like(norm))
    return torch.where(positive, feature / safe, torch.zeros_like(feature))


class KalmanNetCell(nn.Module):
    """One modality's architecture-#2 network: state dimension ``m``, observation dimension ``n``.

    ``forward(f1, f2, f3, f4, h_q, h_sigma, h_s) -> (K [B, m, n], h_q, h_sigma, h_s)`` with
    ``f1``, ``f2`` [B, n], ``f3``, ``f4`` [B, m] (normalised features), ``h_q``, ``h_sigma``
    [B, m^2] and ``h_s`` [B, n^2]; see the module docstring for the layers.
    """

    def __init__(
        self, state_dim: int, obs_dim: int, *, input_multiplier: int, output_multiplier: int
    ) -> None:
        super().__init__()
        m, n = state_dim, obs_dim
        m2, n2 = m * m, n * n
        self.state_dim, self.obs_dim = m, n
        self.fc5 = _dense(m, input_multiplier * m)
        self.fc6 = _dense(m, input_multiplier * m)
        self.fc7 = _dense(2 * n, 2 * input_multiplier * n)
        self.gru_q = nn.GRUCell(input_multiplier * m, m2)
        self.gru_sigma = nn.GRUCell(m2 + input_multiplier * m, m2)
        self.fc1 = _dense(m2, n2)
        self.gru_s = nn.GRUCell(n2 + 2 * input_multiplier * n, n2)
        self.fc2 = nn.Sequential(
            _dense(m2 + n2, output_multiplier * (m2 + n2)),
            nn.Linear(output_multiplier * (m2 + n2), m * n),
        )
        self.fc3 = _dense(n2 + m * n, m2)
        self.fc4 = _dense(2 * m2, m2)
        self.initial_q = nn.Parameter(torch.zeros(m2))
        self.initial_sigma = nn.Parameter(torch.zeros(m2))
        self.initial_s = nn.Parameter(torch.zeros(n2))

    @property
    def gain_layer(self) -> nn.Linear:
        """FC2's last (linear) layer, whose output is the gain read row-major as [m, n]."""
        return self.fc2[-1]

    def forward(
        self,
        f1: Tensor,
        f2: Tensor,
        f3: Tensor,
        f4: Tensor,
        h_q: Tensor,
        h_sigma: Tensor,
        h_s: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The gain K [B, m, n] and the three next hidden states (see the class docstring)."""
        h_q = self.gru_q(self.fc5(f4), h_q)
        sigma = self.gru_sigma(torch.cat([h_q, self.fc6(f3)], dim=-1), h_sigma)
        h_s = self.gru_s(
            torch.cat([self.fc1(sigma), self.fc7(torch.cat([f1, f2], dim=-1))], -1), h_s
        )
        gain = self.fc2(torch.cat([sigma, h_s], dim=-1))
        h_sigma = self.fc4(torch.cat([sigma, self.fc3(torch.cat([h_s, gain], dim=-1))], dim=-1))
        return gain.reshape(-1, self.state_dim, self.obs_dim), h_q, h_sigma, h_s


class KalmanNetUpdate(UpdateRule):
    """KalmanNet's recurrent learned gain (architecture #2) over any process model and sensors.

    Sized by the :class:`~filterkit.Filter` it is given to (state dimension D, each sensor's
    Dz): one :class:`KalmanNetCell` per modality (its own three GRUs), in the process model's
    dtype and device. See the module docstring for the features, the covariance it reports and
    the recurrent state its :class:`~filterkit.beliefs.RecurrentGaussian` belief carries.

    Args:
        input_multiplier: widths of the input layers FC5, FC6, FC7 per feature component.
        output_multiplier: width of FC2's hidden layer per input component.
        covariance: ``'estimate'`` propagates the assumed model's error covariance under the
            learned gain (Joseph form, see the module docstring; NEES checks it); ``'none'``
            reports no covariance (the paper's KalmanNet gives none): the prediction is the mean
            alone and results hold no covariances. The estimate is only as good as the assumed
            model: over a learned model whose Jacobians expand in directions the learned gain
            does not correct, it grows without bound (on a learned soft-arm model it overflowed
            float32 within 22 steps), so the learned presets use ``'none'``.
    """

    belief_type = RecurrentGaussian
    wraps_innovations = True

    def __init__(
        self,
        *,
        input_multiplier: int = 5,
        output_multiplier: int = 40,
        covariance: str = "estimate",
    ) -> None:
        super().__init__()
        self.input_multiplier = check_positive_int("input_multiplier", input_multiplier)
        self.output_multiplier = check_positive_int("output_multiplier", output_multiplier)
        self.covariance = check_choice("covariance", covariance, COVARIANCES)
        self.cells = nn.ModuleDict()
        self.state_dim: int | None = None

    @property
    def reports_covariance(self) -> bool:
        """True for ``covariance='estimate'``."""
        return self.covariance == "estimate"

    @property
    def is_prepared(self) -> bool:
        """Whether a Filter has sized this rule (its parameters exist)."""
        return self.state_dim is not None

    def prepare(
        self,
        state_dim: int,
        *,
        sensors: Mapping[str, MeasurementModel] | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        process_model: object = None,
    ) -> None:
        """Build one cell per modality of ``sensors`` {m: h} for ``state_dim`` (D).

        Called by :class:`~filterkit.Filter`; a rule already sized for other sizes (given to
        another filter) raises instead of silently changing its parameters.
        """
        sized_for = None
        if self.state_dim is not None:
            sized_for = (self.state_dim, {name: cell.obs_dim for name, cell in self.cells.items()})
        dims = lazy_sizes("KalmanNetUpdate", state_dim, sensors, sized_for=sized_for)
        if dims is None:
            return
        for name, obs_dim in dims.items():
            self.cells[name] = KalmanNetCell(
                state_dim,
                obs_dim,
                input_multiplier=self.input_multiplier,
                output_multiplier=self.output_multiplier,
            )
        self.state_dim = state_dim
        self.to(dtype=dtype or torch.get_default_dtype(), device=device)

    def _cells(self) -> nn.ModuleDict:
        if self.state_dim is None:
            raise RuntimeError(
                "KalmanNetUpdate: not sized yet; pass it to a Filter (Filter(process, sensors, "
                "update=KalmanNetUpdate())) or call prepare(state_dim, sensors=...)"
            )
        return self.cells

    def default_prediction(self) -> RecurrentPrediction:
        """EKF moments (:class:`~filterkit.LinearizedPrediction`; the mean alone for
        ``covariance='none'``), the recurrent state carried."""
        return RecurrentPrediction(covariance=self.reports_covariance)

    def start_belief(
        self, initial: Gaussian, *, generator: torch.Generator | None = None
    ) -> RecurrentGaussian:
        """``initial`` with the starting recurrent state: the learned initial hidden states, no
        observation seen, and the step history all at the initial mean (F3 = F4 = 0)."""
        mean = initial.mean
        batch = mean.shape[0]
        recurrent: dict[str, Tensor] = {name: mean for name in HISTORY}
        for name, cell in self._cells().items():
            recurrent[f"hidden_q/{name}"] = cell.initial_q.expand(batch, -1)
            recurrent[f"hidden_sigma/{name}"] = cell.initial_sigma.expand(batch, -1)
            recurrent[f"hidden_s/{name}"] = cell.initial_s.expand(batch, -1)
            recurrent[f"observation/{name}"] = mean.new_zeros(batch, cell.obs_dim)
            recurrent[f"seen/{name}"] = torch.zeros(batch, dtype=torch.bool, device=mean.device)
        return RecurrentGaussian(mean, initial.covariance, recurrent)

    def update_one(
        self,
        prior: RecurrentGaussian,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator=None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """KalmanNet's correction of ``prior`` with ``observation`` [B, Dz] of ``modality``.

        Returns the posterior (mean ``x- + K (y - h(x-))``, Joseph-form covariance with the
        learned K, the modality's next recurrent state) and the diagnostics ``gain`` [B, D, Dz]
        and ``innovation`` [B, Dz]; no log-likelihood.
        """
        cells = self._cells()
        if modality not in cells:
            raise ValueError(
                f"modality: expected one of the sensors this rule was sized for, {list(cells)}, "
                f"got {modality!r}"
            )
        state = prior.recurrent
        predicted, jac = sensor.linearize(prior.mean)
        innovation = sensor.innovation(observation, predicted)
        seen = state[f"seen/{modality}"].unsqueeze(-1)
        # The change between observations wraps like the innovation (an azimuth crossing pi).
        change = sensor.innovation(observation, state[f"observation/{modality}"])
        f1 = torch.where(seen, change, torch.zeros_like(change))
        f3 = state["posterior"] - state["prior"]
        f4 = state["posterior"] - state["posterior_before"]
        gain, h_q, h_sigma, h_s = cells[modality](
            normalized(f1),
            normalized(innovation),
            normalized(f3),
            normalized(f4),
            state[f"hidden_q/{modality}"],
            state[f"hidden_sigma/{modality}"],
            state[f"hidden_s/{modality}"],
        )
        mean = prior.mean + (gain @ innovation.unsqueeze(-1)).squeeze(-1)
        covariance = (
            joseph_covariance(prior.covariance, gain, jac, step_noise(sensor, prior.mean, noise))
            if self.reports_covariance
            else prior.covariance
        )
        recurrent = {
            **state,
            f"hidden_q/{modality}": h_q,
            f"hidden_sigma/{modality}": h_sigma,
            f"hidden_s/{modality}": h_s,
            f"observation/{modality}": observation,
            f"seen/{modality}": torch.ones_like(state[f"seen/{modality}"]),
        }
        return UpdateOutput(
            RecurrentGaussian(mean, covariance, recurrent),
            None,
            {"gain": gain, "innovation": innovation},
        )

    def forward(
        self,
        prior: RecurrentGaussian,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        sensors: Mapping[str, MeasurementModel],
        *,
        generator: torch.Generator | None = None,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
    ) -> UpdateOutput:
        """Fuse the modalities one after the other (:meth:`UpdateRule.forward`; masks keep a
        modality's hidden state), then move the step history on: the posterior before becomes
        ``posterior_before``, this step's prior mean ``prior`` and its posterior mean ``posterior``."""
        if not isinstance(prior, RecurrentGaussian):
            raise TypeError(
                "prior: KalmanNetUpdate needs its recurrent state, expected a RecurrentGaussian "
                f"(start from KalmanNetUpdate.start_belief or a Filter), got {type(prior).__name__}"
            )
        out = super().forward(
            prior,
            observations,
            masks,
            sensors,
            generator=generator,
            measurement_noise=measurement_noise,
            rule_inputs=rule_inputs,
        )
        posterior = out.belief
        recurrent = {
            **posterior.recurrent,
            "posterior_before": prior.recurrent["posterior"],
            "prior": prior.mean,
            "posterior": posterior.mean,
        }
        out.belief = RecurrentGaussian(posterior.mean, posterior.covariance, recurrent)
        return out

    def extra_repr(self) -> str:
        """The options shown by ``repr``."""
        return (
            f"input_multiplier={self.input_multiplier}, output_multiplier={self.output_multiplier}, "
            f"covariance={self.covariance!r}"
        )
