"""Non-finite values inside a filter raise one clear error naming filter, step, sequence, modality."""

from __future__ import annotations

import pytest
import torch

from filterkit import (
    EnsembleKalmanUpdate,
    Filter,
    FunctionMeasurementModel,
    Gaussian,
    KalmanUpdate,
    ParticleUpdate,
    UnscentedUpdate,
)
from filterkit._checks import FilterNumericalError
from filterkit.beliefs import Particles
from filterkit.tasks import get_task
from filterkit.updates.resampling import resample

STEPS, BATCH, BAD_SEQUENCE, BAD_STEP = 12, 3, 1, 5


def _log_sensor() -> FunctionMeasurementModel:
    """``log(angle + 1)``: NaN for angles below -1, the sensor of the issue."""
    return FunctionMeasurementModel(
        lambda x: torch.log(x[:, :1] + 1.0),
        state_dim=2,
        obs_dim=1,
        noise_covariance=torch.tensor([[0.01]], dtype=torch.float64),
    )


def _problem():
    """A pendulum with the log sensor; sequence BAD_SEQUENCE's observation at BAD_STEP is so low
    that the update drives the angle below -1, where the next step's prediction through the
    sensor is NaN."""
    task = get_task("pendulum")
    angle = torch.full((BATCH, STEPS, 1), 0.1, dtype=torch.float64)
    observations = {"angle": torch.log(angle + 1.0)}
    observations["angle"][BAD_SEQUENCE, BAD_STEP] = -30.0
    initial = Gaussian(
        torch.tensor([[0.1, 0.0]], dtype=torch.float64),
        0.01 * torch.eye(2, dtype=torch.float64).unsqueeze(0),
    )
    actions = torch.zeros(BATCH, STEPS, task.action_dim, dtype=torch.float64)
    return task.process_model, observations, initial, actions


RULES = {
    "ekf": lambda: KalmanUpdate(),
    "ukf": lambda: UnscentedUpdate(),
    "enkf": lambda: EnsembleKalmanUpdate(ensemble_size=50),
}


@pytest.mark.parametrize("name", sorted(RULES))
def test_nan_from_a_sensor_names_filter_step_sequence_and_modality(name: str) -> None:
    process, observations, initial, actions = _problem()
    flt = Filter(process, {"angle": _log_sensor()}, update=RULES[name]())
    with pytest.raises(FilterNumericalError) as caught:
        flt(
            observations,
            initial=initial,
            actions=actions,
            generator=torch.Generator().manual_seed(0),
        )
    error = caught.value
    # The bad observation at BAD_STEP pulls the estimate below -1 (the particle filter keeps its
    # best particles instead), so the sensor is NaN at the next step's prediction.
    assert (error.step, error.sequence, error.modality) == (BAD_STEP + 1, BAD_SEQUENCE, "angle")
    message = str(error)
    assert type(flt.update).__name__ in message
    assert f"at step {BAD_STEP + 1}, sequence {BAD_SEQUENCE}," in message
    assert "modality 'angle'" in message


def test_particle_filter_with_nan_likelihoods_names_the_first_bad_step() -> None:
    """A broad prior puts particles below -1, where ``log(angle + 1)`` is NaN: the issue's
    'index 200 is out of bounds' crash; now one error at step 0, sequence 0."""
    process, observations, initial, actions = _problem()
    broad = Gaussian(initial.mean, torch.eye(2, dtype=torch.float64).unsqueeze(0))
    flt = Filter(process, {"angle": _log_sensor()}, update=ParticleUpdate(num_particles=200))
    with pytest.raises(FilterNumericalError, match=r"step 0, sequence 0, .*'angle'") as caught:
        flt(
            observations, initial=broad, actions=actions, generator=torch.Generator().manual_seed(0)
        )
    assert caught.value.quantity == "log_likelihood"


def test_a_finite_run_is_unchanged_by_the_check() -> None:
    """The same problem without the outlier runs through and matches a run of the step loop."""
    process, observations, initial, actions = _problem()
    observations["angle"][BAD_SEQUENCE, BAD_STEP] = observations["angle"][0, 0]
    flt = Filter(process, {"angle": _log_sensor()}, update=KalmanUpdate())
    result = flt(observations, initial=initial, actions=actions)
    belief = flt.start_belief(initial, batch_size=BATCH)
    for t in range(STEPS):
        _, out = flt.step(
            belief, observations={"angle": observations["angle"][:, t]}, action=actions[:, t]
        )
        belief = out.belief
    torch.testing.assert_close(result.means[:, -1], belief.mean, rtol=0, atol=0)


def test_a_nan_at_a_masked_step_is_not_an_error() -> None:
    """A masked step's values are discarded, so NaN there (placeholder data) is fine."""
    process, observations, initial, actions = _problem()
    masks = {"angle": torch.ones(BATCH, STEPS, dtype=torch.bool)}
    masks["angle"][BAD_SEQUENCE, BAD_STEP] = False
    observations["angle"][BAD_SEQUENCE, BAD_STEP] = float("nan")
    flt = Filter(process, {"angle": _log_sensor()}, update=ParticleUpdate(num_particles=100))
    result = flt(
        observations,
        initial=initial,
        actions=actions,
        masks=masks,
        generator=torch.Generator().manual_seed(0),
    )
    assert bool(torch.isfinite(result.means).all())


def test_resampling_nan_weights_never_indexes_out_of_bounds() -> None:
    """NaN weights inside the loop must not reach ``gather`` with index P (the issue's IndexError)."""
    states = torch.randn(2, 200, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    log_w = torch.full((2, 200), float("nan"), dtype=torch.float64)
    for method in ("systematic", "multinomial", "stratified", "residual"):
        out = resample(Particles(states, log_w), method, generator=torch.Generator().manual_seed(0))
        assert out.states.shape == states.shape


def _indefinite_process():
    """A random walk whose process noise turns indefinite when the state leaves [-5, 5]: the
    UKF's next Cholesky of the prior fails (a LinAlgError inside the step)."""
    from filterkit.models.base import ProcessModel

    class Walk(ProcessModel):
        def __init__(self) -> None:
            super().__init__(state_dim=2)

        def forward(self, state, action=None):
            return state

        def noise_covariance(self, state=None, action=None):
            eye = 0.01 * torch.eye(2, dtype=torch.float64)
            if state is None:
                return eye
            far = (state.abs().amax(dim=-1) > 5.0).to(state.dtype)[:, None, None]
            return eye.expand(state.shape[0], 2, 2) - far * 100.0 * eye

    return Walk()


@pytest.mark.parametrize("covariances", [True, False])
def test_a_failed_factorisation_names_the_step_whether_or_not_covariances_are_kept(covariances):
    sensor = FunctionMeasurementModel(
        lambda x: x,
        state_dim=2,
        obs_dim=2,
        noise_covariance=0.01 * torch.eye(2, dtype=torch.float64),
    )
    flt = Filter(_indefinite_process(), {"y": sensor}, update=UnscentedUpdate())
    observations = torch.zeros(BATCH, STEPS, 2, dtype=torch.float64)
    observations[BAD_SEQUENCE, BAD_STEP:] = 50.0  # the estimate leaves [-5, 5] at BAD_STEP
    initial = Gaussian(
        torch.zeros(1, 2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)[None]
    )
    with pytest.raises(
        FilterNumericalError, match="a covariance lost positive definiteness"
    ) as caught:
        flt({"y": observations}, initial=initial, covariances=covariances)
    assert caught.value.step == BAD_STEP + 1
    assert caught.value.quantity == "covariance"
