"""The latent filters' training loss: the unroll over the window, the calibration term, the checks.

References are computed by hand from the filter's own parts (lift, step, decode), on models
without stochastic layers, so that every quantity is deterministic.
"""

from __future__ import annotations

import math

import pytest
import torch

from filterkit.amdf import AlphaMDFConfig, make_latent_filter
from filterkit.amdf.latent_losses import ensemble_nll
from filterkit.draws import draw
from filterkit.sequences import Sequences

WINDOW = 2


def config(**changes) -> AlphaMDFConfig:
    options = dict(
        latent_dim=6,
        ensemble_size=5,
        window=WINDOW,
        stochastic=None,
        encoder_hidden=(8,),
        process={"embed_hidden": (8,), "heads": 2, "feedforward": 8, "head_hidden": (8,)},
        decoder_stem=(8,),
        decoder_hidden=(8,),
        auxiliary_hidden=(8,),
        modality_dropout=0.0,
    )
    options.update(changes)
    return AlphaMDFConfig(state_dim=2, modalities={"y": 3}, action_dim=1, **options)


def data(steps: int, batch: int = 4) -> Sequences:
    g = torch.Generator().manual_seed(11)
    states = torch.randn(batch, steps, 2, generator=g, dtype=torch.float64)
    obs = {"y": torch.randn(batch, steps, 3, generator=g, dtype=torch.float64)}
    actions = torch.randn(batch, steps, 1, generator=g, dtype=torch.float64)
    return Sequences(states, obs, actions)


def by_hand(model, batch: Sequences, start: int, unroll: int, seed: int = 0):
    """Encoder term, filter term (prior and posterior errors summed per step) and the posterior
    members' NLL, from the model's parts, for the unroll of ``unroll`` steps from ``start``.

    The generator replays the loss's draws: the start times, then the lift's noise."""
    generator = torch.Generator().manual_seed(seed)
    draw("uniform", (batch.batch_size,), torch.empty(()), generator)
    rest = batch.window(start, start + unroll)
    truth = rest.states
    encoded = model.encode(rest.observations, rest.masks)
    encoder = model.encoder_loss(encoded, truth)
    belief = model.lift_states(batch.states[:, start - WINDOW : start], generator=generator)
    terms, posteriors = [], []
    for s in range(unroll):
        prior, belief, _ = model.step(belief, rest.actions[:, s], encoded.at(s), generator=None)
        for latent in (prior, belief.members):
            decoded = model.decoder(latent)  # [B, E, D]
            terms.append((decoded.mean(1) - truth[:, s]).square().mean(-1).mean())
        # ensemble_nll is checked against torch's MultivariateNormal below; an untrained
        # filter's ensemble is too narrow for a second, independent factorisation to agree
        # to 1e-10.
        posteriors.append(model.decoder(belief.members))
    decoded = torch.stack(posteriors, dim=1)  # [B, U, E, D]
    # The floor: a thousandth of each component's mean squared error of the posterior mean.
    floor = 1e-3 * (decoded.mean(2) - truth).square().mean(dim=(0, 1))
    nll = [ensemble_nll(decoded[:, s], truth[:, s], jitter=floor) for s in range(unroll)]
    return encoder, torch.stack(terms).sum(), torch.stack(nll).mean()


def test_two_step_unroll_is_the_papers_loss():
    torch.manual_seed(0)
    model = make_latent_filter(
        "amdf", config(unroll=2, calibration_weight=0.0, init_noise_std=0.3)
    ).double()
    batch = data(WINDOW + 2)  # one choice of t: t = N
    loss = model.training_loss(batch, generator=torch.Generator().manual_seed(0))
    encoder, filtered, _ = by_hand(model, batch, WINDOW, 2)
    torch.testing.assert_close(loss, encoder + filtered, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["amdf", "latent-enkf"])
def test_the_default_unroll_covers_the_whole_window_with_the_calibration_term(name):
    torch.manual_seed(1)
    # Noise on the lifted start gives the (otherwise deterministic) ensemble its spread.
    cfg = config(calibration_weight=0.7, init_noise_std=0.3)
    assert cfg.unroll is None
    model = make_latent_filter(name, cfg).double()
    steps = 7
    batch = data(WINDOW + steps)
    loss = model.training_loss(batch, generator=torch.Generator().manual_seed(0))
    encoder, filtered, nll = by_hand(model, batch, WINDOW, steps)
    expected = encoder + filtered * 2.0 / steps + 0.7 * nll
    torch.testing.assert_close(loss, expected, rtol=1e-10, atol=1e-10)


def test_the_unrolled_posterior_error_is_the_filtering_error_of_a_run():
    # On whole sequences the default loss measures what evaluation measures: the filter's error
    # on every step after the N it starts from, so keeping the best validated model keeps the
    # best filter.
    torch.manual_seed(2)
    model = make_latent_filter("amdf", config(calibration_weight=0.0)).double()
    batch = data(WINDOW + 6)
    rest = batch.window(WINDOW, batch.steps)
    result = model(rest.observations, actions=rest.actions, initial_states=batch.states[:, :WINDOW])
    posterior = (result.means - rest.states).square().mean(-1).mean(0)  # [T]
    encoded = model.encode(rest.observations, rest.masks)
    belief = model.lift_states(batch.states[:, :WINDOW], generator=None)
    by_step = []
    for s in range(6):
        _, belief, _ = model.step(belief, rest.actions[:, s], encoded.at(s), generator=None)
        decoded = model.decoder(belief.members).mean(1)
        by_step.append((decoded - rest.states[:, s]).square().mean(-1).mean())
    torch.testing.assert_close(torch.stack(by_step), posterior, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("unroll", [None, 2])
def test_validation_is_the_filtering_error_of_the_whole_window_whatever_the_unroll(unroll):
    # Model selection compares the long-horizon filtering error the filter is used for, also
    # when it trains with the paper's two-step loss.
    torch.manual_seed(2)
    model = make_latent_filter("amdf", config(calibration_weight=0.0, unroll=unroll)).double()
    batch = data(WINDOW + 6)
    rest = batch.window(WINDOW, batch.steps)
    result = model(rest.observations, actions=rest.actions, initial_states=batch.states[:, :WINDOW])
    expected = (result.means - rest.states).square().mean()
    got = model.validation_loss(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_a_random_start_keeps_the_unroll_inside_the_window():
    torch.manual_seed(3)
    model = make_latent_filter("amdf", config(unroll=3, calibration_weight=0.0)).double()
    batch = data(WINDOW + 3, batch=1)
    longer = Sequences(
        torch.cat([batch.states, torch.full((1, 4, 2), float("nan"), dtype=torch.float64)], 1),
        {"y": torch.cat([batch.observations["y"], torch.zeros(1, 4, 3, dtype=torch.float64)], 1)},
        torch.cat([batch.actions, torch.zeros(1, 4, 1, dtype=torch.float64)], 1),
    )
    # With U = 3 and W = N + 7, t ranges over N .. N + 4; only t = N avoids the NaN tail.
    losses = [
        model.training_loss(longer, generator=torch.Generator().manual_seed(seed))
        for seed in range(20)
    ]
    finite = [loss for loss in losses if torch.isfinite(loss)]
    assert 0 < len(finite) < len(losses)
    reference = model.training_loss(batch, generator=torch.Generator().manual_seed(0))
    for loss in finite:
        torch.testing.assert_close(loss, reference, rtol=1e-12, atol=1e-12)


def test_ensemble_nll_matches_the_multivariate_normal():
    g = torch.Generator().manual_seed(4)
    members = torch.randn(3, 7, 16, 4, generator=g, dtype=torch.float64)
    truth = torch.randn(3, 7, 4, generator=g, dtype=torch.float64)
    mean = members.mean(-2)
    cov = torch.stack([torch.cov(members[b, t].T) for b in range(3) for t in range(7)]).reshape(
        3, 7, 4, 4
    )
    dist = torch.distributions.MultivariateNormal(
        mean, cov + 1e-2 * torch.eye(4, dtype=torch.float64)
    )
    torch.testing.assert_close(
        ensemble_nll(members, truth, jitter=1e-2),
        -dist.log_prob(truth).mean(),
        rtol=1e-12,
        atol=1e-12,
    )
    # The term trains the spread: for a fixed error it is smallest at the matching spread.
    centred = members - mean.unsqueeze(-2)
    scaled = [
        ensemble_nll(mean.unsqueeze(-2) + c * centred, mean + 1.0, jitter=1e-2) for c in (0.3, 3.0)
    ]
    assert math.isfinite(float(scaled[0])) and float(scaled[0]) > float(scaled[1])


def test_the_calibration_term_at_its_optimum_gives_a_consistent_nees():
    # 16 Gaussian members in 4-d: the sample covariance's inverse is biased (E[S^-1] = 1.5
    # Sigma^-1), so members drawn from the true posterior give a mean NEES of about 6.4, not 4.
    # Minimised over the members' spread about their mean, the NLL of the sample covariance
    # widens them until the mean NEES is 4 (d/dc of 2 D log c + NEES_1 / c^2 vanishes there); a
    # floor of the order of the posterior's variances hides the small eigenvalues that cause
    # the bias, and the optimum stays overconfident.
    g = torch.Generator().manual_seed(5)
    batch, members, dim = 2000, 16, 4
    scales = torch.tensor([0.05, 0.1, 0.2, 0.4], dtype=torch.float64).sqrt()
    truth = torch.randn(batch, dim, generator=g, dtype=torch.float64) * scales
    draws = torch.randn(batch, members, dim, generator=g, dtype=torch.float64) * scales
    mean = draws.mean(1, keepdim=True)

    def widened(c):
        return mean + c * (draws - mean)

    def nees(c):
        centred = widened(c) - mean
        cov = centred.mT @ centred / (members - 1)
        error = (truth - mean[:, 0]).unsqueeze(-1)
        return float((error.mT @ torch.linalg.solve(cov, error)).mean())

    assert 5.9 < nees(1.0) < 7.0  # members drawn from the posterior itself

    def optimum(jitter, low=0.5, high=2.5):  # golden-section search: the NLL is unimodal in c
        ratio = (math.sqrt(5) - 1) / 2
        for _ in range(40):
            a, b = high - ratio * (high - low), low + ratio * (high - low)
            nll_a = float(ensemble_nll(widened(a), truth, jitter=jitter))
            nll_b = float(ensemble_nll(widened(b), truth, jitter=jitter))
            low, high = (low, b) if nll_a < nll_b else (a, high)
        return (low + high) / 2

    model = make_latent_filter("amdf", config())
    floor = model.calibration_jitter(widened(1.0), truth)  # [D]: 1e-3 of each squared error
    torch.testing.assert_close(floor, 1e-3 * (truth - mean[:, 0]).square().mean(0))
    assert nees(optimum(floor)) == pytest.approx(dim, rel=0.03)
    assert nees(optimum(0.05)) > 5.0  # a floor as large as the smallest posterior variance


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"unroll": 1}, "unroll"),
        ({"unroll": True}, "unroll"),
        ({"unroll": 2.5}, "unroll"),
        ({"calibration_weight": -0.1}, "calibration_weight"),
        ({"calibration_weight": float("nan")}, "calibration_weight"),
        ({"calibration_floor": 0.0}, "calibration_floor"),
        ({"calibration_floor": float("nan")}, "calibration_floor"),
    ],
)
def test_bad_training_options_are_rejected(changes, match):
    with pytest.raises(ValueError, match=match):
        config(**changes)


def test_windows_too_short_for_the_unroll_are_rejected():
    model = make_latent_filter("amdf", config(unroll=4)).double()
    with pytest.raises(ValueError, match="N \\+ unroll = 6 steps, got 5"):
        model.training_loss(data(WINDOW + 3))
    default = make_latent_filter("amdf", config()).double()
    with pytest.raises(ValueError, match="N \\+ 2 = 4 steps, got 3"):
        default.training_loss(data(WINDOW + 1))


def test_the_options_survive_a_round_trip():
    cfg = config(unroll=5, calibration_weight=0.25, calibration_floor=0.01)
    again = AlphaMDFConfig.from_dict(cfg.to_dict())
    assert again == cfg and again.unroll == 5 and again.calibration_weight == 0.25
    assert again.calibration_floor == 0.01
