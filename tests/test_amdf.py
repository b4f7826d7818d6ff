"""α-MDF: the attention gain's convex-combination structure, masking, gradients, the latent-EnKF
swap, the fusion baselines, the transformer process model, and a short training run.

Tiny configurations, seeded, value checks; the whole file runs in well under a minute on two cores.
"""

from __future__ import annotations

import itertools
import json
import math

import pytest
import torch

from filterkit import AttentionGain, AttentionUpdate, Ensemble, Filter, Gaussian, WindowedEnsemble
from filterkit.amdf import (
    LATENT_FILTERS,
    PAPER_ATTENTION,
    AlphaMDF,
    AlphaMDFConfig,
    FusionEnKF,
    LatentEnKFGain,
    TransformerProcessModel,
    build,
    enkf_update,
    make_latent_filter,
)
from filterkit.amdf.diagnostics import plot_attention, plot_decoded
from filterkit.learned import LearnedProcessModel, LearnedSensor, MLPEncoder, deterministic
from filterkit.sequences import Sequences

DIM, MEMBERS, MODS = 5, 6, ("a", "b", "c")


@pytest.fixture(autouse=True)
def _seed_and_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threading only adds overhead on a shared machine
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def tiny_config(**changes) -> AlphaMDFConfig:
    options = dict(
        latent_dim=8,
        ensemble_size=4,
        window=2,
        encoder_hidden=(16,),
        process={
            "embed_hidden": (8,),
            "heads": 2,
            "layers": 1,
            "feedforward": 16,
            "head_hidden": (8,),
        },
        decoder_stem=(8,),
        decoder_hidden=(8,),
        auxiliary_hidden=(8,),
        enkf={"noise_hidden": 8},
    )
    options.update(changes)
    return AlphaMDFConfig.cpu(
        state_dim=2, modalities={"a": 3, "b": 4, "c": 2}, action_dim=1, **options
    )


def tiny_data(batch=3, steps=5, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, steps, 2, generator=g, dtype=dtype)
    obs = {
        "a": torch.randn(batch, steps, 3, generator=g, dtype=dtype),
        "b": torch.randn(batch, steps, 4, generator=g, dtype=dtype),
        "c": torch.randn(batch, steps, 2, generator=g, dtype=dtype),
    }
    actions = torch.randn(batch, steps, 1, generator=g, dtype=dtype)
    return states, obs, actions


def gain_inputs(batch=3, dtype=torch.float64, seed=2):
    g = torch.Generator().manual_seed(seed)
    prior = torch.randn(batch, MEMBERS, DIM, generator=g, dtype=dtype)
    obs = {
        m: torch.randn(batch, MEMBERS, DIM, generator=g, dtype=dtype) * (1 + i) + i
        for i, m in enumerate(MODS)
    }
    return prior, obs


GAIN_OPTIONS = [
    {},
    {"heads": 2, "scale": "per_head", "layer_norm": True},
    {"heads": 3, "project_qk": True, "positional": "learned"},
    {"keys": "members", "positional": "concatenated", "block_embedding": False},
    {"positional": "none", "scale": "per_head", "heads": 2},
]


def make_gain(**options) -> AttentionGain:
    gain = AttentionGain(DIM, MEMBERS, MODS, return_map=True, **options).double()
    with (
        torch.no_grad()
    ):  # non-trivial block embeddings and projections, so the check is not at a symmetric start
        for p in gain.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return gain


# -- (1) convex combination per index ----------------------------------------------------------------


@pytest.mark.parametrize("options", GAIN_OPTIONS)
def test_diagonal_mask_gives_a_per_index_convex_combination(options):
    gain = make_gain(**options)
    prior, obs = gain_inputs()
    masks = {
        "a": torch.tensor([True, True, False]),
        "b": torch.tensor([True, False, False]),
        "c": torch.tensor([True, True, False]),
    }
    out = gain(Ensemble(prior), obs, masks)
    full = out.diagnostics["attention_map"]  # [B, d, (M+1) d]
    assert full.shape == (3, DIM, (len(MODS) + 1) * DIM)
    blocks = full.reshape(3, DIM, len(MODS) + 1, DIM)  # query index i, block k, key index j
    eye = torch.eye(DIM, dtype=torch.bool)
    off = blocks.masked_select(~eye.reshape(1, DIM, 1, DIM).expand_as(blocks))
    assert torch.equal(off, torch.zeros_like(off))  # the mask keeps only each block's diagonal
    weights = torch.diagonal(blocks, dim1=1, dim2=3).transpose(
        1, 2
    )  # [B, d, M+1]: w[b, i, k] = map[b, i, k d + i]
    assert torch.equal(weights, out.diagnostics["attention"])
    assert bool((weights >= 0).all())
    torch.testing.assert_close(
        weights.sum(-1), torch.ones(3, DIM, dtype=torch.float64), rtol=0, atol=1e-12
    )
    alpha = weights[..., 1:]  # [B, d, M]
    assert float(alpha.detach().sum(-1).max()) <= 1.0 + 1e-12
    # Masked modalities get exactly zero weight; with every modality masked the prior passes unchanged.
    assert torch.equal(alpha[1, :, 1], torch.zeros(DIM, dtype=torch.float64))
    assert torch.equal(alpha[2], torch.zeros(DIM, len(MODS), dtype=torch.float64))
    assert torch.equal(out.belief.members[2], prior[2])
    # x_i + sum_m alpha_im (y_m,i - x_i), one alpha per index for every member.
    innovations = torch.stack([obs[m] for m in MODS], dim=-1) - prior.unsqueeze(-1)  # [B, E, d, M]
    expected = prior + (alpha.unsqueeze(1) * innovations).sum(-1)
    torch.testing.assert_close(out.belief.members, expected, rtol=0, atol=1e-12)
    accumulated = out.diagnostics["attention_accumulated"]
    torch.testing.assert_close(accumulated, weights.mean(1))
    torch.testing.assert_close(
        accumulated.sum(-1), torch.ones(3, dtype=torch.float64), rtol=0, atol=1e-12
    )


def test_observation_vectors_broadcast_to_members_and_absent_modalities_are_missing():
    gain = make_gain()
    prior, obs = gain_inputs()
    vectors = {"a": obs["a"][:, 0], "b": obs["b"][:, 0]}  # [B, d]; 'c' absent
    out = gain(Ensemble(prior), vectors, {})
    expanded = gain(
        Ensemble(prior), {k: v.unsqueeze(1).expand(-1, MEMBERS, -1) for k, v in vectors.items()}, {}
    )
    assert torch.equal(out.belief.members, expanded.belief.members)
    assert torch.equal(
        out.diagnostics["attention"][..., 3], torch.zeros(3, DIM, dtype=torch.float64)
    )


def test_sorted_keys_make_the_gain_member_order_equivariant():
    prior, obs = gain_inputs()
    perm = torch.randperm(MEMBERS)
    for keys, equivariant in (("sorted", True), ("members", False)):
        gain = make_gain(keys=keys)
        out = gain(Ensemble(prior), obs, {})
        permuted = gain(Ensemble(prior[:, perm]), {m: v[:, perm] for m, v in obs.items()}, {})
        same = torch.allclose(permuted.belief.members, out.belief.members[:, perm], atol=1e-12)
        assert same == equivariant
        if equivariant:
            torch.testing.assert_close(
                permuted.diagnostics["attention"], out.diagnostics["attention"], rtol=0, atol=1e-12
            )


# -- (2) a masked-out modality has no influence at all ------------------------------------------------


@pytest.mark.parametrize("diagonal_mask", [True, False])
def test_masked_modality_input_changes_nothing_in_the_gain(diagonal_mask):
    gain = make_gain(diagonal_mask=diagonal_mask)
    prior, obs = gain_inputs()
    masks = {
        m: torch.tensor([True, False, True]) if m == "b" else torch.ones(3, dtype=torch.bool)
        for m in MODS
    }

    def run(values):
        gain.zero_grad()
        p = prior.clone().requires_grad_(True)
        inputs = {m: v.clone().requires_grad_(True) for m, v in values.items()}
        out = gain(Ensemble(p), inputs, masks).belief.members
        (out.sin().sum()).backward()
        return (
            out.detach(),
            p.grad,
            {m: v.grad for m, v in inputs.items()},
            [q.grad.clone() for q in gain.parameters()],
        )

    changed = dict(obs)
    changed["b"] = obs["b"].clone()
    changed["b"][1] = float("nan")  # sample 1 of modality b is hidden: even NaN must not leak
    ref, changed_run = run(obs), run(changed)
    assert torch.equal(ref[0], changed_run[0])
    assert torch.equal(ref[1], changed_run[1])
    for m in MODS:
        assert torch.equal(ref[2][m][[0, 2]], changed_run[2][m][[0, 2]])
    assert torch.equal(changed_run[2]["b"][1], torch.zeros(MEMBERS, DIM, dtype=torch.float64))
    for a, b in zip(ref[3], changed_run[3]):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    "name", ["amdf", "amdf-nomask", "latent-enkf", "crossmodal-fusion", "feature-fusion"]
)
def test_masked_modality_input_changes_nothing_in_the_model(name):
    model = make_latent_filter(name, tiny_config())
    states, obs, actions = tiny_data()
    masks = {m: torch.ones(3, 5, dtype=torch.bool) for m in MODS}
    masks["a"][1, 2:] = False
    changed = {k: v.clone() for k, v in obs.items()}
    changed["a"][1, 2:] = torch.randn(3, 3) * 100
    changed["a"][1, 4] = float("nan")

    def run(values):
        model.zero_grad()
        torch.manual_seed(5)  # stochastic layers draw from the global generator
        result = model(
            values,
            actions=actions,
            masks=masks,
            initial_states=states[:, :2],
            generator=torch.Generator().manual_seed(3),
        )
        torch.manual_seed(6)
        loss = model.training_loss(
            Sequences(states, values, actions, dict(masks)),
            generator=torch.Generator().manual_seed(4),
        )
        (result.means.square().sum() + loss).backward()
        return (
            result.members.detach(),
            loss.detach(),
            {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None},
        )

    ref, other = run(obs), run(changed)
    assert torch.equal(ref[0], other[0])
    assert torch.equal(ref[1], other[1])
    assert ref[2].keys() == other[2].keys() and ref[2]
    for key in ref[2]:
        assert torch.equal(ref[2][key], other[2][key]), key


# -- (3) every subset of modalities ----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["amdf", "latent-enkf", "unimodal-fusion"])
def test_every_modality_subset_gives_finite_estimates(name):
    model = make_latent_filter(name, tiny_config())
    states, obs, actions = tiny_data()
    seen = []
    with torch.no_grad():
        for size in range(1, len(MODS) + 1):
            for subset in itertools.combinations(MODS, size):
                masks = {m: torch.full((3, 5), m in subset) for m in MODS}
                result = model(obs, actions=actions, masks=masks, initial_states=states[:, :2])
                assert result.means.shape == (3, 5, 2) and bool(
                    torch.isfinite(result.members).all()
                )
                if "attention" in result.diagnostics:
                    hidden = [i + 1 for i, m in enumerate(MODS) if m not in subset]
                    assert bool((result.diagnostics["attention"][..., hidden] == 0).all())
                # Only the present modalities, passed as a smaller dict, give the same numbers
                # (with the layers at their means: absent encoders draw no samples).
                with deterministic(model):
                    sub = model(
                        {m: obs[m] for m in subset}, actions=actions, initial_states=states[:, :2]
                    )
                    full = model(obs, actions=actions, masks=masks, initial_states=states[:, :2])
                torch.testing.assert_close(sub.means, full.means, rtol=0, atol=1e-6)
                seen.append(subset)
    assert len(seen) == 2 ** len(MODS) - 1


@pytest.mark.parametrize("stochastic", ["flipout", "dropout"])
def test_a_filter_generator_drives_every_stochastic_layer(stochastic):
    model = make_latent_filter("amdf", tiny_config(stochastic=stochastic))
    states, obs, actions = tiny_data()

    def run(seed):
        torch.manual_seed(1000 + seed)  # the global generator must not matter
        with torch.no_grad():
            return model(
                obs,
                actions=actions,
                initial_states=states[:, :2],
                generator=torch.Generator().manual_seed(seed),
            )

    first, again, other = run(5), run(5), run(6)
    torch.testing.assert_close(again.members, first.members, rtol=0, atol=0)
    assert not torch.allclose(other.members, first.members)
    assert all(
        layer.generator is None
        for layer in model.modules()
        if hasattr(layer, "generator") and hasattr(layer, "kind")
    )
    batch = Sequences(states=states, observations=obs, actions=actions)
    losses = [
        model.training_loss(batch, generator=torch.Generator().manual_seed(3)) for _ in range(2)
    ]
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)


# -- (4) gradients -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("options", GAIN_OPTIONS + [{"diagonal_mask": False}])
def test_attention_gain_gradcheck(options):
    gain = make_gain(**options)
    prior, obs = gain_inputs(batch=2)
    masks = {
        "a": torch.tensor([True, False]),
        "b": torch.tensor([True, True]),
        "c": torch.tensor([False, True]),
    }

    def fn(p, a, b, c):
        return gain(Ensemble(p), {"a": a, "b": b, "c": c}, masks).belief.members

    inputs = [prior.requires_grad_(True)] + [obs[m].requires_grad_(True) for m in MODS]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6)


def test_model_gradcheck_with_deterministic_stochastic_layers():
    config = tiny_config(
        latent_dim=4,
        ensemble_size=3,
        process={"embed_hidden": (4,), "heads": 1, "feedforward": 4, "head_hidden": (4,)},
        encoder_hidden=(4,),
        decoder_stem=(4,),
        decoder_hidden=(4,),
        auxiliary_hidden=(4,),
    )
    model = AlphaMDF(config).double()
    states, obs, actions = tiny_data(batch=1, steps=2, dtype=torch.float64)
    masks = {
        "a": torch.tensor([[True, False]]),
        "b": torch.ones(1, 2, dtype=torch.bool),
        "c": torch.tensor([[False, True]]),
    }

    def fn(a, b, initial):
        return model(
            {"a": a, "b": b, "c": obs["c"]}, actions=actions, masks=masks, initial_states=initial
        ).means

    with deterministic(model):
        inputs = (
            obs["a"].requires_grad_(True),
            obs["b"].requires_grad_(True),
            states[:, :2].clone().requires_grad_(True),
        )
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)
        # Deterministic layers: the same call gives the same numbers.
        assert torch.equal(fn(*inputs), fn(*inputs))


def test_no_mask_ablation_runs_and_differs():
    config = tiny_config()
    masked = make_latent_filter("amdf", config)
    unmasked = make_latent_filter("amdf-nomask", config)
    unmasked.load_state_dict(masked.state_dict())  # same parameters; only the mask differs
    assert not unmasked.gain.diagonal_mask and masked.gain.diagonal_mask
    states, obs, actions = tiny_data()
    with torch.no_grad(), deterministic(masked), deterministic(unmasked):
        a = masked(obs, actions=actions, initial_states=states[:, :2])
        b = unmasked(obs, actions=actions, initial_states=states[:, :2])
    assert bool(torch.isfinite(b.means).all())
    assert not torch.allclose(a.means, b.means)
    assert b.diagnostics["attention"].shape == (3, 5, 8, 4)
    torch.testing.assert_close(b.diagnostics["attention"].sum(-1), torch.ones(3, 5, 8))


# -- (5) the latent EnKF swap, shapes, fusion, training -----------------------------------------------


def test_woodbury_enkf_update_matches_the_direct_formula():
    g = torch.Generator().manual_seed(0)
    members = torch.randn(2, 5, 7, generator=g, dtype=torch.float64)
    observed = torch.randn(2, 5, 7, generator=g, dtype=torch.float64)
    variances = torch.rand(2, 7, generator=g, dtype=torch.float64) + 0.1
    updated, gain_diagonal = enkf_update(members, observed, variances)
    a = members - members.mean(1, keepdim=True)
    cov = a.mT @ a / 4
    gain = cov @ torch.linalg.inv(cov + torch.diag_embed(variances))
    torch.testing.assert_close(
        updated, members + (observed - members) @ gain.mT, rtol=1e-10, atol=1e-10
    )
    torch.testing.assert_close(
        gain_diagonal, torch.diagonal(gain, dim1=-2, dim2=-1), rtol=1e-10, atol=1e-10
    )


def test_diagonally_localised_enkf_update_is_one_enkf_per_latent_index():
    # Localisation with the identity: every index is updated by the one-dimensional EnKF of its
    # own members and observations, whatever the other indices hold.
    g = torch.Generator().manual_seed(1)
    members = torch.randn(2, 5, 7, generator=g, dtype=torch.float64)
    observed = torch.randn(2, 5, 7, generator=g, dtype=torch.float64)
    variances = torch.rand(2, 7, generator=g, dtype=torch.float64) + 0.1
    updated, gain_diagonal = enkf_update(members, observed, variances, localization="diagonal")
    for i in range(7):
        alone, gain = enkf_update(
            members[..., i : i + 1], observed[..., i : i + 1], variances[..., i : i + 1]
        )
        torch.testing.assert_close(updated[..., i : i + 1], alone, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gain_diagonal[..., i : i + 1], gain, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="localization"):
        enkf_update(members, observed, variances, localization="banded")
    gain = LatentEnKFGain(7, ("a",), localization="diagonal")
    assert "localization='diagonal'" in gain.describe()["options"]


def test_latent_enkf_swap_shares_the_process_model_and_runs():
    config = tiny_config()
    amdf = AlphaMDF(config)
    enkf = AlphaMDF(
        config.with_options(gain="enkf"),
        process_model=amdf.process_model,
        decoder=amdf.decoder,
        auxiliary=amdf.auxiliary,
    )
    assert enkf.process_model is amdf.process_model and enkf.decoder is amdf.decoder
    assert isinstance(enkf.gain, LatentEnKFGain) and isinstance(amdf.gain, AttentionGain)
    assert enkf.config()["name"] == "latent-enkf" and enkf.cfg.gain == "enkf"
    states, obs, actions = tiny_data()
    for model in (amdf, enkf):
        result = model(obs, actions=actions, initial_states=states[:, :2], keep_latent=True)
        assert result.means.shape == (3, 5, 2)
        assert result.covariances.shape == (3, 5, 2, 2)
        assert result.members.shape == (3, 5, 4, 2)
        assert result.diagnostics["latent"].shape == (3, 5, 4, 8)
        assert result.step_time_s > 0
        torch.testing.assert_close(result.means, result.members.mean(2))
    amdf_result = amdf(obs, actions=actions, initial_states=states[:, :2])
    assert amdf_result.diagnostics["attention"].shape == (3, 5, 8, 4)
    assert amdf_result.diagnostics["attention_accumulated"].shape == (3, 5, 4)
    enkf_result = enkf(obs, actions=actions, initial_states=states[:, :2])
    assert enkf_result.diagnostics["gain_diagonal/a"].shape == (3, 5, 8)
    # Encoder start, a shorter initial window, and the training loss of both.
    assert enkf(obs, actions=actions, init="encoders").means.shape == (3, 5, 2)
    assert amdf(obs, actions=actions, initial_states=states[:, :1]).means.shape == (3, 5, 2)
    for model in (amdf, enkf):
        loss = model.training_loss(
            Sequences(states, obs, actions), generator=torch.Generator().manual_seed(0)
        )
        assert loss.dim() == 0 and bool(torch.isfinite(loss))


@pytest.mark.parametrize("fusion", ["feature", "unimodal", "crossmodal"])
def test_fusion_baselines_run_and_fuse_as_specified(fusion):
    model = FusionEnKF(tiny_config(), fusion)
    assert model.config()["name"] == f"{fusion}-fusion"
    states, obs, actions = tiny_data()
    masks = {m: torch.ones(3, 5, dtype=torch.bool) for m in MODS}
    masks["b"][0] = False
    result = model(obs, actions=actions, masks=masks, initial_states=states[:, :2])
    assert result.members.shape == (3, 5, 4, 2) and bool(torch.isfinite(result.members).all())
    loss = model.training_loss(
        Sequences(states, obs, actions), generator=torch.Generator().manual_seed(0)
    )
    loss.backward()
    assert bool(torch.isfinite(loss))
    if fusion == "unimodal":  # the product of Gaussians, by hand
        features = {m: torch.randn(4, 16) for m in MODS}
        row_masks = {
            "a": torch.tensor([True, True, False, True]),
            "b": torch.tensor([True, False, False, False]),
            "c": torch.tensor([False, True, True, True]),
        }
        mean, var, _ = model.fuse(features, row_masks)
        stats = {m: model.heads[m](features[m]) for m in MODS}
        for r in range(4):
            present = [m for m in MODS if row_masks[m][r]]
            precision = sum(1 / stats[m][1][r] for m in present)
            torch.testing.assert_close(var[r], 1 / precision)
            torch.testing.assert_close(
                mean[r], sum(stats[m][0][r] / stats[m][1][r] for m in present) / precision
            )


def test_short_training_run_decreases_the_loss():
    # A 2-d rotation observed through two noisy linear sensors.
    g = torch.Generator().manual_seed(0)
    batch, steps = 32, 8
    angle = torch.tensor(0.3)
    rot = torch.tensor([[angle.cos(), -angle.sin()], [angle.sin(), angle.cos()]])
    x = [torch.randn(batch, 2, generator=g)]
    for _ in range(steps - 1):
        x.append(x[-1] @ rot.T + 0.05 * torch.randn(batch, 2, generator=g))
    states = torch.stack(x, 1)
    obs = {
        "a": states @ torch.randn(2, 3, generator=g)
        + 0.1 * torch.randn(batch, steps, 3, generator=g),
        "b": states[..., :1].repeat(1, 1, 4) + 0.1 * torch.randn(batch, steps, 4, generator=g),
        "c": states + 0.1 * torch.randn(batch, steps, 2, generator=g),
    }
    actions = torch.zeros(batch, steps, 1)
    data = Sequences(states, obs, actions)
    model = AlphaMDF(tiny_config(latent_dim=8, ensemble_size=4, window=2))
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for step in range(80):
        loss = model.training_loss(data, generator=g)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.6 * first, (first, last)


def test_training_loss_checks_the_window_and_pretrains_encoders():
    model = AlphaMDF(tiny_config())
    states, obs, actions = tiny_data(steps=3)
    with pytest.raises(ValueError, match="N \\+ 2"):
        model.training_loss(Sequences(states, obs, actions))
    states, obs, actions = tiny_data(steps=4)
    encoder_loss = model.training_loss(Sequences(states, obs, actions), encoders_only=True)
    encoder_loss.backward()
    assert (
        model.process_model.head[0].weight.grad is None
    )  # only the encoders and the decoder take part
    assert model.encoders["a"].head[0].weight.grad is not None


def test_modality_dropout_never_hides_every_available_modality():
    model = AlphaMDF(tiny_config())
    masks = {m: torch.ones(500, 2, dtype=torch.bool) for m in MODS}
    masks["c"][:250] = False
    dropped = model.drop_modalities(masks, 0.9, torch.Generator().manual_seed(0))
    stacked = torch.stack(list(dropped.values()), -1)
    assert bool(stacked.any(-1).all())
    assert not bool(dropped["c"][:250].any())  # unavailable stays unavailable
    assert bool(
        torch.equal(dropped["a"][:, 0], dropped["a"][:, 1])
    )  # per sample, for the whole window
    assert 0.1 < stacked.float().mean() < 0.6


# -- the process model, the window, the configuration ---------------------------------------------------


def test_transformer_process_model_samples_per_member():
    model = TransformerProcessModel(
        6, 2, window=3, embed_hidden=(8,), heads=2, head_hidden=(8,), feedforward=8
    )
    window = WindowedEnsemble.repeat(torch.randn(2, 1, 6).expand(2, 5, 6), 3)
    action = torch.randn(2, 2)
    out = model.predict(window, action)
    assert out.shape == (2, 5, 6)
    assert not torch.allclose(out[:, 0], out[:, 1])  # identical members, own samples
    with deterministic(model):
        fixed = model.predict(window, action)
    torch.testing.assert_close(fixed[:, 0], fixed[:, 1])
    rows = model(torch.randn(7, 6), torch.randn(7, 2))  # the ProcessModel row interface
    assert rows.shape == (7, 6) and model.noise_covariance(rows).shape == (1, 6, 6)
    pushed = window.push(out)
    assert pushed.window.shape == (2, 3, 5, 6) and torch.equal(pushed.members, out)
    assert torch.equal(pushed.window[:, 0], window.window[:, 1])
    paper = TransformerProcessModel.preset("paper", 256, 40, window=3)
    assert (
        paper.width == 256 and len(paper.layers) == 3 and paper.layers[0].self_attn.num_heads == 8
    )


@pytest.mark.parametrize("layers", [1, 2])
def test_process_model_last_layer_computes_only_the_last_token_exactly(layers):
    from filterkit.amdf.transformer import last_token_output

    torch.manual_seed(3)
    model = TransformerProcessModel(
        5, 2, window=3, embed_hidden=(8,), heads=2, layers=layers, head_hidden=(8,), feedforward=12
    )
    model = model.double()
    tokens = torch.randn(6, 4, 8, dtype=torch.float64, requires_grad=True)
    full = model.layers[-1](tokens)[:, -1]
    last = last_token_output(model.layers[-1], tokens)
    torch.testing.assert_close(last, full, rtol=1e-12, atol=1e-12)
    # Same gradients too, so training is unchanged.
    (grad_full,) = torch.autograd.grad(full.square().sum(), tokens)
    (grad_last,) = torch.autograd.grad(last.square().sum(), tokens)
    torch.testing.assert_close(grad_last, grad_full, rtol=1e-10, atol=1e-12)
    # The whole model equals running every layer in full (deterministic layers).
    states, action = (
        torch.randn(6, 3, 5, dtype=torch.float64),
        torch.randn(6, 2, dtype=torch.float64),
    )
    with deterministic(model):
        x = model.state_embed(states) + model.time_position[:3] + model.type_embedding[0]
        a = model.action_embed(action) + model.time_position[3] + model.type_embedding[1]
        x = torch.cat([x, a.unsqueeze(1)], dim=1)
        for layer in model.layers:
            x = layer(x)
        expected = states[:, -1] + model.head(model.final_norm(x[:, -1]))
        torch.testing.assert_close(model(states, action), expected, rtol=1e-12, atol=1e-12)


def test_configs_presets_round_trip_and_rebuild():
    paper = AlphaMDFConfig.paper(7, {"imu": 30, "rgb": [3, 224, 224]}, 40)
    assert paper.latent_dim == 256 and paper.ensemble_size == 32 and paper.window == 3
    assert (
        paper.encoder_hidden == (128, 256, 512)
        and paper.process["heads"] == 8
        and paper.process["layers"] == 3
    )
    assert paper.image_modalities == ("rgb",)
    # The paper's attention is its equation: keys in member order, positions over X ⊕ Y, no block
    # embedding, one head at 1/sqrt(E); an attention override merges into it.
    assert paper.attention == PAPER_ATTENTION
    assert paper.unroll == 2 and paper.calibration_weight == 0.0  # the paper's loss
    assert AlphaMDFConfig.paper(7, {"imu": 30}, attention={"heads": 4}).attention == {
        **PAPER_ATTENTION,
        "heads": 4,
    }
    assert AlphaMDFConfig.cpu(7, {"imu": 30}).attention["keys"] == "sorted"
    for name in LATENT_FILTERS:
        model = make_latent_filter(name, tiny_config())
        data = json.loads(json.dumps(model.config()))
        rebuilt = build(data)
        assert type(rebuilt) is type(model) and rebuilt.name == name
        rebuilt.load_state_dict(model.state_dict())
    with pytest.raises(ValueError, match="unknown options"):
        tiny_config(attention={"head": 2})


def test_identity_sensors_keep_no_tensors_and_old_checkpoints_still_load():
    # The latent filters' sensors are the identity on the latent space: they must not put d x d
    # identities into the state_dict, and checkpoints written when they did must still load.
    config = tiny_config()
    for name in LATENT_FILTERS:
        model = make_latent_filter(name, config).double()
        keys = list(model.state_dict())
        assert not [k for k in keys if k.startswith("filter.sensors.")], name
        eye = torch.eye(config.latent_dim, dtype=torch.float64)
        legacy = dict(model.state_dict())
        for key in model.filter.sensors:
            legacy[f"filter.sensors.{key}.H"] = eye
            legacy[f"filter.sensors.{key}.R"] = eye
        rebuilt = make_latent_filter(name, config).double()
        rebuilt.load_state_dict(legacy)  # strict
        for key, value in model.state_dict().items():
            assert torch.equal(rebuilt.state_dict()[key], value), key
        with pytest.raises(RuntimeError, match="Unexpected"):
            rebuilt.load_state_dict({**legacy, "filter.sensors.unknown": eye})
        sensor = next(iter(model.filter.sensors.values()))
        x = torch.randn(3, config.latent_dim, dtype=torch.float64)
        value, jacobian = sensor.linearize(x)
        assert torch.equal(value, x) and torch.equal(jacobian, eye.expand(3, -1, -1))
        assert torch.equal(sensor.noise_covariance(x), eye)


def test_angle_helpers_embed_restore_and_unwrap():
    from filterkit.circular import (
        align_angles,
        embed_angles,
        members_about_circular_mean,
        unwrap_over_time,
        wrap_angle,
    )

    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, 6, 3, generator=g, dtype=torch.float64) * 5
    embedded = embed_angles(x, (0, 2))
    torch.testing.assert_close(embedded[..., [0, 2]], torch.sin(x[..., [0, 2]]))
    torch.testing.assert_close(embedded[..., 3:], torch.cos(x[..., [0, 2]]))
    torch.testing.assert_close(embedded[..., 1], x[..., 1])
    assert embed_angles(x, ()) is x
    # Members straddling the branch cut at pi come back on one branch, near their circular mean.
    angles = torch.tensor([3.1, -3.1, 3.0, -3.05], dtype=torch.float64)
    members = torch.stack([angles, torch.zeros(4, dtype=torch.float64)], -1)  # [E, 2]
    restored, mean = members_about_circular_mean(embed_angles(members, (0,)), (0,), 2)
    assert float((restored[:, 0] - mean).abs().max()) < 0.2 and float(mean.abs()) > 3.0
    torch.testing.assert_close(
        wrap_angle(restored[:, 0] - angles), torch.zeros(4, dtype=torch.float64)
    )
    moved = align_angles(torch.tensor([-3.0 + 8 * math.pi, 1.0], dtype=torch.float64), mean, (0,))
    torch.testing.assert_close(moved, torch.tensor([-3.0 + 2 * math.pi, 1.0], dtype=torch.float64))
    # A trajectory over several turns, seen only through wrapped circular means, unwrapped from
    # the winding of the true angle before the first step.
    theta = torch.linspace(0.0, 25.0, 200, dtype=torch.float64).reshape(1, -1, 1) - 9.0
    shift = unwrap_over_time(wrap_angle(theta), theta[:, 0, :] - 0.1)
    torch.testing.assert_close(wrap_angle(theta) + shift, theta)
    torch.testing.assert_close(
        unwrap_over_time(wrap_angle(theta), None)[:, 0], torch.zeros(1, 1, dtype=torch.float64)
    )


def test_declared_angles_make_the_filter_periodic_in_them():
    # The pendulum that swings over the top: with the angle declared (state column 0 and
    # observation column 1 of 'a'), a whole turn added to every true and observed angle changes
    # the estimates by that turn and nothing else, and the training loss not at all.
    config = tiny_config(state_angles=(0,), observation_angles={"a": (1,)})
    assert config.embedded_state_dim == 3 and config.encoder_input("a") == 4
    states, obs, actions = tiny_data(batch=3, steps=6, dtype=torch.float64)
    turned_states = states.clone()
    turned_states[..., 0] += 2 * math.pi
    turned_obs = {k: v.clone() for k, v in obs.items()}
    turned_obs["a"][..., 1] -= 4 * math.pi  # the sensor's own winding does not matter either
    for name in LATENT_FILTERS:
        model = make_latent_filter(name, config).double()
        assert model.decoder(torch.zeros(1, config.latent_dim, dtype=torch.float64)).shape[-1] == 3
        runs = []
        for x, y in ((states, obs), (turned_states, turned_obs)):
            out = model(
                {k: v[:, 2:] for k, v in y.items()},
                actions=actions[:, 2:],
                initial_states=x[:, :2],
                generator=torch.Generator().manual_seed(0),
            )
            loss = model.training_loss(
                Sequences(x, y, actions), generator=torch.Generator().manual_seed(1)
            )
            runs.append((out, loss))
        (a, loss_a), (b, loss_b) = runs
        torch.testing.assert_close(b.means[..., 0], a.means[..., 0] + 2 * math.pi)
        torch.testing.assert_close(b.means[..., 1], a.means[..., 1])
        torch.testing.assert_close(b.covariances, a.covariances)
        torch.testing.assert_close(loss_b, loss_a)
        assert torch.isfinite(loss_a)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"state_angles": (2,)}, "state_angles"),
        ({"state_angles": (0, 0)}, "state_angles"),
        ({"observation_angles": {"a": (3,)}}, "observation_angles"),
        ({"observation_angles": {"z": (0,)}}, "observation_angles"),
    ],
)
def test_bad_angle_declarations_are_rejected(changes, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(**changes)


def test_image_modality_through_the_small_cnn():
    config = AlphaMDFConfig.cpu(
        2,
        {"cam": [3, 16, 16], "v": 3},
        latent_dim=8,
        ensemble_size=4,
        window=2,
        image_features=16,
        image_head_hidden=(8,),
        process={"embed_hidden": (8,), "feedforward": 8, "head_hidden": (8,)},
    )
    model = AlphaMDF(config)
    images = torch.rand(2, 3, 3, 16, 16)
    result = model({"cam": images, "v": torch.randn(2, 3, 3)}, initial_states=torch.randn(2, 2, 2))
    assert result.members.shape == (2, 3, 4, 2)


# -- the state-space attention gain in a normal Filter --------------------------------------------------


def test_state_space_attention_gain_replaces_the_kalman_gain_in_a_filter():
    process = LearnedProcessModel(3, 1, architecture="residual", hidden=(8,))
    sensors = {
        "pos": LearnedSensor(
            MLPEncoder(2, 2, hidden=(8,)), 3, observation_model="select", indices=[0, 1]
        ),
        "vel": LearnedSensor(MLPEncoder(4, 3, hidden=(8,)), 3, measurement_hidden=(8,)),
    }
    measurement = {k: s.measurement for k, s in sensors.items()}
    flt = Filter(process, measurement, update=AttentionUpdate(ensemble_size=6), encoders=sensors)
    assert flt.process_model is process and isinstance(flt.update, AttentionUpdate)
    # A selecting sensor's lift starts at the pseudo-inverse of its Jacobian, and its block skips index 2.
    torch.testing.assert_close(flt.update.lifts["pos"].weight, torch.eye(3)[:, :2])
    assert flt.update.index_available.tolist()[1] == [True, True, False]
    g = torch.Generator().manual_seed(0)
    obs = {"pos": torch.randn(4, 6, 2, generator=g), "vel": torch.randn(4, 6, 4, generator=g)}
    masks = {"pos": torch.ones(4, 6, dtype=torch.bool), "vel": torch.rand(4, 6, generator=g) > 0.3}
    initial = Gaussian(torch.zeros(4, 3), torch.eye(3).expand(4, 3, 3))
    result = flt(
        obs,
        initial=initial,
        actions=torch.randn(4, 6, 1, generator=g),
        masks=masks,
        generator=g,
        keep_samples=True,
    )
    assert result.members.shape == (4, 6, 6, 3) and bool(torch.isfinite(result.means).all())
    weights = result.diagnostics["attention"]  # [B, T, 3, 3]
    assert bool((weights[:, :, 2, 1] == 0).all())  # 'pos' never informs index 2
    hidden = ~masks["vel"]
    assert bool((weights[..., 2][hidden] == 0).all())
    result.means.sum().backward()
    assert process.net[0].weight.grad is not None
    assert flt.update.attention.query.grad is not None
    # The same gain with the 'pinv' lift (h linearised at the prior mean every step).
    pinv = Filter(
        process,
        {k: s.measurement for k, s in sensors.items()},
        encoders=sensors,
        update=AttentionUpdate(ensemble_size=6, lift="pinv"),
    )
    assert bool(
        torch.isfinite(
            pinv(obs, initial=initial, actions=torch.zeros(4, 6, 1), generator=g).means
        ).all()
    )


def test_diagnostic_plots(tmp_path):
    model = AlphaMDF(tiny_config())
    states, obs, actions = tiny_data()
    masks = {m: torch.ones(3, 5, dtype=torch.bool) for m in MODS}
    masks["b"][0, 1:3] = False
    with torch.no_grad():
        result = model(obs, actions=actions, masks=masks, initial_states=states[:, :2])
    first = plot_attention(result, tmp_path / "attention.png", blocks=model.gain.block_names)
    second = plot_decoded(result, tmp_path / "decoded.png", truth=states)
    assert first.stat().st_size > 1000 and second.stat().st_size > 1000
