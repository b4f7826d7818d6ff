"""The two per-step channels beside the observations: ``measurement_noise`` (a full R, nothing
else) and ``rule_inputs`` (what only some rules read, declared in their ``input_specs``).

A rule's own input reaches it step by step and modality by modality; a rule given an input it
does not read, or an R it has no use for, raises instead of ignoring it. The wrong shapes at the
Filter's entry are in tests/test_bad_input.py; BROAD's ``noise_scale`` in tests/test_broad_learned.py.
"""

from __future__ import annotations

import re

import pytest
import torch
from test_manifold import Euclidean

import filterkit as fk
from filterkit.amdf.enkf import LatentEnKFGain
from filterkit.manifold import ErrorStateUpdate, ManifoldGaussian

F64 = torch.float64
B, T = 3, 12


class ScaledKalman(fk.KalmanUpdate):
    """The Kalman rule with a per-step factor on each sensor's R: a rule input of its own."""

    input_specs = {"r_scale": fk.InputSpec(("B",), per_modality=True)}

    def update_one(self, prior, observation, sensor, *, r_scale=None, **options):
        noise = sensor.noise_covariance(prior.mean) * r_scale[:, None, None]
        return super().update_one(prior, observation, sensor, **{**options, "noise": noise})


@pytest.fixture(scope="module")
def pendulum():
    task = fk.get_task("pendulum")
    return task, task.sample(B, T, seed=3)


def run(flt, task, data, **options):
    with torch.no_grad():
        return flt(data.observations, initial=task.initial, actions=data.actions, **options)


def test_a_rule_input_reaches_update_one_step_by_step_as_its_modalitys_slice(pendulum):
    task, data = pendulum
    scale = torch.exp(torch.randn(B, T, dtype=F64, generator=torch.Generator().manual_seed(1)))
    r = task.sensors["angle"].noise_covariance(data.observations["angle"])
    scaled = fk.Filter(task.process_model, task.sensors, update=ScaledKalman())
    plain = fk.Filter(task.process_model, task.sensors, update=fk.KalmanUpdate())
    got = run(scaled, task, data, rule_inputs={"r_scale": {"angle": scale}})
    expected = run(plain, task, data, measurement_noise={"angle": r * scale[..., None, None]})
    for field in ("means", "covariances", "log_likelihood"):
        assert torch.equal(getattr(got, field), getattr(expected, field)), field
    assert not torch.equal(got.means, run(plain, task, data).means)


def test_rule_inputs_are_checked_against_the_rules_input_specs(pendulum):
    task, data = pendulum
    scaled = fk.Filter(task.process_model, task.sensors, update=ScaledKalman())
    ones = torch.ones(B, T, dtype=F64)
    cases = [
        (
            {"r_scale": ones},
            TypeError,
            "rule_inputs['r_scale']: ScaledKalman reads it per modality, expected "
            "{modality: [B, T]}, got Tensor",
        ),
        (
            {"r_scale": {"angle": ones[..., None]}},
            ValueError,
            "rule_inputs['r_scale']['angle']: expected 2 dimensions [B, T], got shape [3, 12, 1]",
        ),
        (
            {"r_scale": {"angle": ones[:, :5]}},
            ValueError,
            "rule_inputs['r_scale']['angle']: expected size T=12 on axis 1 of [B, T], got shape [3, 5]",
        ),
        (
            {"r_scale": {"tip": ones}},
            ValueError,
            "rule_inputs['r_scale']: expected modalities among the observed ['angle'], got 'tip'",
        ),
        (
            {"r_scale": {"angle": ones.long()}},
            ValueError,
            "rule_inputs['r_scale']['angle']: expected a floating-point tensor",
        ),
        (
            {"r_scale": {"angle": ones}, "features": ones},
            ValueError,
            "rule_inputs: ScaledKalman reads ['r_scale'], got ['features'] it does not read",
        ),
    ]
    for inputs, error, message in cases:
        with pytest.raises(error, match=re.escape(message)):
            run(scaled, task, data, rule_inputs=inputs)
        with pytest.raises(error, match=re.escape(message)):  # path() checks what forward does
            scaled.path(
                data.observations, initial=task.initial, actions=data.actions, rule_inputs=inputs
            )
    good = {"r_scale": {"angle": ones}}
    path = scaled.path(
        data.observations, initial=task.initial, actions=data.actions, rule_inputs=good
    )
    assert path == "torch"


@pytest.mark.parametrize("kind", ["kalman", "ensemble", "particle", "error-state"])
def test_a_rule_given_an_input_it_does_not_read_raises(pendulum, kind):
    """At the Filter's entry, and when the rule is called on its own."""
    task, data = pendulum
    process, initial = task.process_model, task.initial
    update = {
        "kalman": fk.KalmanUpdate(),
        "ensemble": fk.EnsembleKalmanUpdate(ensemble_size=8),
        "particle": fk.ParticleUpdate(num_particles=8),
        "error-state": ErrorStateUpdate(fk.KalmanUpdate()),
    }[kind]
    if kind == "error-state":  # the plain filter as an error-state one (x ⊞ δ = x + δ)
        process = Euclidean(process)
        initial = ManifoldGaussian(
            initial.mean.expand(B, 2), initial.covariance.expand(B, 2, 2), process
        )
    flt = fk.Filter(process, task.sensors, update=update)
    reads = "['noise_scale']" if kind == "error-state" else "none"
    message = (
        f"rule_inputs: {type(update).__name__} reads {reads}, got ['features'] it does not read"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        flt(
            data.observations,
            initial=initial,
            actions=data.actions,
            rule_inputs={"features": torch.ones(B, T, 2, dtype=F64)},
        )
    prior = flt.start_belief(initial, batch_size=B)
    observation = {"angle": data.observations["angle"][:, 0]}
    present = {"angle": torch.ones(B, dtype=torch.bool)}
    step = {"features": torch.ones(B, 2, dtype=F64)}
    with pytest.raises(ValueError, match=re.escape(message)):
        update(prior, observation, present, task.sensors, rule_inputs=step)


def test_the_latent_gains_read_only_their_inputs():
    members = fk.Ensemble(torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(0)))
    observations = {"a": torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(1))}
    variances = torch.rand(2, 3, generator=torch.Generator().manual_seed(2)) + 0.1
    attention = fk.AttentionGain(3, 4, ["a"])
    enkf = LatentEnKFGain(3, ["a"], learned_noise=False)
    with pytest.raises(ValueError, match=re.escape("rule_inputs: AttentionGain reads none")):
        attention(members, observations, rule_inputs={"variances": {"a": variances}})
    with pytest.raises(ValueError, match=re.escape("rule_inputs['variances']['a']: this gain")):
        enkf(members, observations)
    # The gain's diagonal R: its rule input, or the diagonal of a full R, not both.
    given = enkf(members, observations, rule_inputs={"variances": {"a": variances}})
    full = enkf(members, observations, measurement_noise={"a": torch.diag_embed(variances)})
    assert torch.equal(given.belief.members, full.belief.members)
    with pytest.raises(ValueError, match="expected one R for the modality, got both"):
        enkf(
            members,
            observations,
            measurement_noise={"a": torch.diag_embed(variances)},
            rule_inputs={"variances": {"a": variances}},
        )
