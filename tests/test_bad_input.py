"""Bad input raises ValueError (TypeError for wrong types) naming the argument, what was expected and what came.

No silent broadcasting: a batch size that disagrees between observations, masks, actions and the
initial belief is an error (only the documented batch-1 initial belief expands). The same checks
guard the filterpy adapters; ``make_filter`` rejects unknown names.
"""

from __future__ import annotations

import re

import pytest
import torch

from filterkit import (
    Ensemble,
    EnsembleKalmanUpdate,
    Filter,
    FilterOptions,
    FilterpyEnsembleKalmanFilter,
    FilterpyExtendedKalmanFilter,
    FilterpyKalmanFilter,
    FilterpyUnscentedKalmanFilter,
    FunctionMeasurementModel,
    FunctionProcessModel,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
    MerweScaledSigmaPoints,
    ParticleUpdate,
    UnscentedUpdate,
    make_filter,
)
from filterkit.tasks import get_task

F64 = torch.float64
B, T = 3, 5


@pytest.fixture(scope="module")
def task():
    return get_task("linear", state_dim=3, obs_dim=2, action_dim=1, seed=1)


@pytest.fixture(scope="module")
def seq(task):
    return task.sample(B, T, seed=0)


@pytest.fixture(scope="module")
def kf(task):
    return Filter(task.process_model, task.sensors, update=KalmanUpdate())


def initial_of(task, batch=B):
    return task.initial_belief(batch)


def call(filt, seq, task, **changes):
    kwargs = dict(
        observations=seq.observations, initial=initial_of(task), actions=seq.actions, masks=None
    )
    kwargs.update(changes)
    observations = kwargs.pop("observations")
    return filt(observations, **kwargs)


def exact(text: str) -> str:
    return re.escape(text)


# --------------------------------------------------------------------------------------------
# Observations: type, shape, dtype, device, values, modality names.
# --------------------------------------------------------------------------------------------


def test_observations_not_a_mapping(kf, seq, task):
    with pytest.raises(
        TypeError,
        match=exact(
            "observations: expected a non-empty mapping {modality: [B, T, Dz] tensor}, got Tensor"
        ),
    ):
        call(kf, seq, task, observations=seq.observations["y"])


def test_observations_empty(kf, seq, task):
    with pytest.raises(
        TypeError,
        match=exact("observations: expected a non-empty mapping") + ".*got an empty mapping",
    ):
        call(kf, seq, task, observations={})


def test_observations_not_a_tensor(kf, seq, task):
    with pytest.raises(
        TypeError, match=exact("observations['y']: expected a torch.Tensor [B, T, Dz], got ndarray")
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"].numpy()})


def test_observations_missing_time_axis(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact("observations['y']: expected 3 dimensions [B, T, 2], got shape [3, 2]"),
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"][:, 0]})


def test_observations_wrong_obs_dim(kf, seq, task):
    with pytest.raises(
        ValueError, match=exact("observations['y']: expected shape [B, T, 2], got [3, 5, 1]")
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"][..., :1]})


def test_observations_no_steps(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact(
            "observations['y']: expected at least one time step (T >= 1), got shape [3, 0, 2]"
        ),
    ):
        call(
            kf,
            seq,
            task,
            observations={"y": seq.observations["y"][:, :0]},
            actions=seq.actions[:, :0],
        )


def test_observations_no_sequences(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact(
            "observations['y']: expected at least one sequence (B >= 1), got shape [0, 5, 2]"
        ),
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"][:0]}, actions=seq.actions[:0])


def test_observations_wrong_dtype(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact("observations['y']: expected dtype torch.float64, got torch.float32"),
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"].float()})


def test_observations_wrong_device(kf, seq, task):
    # 'meta' tensors have a device but no data: enough to test the device check without a GPU.
    with pytest.raises(
        ValueError,
        match=exact("initial.mean: expected device meta (that of observations['y']), got cpu"),
    ):
        call(kf, seq, task, observations={"y": seq.observations["y"].to("meta")})


def test_initial_on_another_device(kf, seq, task):
    init = initial_of(task)
    meta = Gaussian(init.mean.to("meta"), init.covariance.to("meta"))
    with pytest.raises(
        ValueError,
        match=exact("initial.mean: expected device cpu (that of observations['y']), got meta"),
    ):
        call(kf, seq, task, initial=meta)


def test_masks_on_another_device(kf, seq, task):
    mask = torch.ones(B, T, dtype=torch.bool, device="meta")
    with pytest.raises(ValueError, match=exact("masks['y']: expected device cpu, got meta")):
        call(kf, seq, task, masks={"y": mask})


def test_actions_on_another_device(kf, seq, task):
    with pytest.raises(ValueError, match=exact("actions: expected device cpu, got meta")):
        call(kf, seq, task, actions=seq.actions.to("meta"))


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_unmasked_observation(kf, seq, task, value):
    obs = seq.observations["y"].clone()
    obs[1, 2, 0] = value
    shown = "nan" if value != value else str(value)
    with pytest.raises(
        ValueError,
        match=exact(
            f"observations['y']: expected finite values where the mask is true, got {shown} at index (1, 2, 0)"
        ),
    ):
        call(kf, seq, task, observations={"y": obs})


def test_non_finite_observation_under_a_true_mask_entry(kf, seq, task):
    obs = seq.observations["y"].clone()
    obs[0, 1, 1] = float("nan")
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[0, 2] = False  # a different step is masked; the NaN one is not
    with pytest.raises(
        ValueError,
        match=exact(
            "observations['y']: expected finite values where the mask is true, got nan at index (0, 1, 1)"
        ),
    ):
        call(kf, seq, task, observations={"y": obs}, masks={"y": mask})


def test_unknown_modality(kf, seq, task):
    with pytest.raises(
        ValueError, match=exact("observations: expected modalities among ['y'], got 'z'")
    ):
        call(kf, seq, task, observations={"z": seq.observations["y"]})


def test_unknown_mask_modality(kf, seq, task):
    with pytest.raises(ValueError, match=exact("masks: expected modalities among ['y'], got 'z'")):
        call(kf, seq, task, masks={"z": torch.ones(B, T, dtype=torch.bool)})


# --------------------------------------------------------------------------------------------
# Measurement noise (a full R per step, nothing else) and rule inputs.
# --------------------------------------------------------------------------------------------


def full_r(batch=B, steps=T, dz=2):
    """A valid-looking R [batch, steps, dz, dz]."""
    return 0.1 * torch.eye(dz, dtype=F64).expand(batch, steps, dz, dz)


R_SHAPE = "measurement_noise['y']: expected a full R per step [B, T, Dz, Dz] = [3, 5, 2, 2], "
RULE_INPUT_HINT = (
    "; a per-step factor on R or diagonal variances are rule inputs (rule_inputs=..., see the "
    "update rule's input_specs)"
)


@pytest.mark.parametrize(
    "noise,message",
    [
        (full_r()[:, 0], R_SHAPE + "got shape [3, 2, 2]" + RULE_INPUT_HINT),  # one step's R
        (torch.ones(B, T, dtype=F64), R_SHAPE + "got shape [3, 5]" + RULE_INPUT_HINT),  # a factor
        (torch.ones(B, T, 2, dtype=F64), R_SHAPE + "got shape [3, 5, 2]" + RULE_INPUT_HINT),
        (full_r(dz=1), R_SHAPE + "got shape [3, 5, 1, 1]"),
        (full_r(batch=1), R_SHAPE + "got shape [1, 5, 2, 2]"),  # no silent broadcast
        (full_r(steps=4), R_SHAPE + "got shape [3, 4, 2, 2]"),
    ],
)
def test_measurement_noise_wrong_shape(kf, seq, task, noise, message):
    with pytest.raises(ValueError, match=exact(message) + "$"):
        call(kf, seq, task, measurement_noise={"y": noise})


def test_measurement_noise_wrong_type_dtype_or_modality(kf, seq, task):
    with pytest.raises(
        TypeError,
        match=exact(
            "measurement_noise['y']: expected a tensor R [B, T, Dz, Dz] = [3, 5, 2, 2], got ndarray"
        ),
    ):
        call(kf, seq, task, measurement_noise={"y": full_r().numpy()})
    with pytest.raises(
        ValueError,
        match=exact(
            "measurement_noise['y']: expected a floating-point tensor (float32 or float64), got torch.int64"
        ),
    ):
        call(kf, seq, task, measurement_noise={"y": full_r().long()})
    with pytest.raises(
        ValueError,
        match=exact("measurement_noise: expected modalities among the observed ['y'], got 'z'"),
    ):
        call(kf, seq, task, measurement_noise={"z": full_r()})


def test_rule_inputs_the_rule_does_not_read(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact("rule_inputs: KalmanUpdate reads none, got ['noise_scale'] it does not read"),
    ):
        call(kf, seq, task, rule_inputs={"noise_scale": {"y": torch.ones(B, T, dtype=F64)}})


# --------------------------------------------------------------------------------------------
# Masks and actions.
# --------------------------------------------------------------------------------------------


def test_mask_wrong_dtype(kf, seq, task):
    with pytest.raises(
        ValueError, match=exact("masks['y']: expected dtype torch.bool, got torch.float32")
    ):
        call(kf, seq, task, masks={"y": torch.ones(B, T)})


@pytest.mark.parametrize(
    "shape,message",
    [
        ((2, T), "masks['y']: expected size B=3 on axis 0 of [B, T], got shape [2, 5]"),
        ((1, T), "masks['y']: expected size B=3 on axis 0 of [B, T], got shape [1, 5]"),
        ((B, 4), "masks['y']: expected size T=5 on axis 1 of [B, T], got shape [3, 4]"),
        ((B, T, 1), "masks['y']: expected 2 dimensions [B, T], got shape [3, 5, 1]"),
        ((T,), "masks['y']: expected 2 dimensions [B, T], got shape [5]"),
    ],
)
def test_mask_wrong_shape_is_not_broadcast(kf, seq, task, shape, message):
    with pytest.raises(ValueError, match=exact(message)):
        call(kf, seq, task, masks={"y": torch.ones(shape, dtype=torch.bool)})


@pytest.mark.parametrize(
    "slicer,message",
    [
        (lambda a: a[:2], "actions: expected size B=3 on axis 0 of [B, T, 1], got shape [2, 5, 1]"),
        (lambda a: a[:1], "actions: expected size B=3 on axis 0 of [B, T, 1], got shape [1, 5, 1]"),
        (
            lambda a: a[:, :4],
            "actions: expected size T=5 on axis 1 of [B, T, 1], got shape [3, 4, 1]",
        ),
        (lambda a: a[:, :, 0], "actions: expected 3 dimensions [B, T, 1], got shape [3, 5]"),
        (lambda a: torch.cat([a, a], -1), "actions: expected shape [B, T, 1], got [3, 5, 2]"),
        (lambda a: a.float(), "actions: expected dtype torch.float64, got torch.float32"),
    ],
)
def test_actions_wrong_shape_or_dtype(kf, seq, task, slicer, message):
    with pytest.raises(ValueError, match=exact(message)):
        call(kf, seq, task, actions=slicer(seq.actions))


def test_actions_missing(kf, seq, task):
    with pytest.raises(
        ValueError,
        match=exact("actions: the process model takes a 1-d action, expected [B, T, 1], got None"),
    ):
        call(kf, seq, task, actions=None)


def test_actions_non_finite(kf, seq, task):
    actions = seq.actions.clone()
    actions[2, 3, 0] = float("nan")
    with pytest.raises(
        ValueError, match=exact("actions: expected finite values, got nan at index (2, 3, 0)")
    ):
        call(kf, seq, task, actions=actions)


def test_actions_given_to_an_action_less_model():
    cv = get_task("cv")
    data = cv.sample(B, T, seed=0)
    filt = Filter(cv.process_model, cv.sensors, update=KalmanUpdate())
    with pytest.raises(
        ValueError,
        match=exact(
            "actions: the process model takes no action, expected None, got shape [3, 5, 1]"
        ),
    ):
        filt(
            data.observations, initial=cv.initial_belief(B), actions=torch.zeros(B, T, 1, dtype=F64)
        )


# --------------------------------------------------------------------------------------------
# The initial belief.
# --------------------------------------------------------------------------------------------


def test_initial_batch_size_mismatch(kf, seq, task):
    init = initial_of(task, 2)
    with pytest.raises(
        ValueError,
        match=exact("initial.mean: expected size B=3 on axis 0 of [B, D], got shape [2, 3]"),
    ):
        call(kf, seq, task, initial=init)


def test_initial_covariance_batch_size_mismatch(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.covariance: expected size B=3 on axis 0 of [B, D, D], got shape [2, 3, 3]"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, init.covariance[:2]))


def test_initial_batch_one_is_the_documented_broadcast(kf, seq, task):
    init = initial_of(task, 1)
    expanded = call(
        kf, seq, task, initial=Gaussian(init.mean.expand(B, -1), init.covariance.expand(B, -1, -1))
    )
    broadcast = call(kf, seq, task, initial=init)
    assert torch.equal(broadcast.means, expanded.means)


def test_initial_state_dimension(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(ValueError, match=exact("initial: expected state dimension 3, got 2")):
        call(kf, seq, task, initial=Gaussian(init.mean[:, :2], init.covariance[:, :2, :2]))


def test_initial_mean_and_covariance_disagree(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.covariance: expected size D=3 on axis 1 of [B, D, D], got shape [3, 2, 2]"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, init.covariance[:, :2, :2]))


def test_initial_dtype_mismatch(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.covariance: expected dtype torch.float64 (that of the mean) or a more precise one, got torch.float32"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, init.covariance.float()))


def test_initial_integer_mean(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.mean: expected a floating-point tensor (float32 or float64), got torch.int64"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean.long(), init.covariance))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_initial_mean_not_finite(kf, seq, task, value):
    init = initial_of(task)
    mean = init.mean.clone()
    mean[1, 2] = value
    with pytest.raises(
        ValueError,
        match=exact(f"initial.mean: expected finite values, got {value} at index (1, 2)"),
    ):
        call(kf, seq, task, initial=Gaussian(mean, init.covariance))


def test_initial_covariance_not_symmetric(kf, seq, task):
    init = initial_of(task)
    cov = init.covariance.clone()
    cov[:, 0, 1] += 1e-3
    with pytest.raises(
        ValueError,
        match=exact("initial.covariance: expected a symmetric matrix, got relative asymmetry"),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, cov))


@pytest.mark.parametrize("scale", [-1.0, 0.0])
def test_initial_covariance_not_positive_definite(kf, seq, task, scale):
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.covariance: expected a positive-definite matrix, got smallest eigenvalue"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, scale * init.covariance))


def test_one_bad_covariance_among_equal_copies_is_found(kf, seq, task):
    """Equal copies over the batch are checked once; one sequence's own matrix still is."""
    init = initial_of(task)
    cov = init.covariance.expand(seq.batch_size, -1, -1).clone()
    call(kf, seq, task, initial=Gaussian(init.mean, cov))  # equal copies: accepted
    cov[-1] = -cov[-1]
    with pytest.raises(
        ValueError,
        match=exact(
            "initial.covariance: expected a positive-definite matrix, got smallest eigenvalue"
        ),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, cov))


def test_initial_covariance_not_finite(kf, seq, task):
    init = initial_of(task)
    cov = init.covariance.clone()
    cov[0, 1, 1] = float("nan")
    with pytest.raises(
        ValueError,
        match=exact("initial.covariance: expected finite values, got nan at index (0, 1, 1)"),
    ):
        call(kf, seq, task, initial=Gaussian(init.mean, cov))


def test_initial_wrong_type(kf, seq, task):
    with pytest.raises(TypeError, match=exact("initial: expected a Gaussian, got Tensor")):
        call(kf, seq, task, initial=initial_of(task).mean)
    with pytest.raises(TypeError, match=exact("initial: expected a Gaussian, got Ensemble")):
        call(kf, seq, task, initial=Ensemble(torch.zeros(B, 4, 3, dtype=F64)))


def test_initial_mean_not_a_tensor(kf, seq, task):
    init = initial_of(task)
    with pytest.raises(
        TypeError, match=exact("initial.mean: expected a torch.Tensor [D] or [B, D], got list")
    ):
        call(kf, seq, task, initial=Gaussian([0.0, 0.0, 0.0], init.covariance))


def test_initial_ensemble_wrong_batch_size(seq, task):
    enkf = Filter(task.process_model, task.sensors, update=EnsembleKalmanUpdate(ensemble_size=4))
    with pytest.raises(ValueError, match=exact("initial: expected batch size 3, got 2")):
        call(enkf, seq, task, initial=Ensemble(torch.zeros(2, 4, 3, dtype=F64)))


def test_initial_belief_of_the_wrong_kind_for_the_rule(seq, task):
    enkf = Filter(task.process_model, task.sensors, update=EnsembleKalmanUpdate(ensemble_size=4))
    from filterkit import Particles

    particles = Particles.uniform(torch.zeros(B, 4, 3, dtype=F64))
    with pytest.raises(
        TypeError, match=exact("initial: expected a Gaussian or a Ensemble, got Particles")
    ):
        call(enkf, seq, task, initial=particles)


# --------------------------------------------------------------------------------------------
# Models against the data, and the filter's own arguments.
# --------------------------------------------------------------------------------------------


def test_model_dtype_differs_from_the_data(seq, task):
    t32 = get_task("linear", state_dim=3, obs_dim=2, action_dim=1, seed=1, dtype=torch.float32)
    filt = Filter(t32.process_model, t32.sensors, update=KalmanUpdate())
    with pytest.raises(
        ValueError,
        match=exact(
            "process_model: expected dtype torch.float64 (that of initial and observations), got buffer 'A' of dtype torch.float32"
        ),
    ):
        call(filt, seq, task)


def test_sensor_dtype_differs_from_the_data(seq, task):
    sensor = LinearMeasurementModel(
        task.sensors["y"].H.float(), noise_covariance=task.sensors["y"].R.float()
    )
    filt = Filter(
        task.process_model, {"y": sensor}, update=UnscentedUpdate(MerweScaledSigmaPoints(3))
    )
    with pytest.raises(
        ValueError,
        match=exact(
            "sensors['y']: expected dtype torch.float64 (that of initial and observations), got buffer 'H' of dtype torch.float32"
        ),
    ):
        call(filt, seq, task)


@pytest.mark.parametrize(
    "update",
    [
        lambda: UnscentedUpdate(MerweScaledSigmaPoints(3)),
        lambda: EnsembleKalmanUpdate(ensemble_size=5),
        lambda: ParticleUpdate(num_particles=5),
    ],
    ids=["ukf", "enkf", "pf"],
)
def test_every_rule_checks_model_dtype(task, update):
    data32 = get_task(
        "linear", state_dim=3, obs_dim=2, action_dim=1, seed=1, dtype=torch.float32
    ).sample(B, T, seed=0)
    filt = Filter(task.process_model, task.sensors, update=update())
    init = initial_of(task)
    with pytest.raises(
        ValueError,
        match=exact(
            "process_model: expected dtype torch.float32 (that of initial and observations), got buffer 'A' of dtype torch.float64"
        ),
    ):
        filt(
            data32.observations,
            initial=Gaussian(init.mean.float(), init.covariance.float()),
            actions=data32.actions,
        )


def test_filter_constructor_arguments(task):
    with pytest.raises(TypeError, match=exact("process_model: expected a ProcessModel, got dict")):
        Filter({}, task.sensors, update=KalmanUpdate())
    with pytest.raises(TypeError, match=exact("update: expected an UpdateRule, got type")):
        Filter(task.process_model, task.sensors, update=KalmanUpdate)
    with pytest.raises(
        TypeError,
        match=exact(
            "sensors: expected a MeasurementModel or a non-empty mapping of them, got list"
        ),
    ):
        Filter(task.process_model, [task.sensors["y"]], update=KalmanUpdate())
    with pytest.raises(
        TypeError, match=exact("sensors['y']: expected a MeasurementModel, got str")
    ):
        Filter(task.process_model, {"y": "sensor"}, update=KalmanUpdate())
    cv = get_task("cv")
    with pytest.raises(
        ValueError,
        match=exact("sensors['position']: expected state_dim 3 (the process model's), got 4"),
    ):
        Filter(task.process_model, cv.sensors, update=KalmanUpdate())


def test_sigma_points_of_the_wrong_dimension(task):
    with pytest.raises(
        ValueError, match=r"sigma_points: expected points for state dimension 3\b.*got 2$"
    ):
        Filter(task.process_model, task.sensors, update=UnscentedUpdate(MerweScaledSigmaPoints(2)))


@pytest.mark.parametrize(
    "build,error,message",
    [
        (
            lambda: EnsembleKalmanUpdate(ensemble_size=1),
            ValueError,
            "ensemble_size: expected at least 2 members, got 1",
        ),
        (
            lambda: EnsembleKalmanUpdate(ensemble_size=2.5),
            ValueError,
            "ensemble_size: expected a positive integer, got 2.5",
        ),
        (
            lambda: ParticleUpdate(num_particles=0),
            ValueError,
            "num_particles: expected a positive integer, got 0",
        ),
        (
            lambda: ParticleUpdate(ess_threshold=1.5),
            ValueError,
            "ess_threshold: expected a fraction in [0, 1], got 1.5",
        ),
        (
            lambda: ParticleUpdate(resampling="fancy"),
            ValueError,
            "resampling: expected one of 'multinomial', 'systematic'",
        ),
        (
            lambda: MerweScaledSigmaPoints(3, alpha=0.0),
            ValueError,
            "alpha: expected a positive number, got 0.0",
        ),
        (
            lambda: MerweScaledSigmaPoints(3, kappa=-3.0),
            ValueError,
            "kappa: expected dim + kappa > 0, got dim=3, kappa=-3.0",
        ),
        (lambda: MerweScaledSigmaPoints(0), ValueError, "dim: expected a positive integer, got 0"),
    ],
)
def test_rule_arguments(build, error, message):
    with pytest.raises(error, match=exact(message)):
        build()


def test_model_noise_covariances_are_checked():
    eye = torch.eye(2, dtype=F64)
    with pytest.raises(
        ValueError, match=exact("noise_covariance: expected a positive-definite matrix")
    ):
        LinearProcessModel(eye, noise_covariance=-eye)
    with pytest.raises(ValueError, match=exact("noise_covariance: expected a symmetric matrix")):
        LinearMeasurementModel(
            eye, noise_covariance=torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64)
        )
    with pytest.raises(
        ValueError, match=exact("noise_covariance: expected shape [2, 2], got [3, 3]")
    ):
        FunctionProcessModel(lambda x, a: x, state_dim=2, noise_covariance=torch.eye(3, dtype=F64))
    with pytest.raises(
        ValueError, match=exact("noise_covariance: expected a positive-definite matrix")
    ):
        FunctionMeasurementModel(
            lambda x: x, state_dim=2, obs_dim=2, noise_covariance=torch.zeros(2, 2, dtype=F64)
        )


# --------------------------------------------------------------------------------------------
# The filterpy adapters and the registry.
# --------------------------------------------------------------------------------------------

ADAPTERS = {
    "kf": lambda t: FilterpyKalmanFilter(t.process_model, t.sensors),
    "ekf": lambda t: FilterpyExtendedKalmanFilter(t.process_model, t.sensors),
    "ukf": lambda t: FilterpyUnscentedKalmanFilter(t.process_model, t.sensors),
    "enkf": lambda t: FilterpyEnsembleKalmanFilter(t.process_model, t.sensors, ensemble_size=5),
}


@pytest.mark.parametrize("name", list(ADAPTERS))
@pytest.mark.parametrize(
    "changes,error,message",
    [
        (
            lambda s: {"observations": s.observations["y"]},
            TypeError,
            "observations: expected a non-empty mapping",
        ),
        (lambda s: {"observations": {}}, TypeError, "observations: expected a non-empty mapping"),
        (
            lambda s: {"observations": {"z": s.observations["y"]}},
            ValueError,
            "observations: expected modalities among ['y'], got 'z'",
        ),
        (
            lambda s: {"observations": {"y": s.observations["y"][..., :1]}},
            ValueError,
            "observations['y']: expected shape [B, T, 2], got [3, 5, 1]",
        ),
        (
            lambda s: {"observations": {"y": s.observations["y"].float()}},
            ValueError,
            "observations['y']: expected dtype torch.float64, got torch.float32",
        ),
        (lambda s: {"actions": None}, ValueError, "actions: the process model takes a 1-d action"),
        (lambda s: {"actions": s.actions[:2]}, ValueError, "actions: expected size B=3 on axis 0"),
        (
            lambda s: {"masks": {"y": torch.ones(2, T, dtype=torch.bool)}},
            ValueError,
            "masks['y']: expected size B=3 on axis 0",
        ),
    ],
)
def test_adapters_reject_bad_input(task, seq, name, changes, error, message):
    adapter = ADAPTERS[name](task)
    with pytest.raises(error, match=exact(message)):
        call(adapter, seq, task, **changes(seq))


@pytest.mark.parametrize("name", list(ADAPTERS))
def test_adapters_reject_non_finite_observations_and_bad_initials(task, seq, name):
    adapter = ADAPTERS[name](task)
    obs = seq.observations["y"].clone()
    obs[0, 0, 0] = float("nan")
    with pytest.raises(
        ValueError,
        match=exact(
            "observations['y']: expected finite values where the mask is true, got nan at index (0, 0, 0)"
        ),
    ):
        call(adapter, seq, task, observations={"y": obs})
    init = initial_of(task, 2)
    with pytest.raises(
        ValueError,
        match=exact("initial.mean: expected size B=3 on axis 0 of [B, D], got shape [2, 3]"),
    ):
        call(adapter, seq, task, initial=init)
    init = initial_of(task)
    with pytest.raises(
        ValueError, match=exact("initial.covariance: expected a positive-definite matrix")
    ):
        call(adapter, seq, task, initial=Gaussian(init.mean, -init.covariance))


def test_adapter_constructor_arguments(task):
    pendulum = get_task("pendulum")
    with pytest.raises(
        ValueError,
        match=exact("process_model, sensors: filterpy's KalmanFilter needs linear models"),
    ):
        FilterpyKalmanFilter(pendulum.process_model, pendulum.sensors)
    with pytest.raises(
        ValueError, match=exact("ensemble_size: expected at least 2 members, got 1")
    ):
        FilterpyEnsembleKalmanFilter(task.process_model, task.sensors, ensemble_size=1)
    with pytest.raises(
        ValueError, match=exact("ensemble_size: expected a positive integer, got 0")
    ):
        FilterpyEnsembleKalmanFilter(task.process_model, task.sensors, ensemble_size=0)
    with pytest.raises(ValueError, match=exact("seed: expected an integer or None, got 1.5")):
        FilterpyEnsembleKalmanFilter(task.process_model, task.sensors, seed=1.5)
    with pytest.raises(ValueError, match=exact("alpha: expected a positive number, got 0")):
        FilterpyUnscentedKalmanFilter(task.process_model, task.sensors, alpha=0)
    with pytest.raises(
        ValueError, match=exact("kappa: expected dim + kappa > 0, got dim=3, kappa=-5")
    ):
        FilterpyUnscentedKalmanFilter(task.process_model, task.sensors, kappa=-5)
    with pytest.raises(TypeError, match=exact("process_model: expected a ProcessModel, got str")):
        FilterpyExtendedKalmanFilter("f", task.sensors)
    cv = get_task("cv")
    with pytest.raises(
        ValueError,
        match=exact("sensors['position']: expected state_dim 3 (the process model's), got 4"),
    ):
        FilterpyKalmanFilter(task.process_model, cv.sensors)


def test_make_filter_unknown_names(task):
    with pytest.raises(
        ValueError,
        match=exact("filter: expected one of kf, ekf, ukf, enkf, pf, filterpy-kf")
        + ".*"
        + exact("got 'kalman'"),
    ):
        make_filter("kalman", task)
    with pytest.raises(
        ValueError, match=exact("filter 'kf': needs a linear task, got 'pendulum' (use ekf or ukf)")
    ):
        make_filter("kf", get_task("pendulum"))
    with pytest.raises(
        ValueError, match=exact("name: expected one of 'cv', 'linear', 'lorenz', 'pendulum'")
    ):
        get_task("lineer")
    # The known names all build (and a bad option value reaches its own check).
    with pytest.raises(
        ValueError, match=exact("ensemble_size: expected at least 2 members, got 1")
    ):
        make_filter("enkf", task, FilterOptions(ensemble_size=1))
