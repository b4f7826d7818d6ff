"""The filters of the α-MDF speed benchmark, on the soft robot's interfaces, and their inputs.

α-MDF at ``AlphaMDFConfig.cpu`` with one modality (the IMU) and three (the IMU plus two 256-d
vectors, judged; or 64x64 RGB and depth images through the preset's CNN, context), against the
dEKF, DPF and dEnKF over a learned process model of comparable size; untrained weights, float32.
The paper's times and the targets (its ratios) are here too.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from filterkit.amdf import AlphaMDFConfig, make_latent_filter
from filterkit.beliefs import Gaussian
from filterkit.differentiable import LearnedSetup, build_learned_filter

# The soft robot's interfaces (design.md, docs/softrobot.md).
STATE_DIM, IMU_DIM, ACTION_DIM = 7, 30, 40
FEATURE_DIM = 256  # stand-in RGB / depth feature vectors: the CPU preset's image_features width
IMAGE_SIZE = 64
DEKF_HIDDEN = (96, 96)  # learned residual MLP [x, a] (47) -> 96 -> 96 -> 7: ~14.6k weights
BATCHES = ((1, 16), (32, 8))  # (batch size, steps per call)
STATED_THREADS = 2

PAPER_S = {"dekf": 0.047, "dpf": 0.060, "amdf-imu": 0.063, "amdf-3": 0.091}
TARGETS = {
    "amdf_vs_dekf": {
        "numerator": "amdf-imu",
        "denominator": "dekf",
        "paper_ratio": PAPER_S["amdf-imu"] / PAPER_S["dekf"],
        "label": "α-MDF (IMU) / dEKF (IMU)",
    },
    "three_vs_one": {
        "numerator": "amdf-3vec",
        "denominator": "amdf-imu",
        "paper_ratio": PAPER_S["amdf-3"] / PAPER_S["amdf-imu"],
        "label": "α-MDF 3 modalities (vectors) / 1 modality",
    },
}
CONTEXT_RATIOS = {  # reported beside the targets, not judged
    "dpf_vs_dekf": ("dpf", "dekf", PAPER_S["dpf"] / PAPER_S["dekf"], "DPF / dEKF"),
    "denkf_vs_dekf": ("denkf", "dekf", None, "dEnKF / dEKF"),
    "three_images_vs_one": (
        "amdf-3img",
        "amdf-imu",
        PAPER_S["amdf-3"] / PAPER_S["amdf-imu"],
        "α-MDF 3 modalities (64x64 images) / 1 modality",
    ),
}
PAPER_ROW = {
    "dekf": "dekf",
    "dpf": "dpf",
    "amdf-imu": "amdf-imu",
    "amdf-3vec": "amdf-3",
    "amdf-3img": "amdf-3",
}

MAIN = ("dekf", "dpf", "denkf", "amdf-imu", "amdf-3vec", "amdf-3img")
MODALITY_SETS = {
    "amdf-imu": {"imu": IMU_DIM},
    "amdf-3vec": {"imu": IMU_DIM, "rgb": FEATURE_DIM, "depth": FEATURE_DIM},
    "amdf-3img": {
        "imu": IMU_DIM,
        "rgb": [3, IMAGE_SIZE, IMAGE_SIZE],
        "depth": [1, IMAGE_SIZE, IMAGE_SIZE],
    },
}
LABELS = {
    "dekf": "dEKF (IMU)",
    "dpf": "DPF, 100 particles (IMU)",
    "denkf": "dEnKF, 32 members (IMU)",
    "amdf-imu": "α-MDF, CPU preset (IMU)",
    "amdf-3vec": "α-MDF, CPU preset (IMU + 2x 256-d vectors)",
    "amdf-3img": "α-MDF, CPU preset (IMU + 64x64 RGB + depth, small CNN)",
    "amdf-imu[dropout]": "α-MDF (IMU), `stochastic='dropout'` (config)",
    "amdf-imu[none]": "α-MDF (IMU), `stochastic=None` (config; no sampling: the floor)",
}


def count_parameters(module: torch.nn.Module) -> dict:
    """All parameters, and the mean weights only (Flipout's ``*_rho`` scales left out)."""
    total = sum(p.numel() for p in module.parameters())
    means = sum(p.numel() for n, p in module.named_parameters() if not n.endswith("_rho"))
    return {"total": total, "mean_weights": means}


def build_models(seed: int, variants: bool) -> dict[str, dict]:
    """{name: {"model", "kind", "modalities", "params"}} with untrained weights from ``seed``."""
    torch.manual_seed(seed)
    models: dict[str, dict] = {}
    setup = LearnedSetup(STATE_DIM, {"imu": IMU_DIM}, ACTION_DIM, hidden=DEKF_HIDDEN)
    for name in ("dekf", "dpf", "denkf"):
        flt = build_learned_filter(name, setup).eval()
        models[name] = {"model": flt, "kind": "learned", "modalities": {"imu": IMU_DIM}}
    for name, modalities in MODALITY_SETS.items():
        model = make_latent_filter(
            "amdf", AlphaMDFConfig.cpu(STATE_DIM, modalities, ACTION_DIM)
        ).eval()
        models[name] = {"model": model, "kind": "amdf", "modalities": modalities}
    for entry in models.values():
        entry["params"] = {
            "whole": count_parameters(entry["model"]),
            "process_model": count_parameters(entry["model"].process_model),
        }
    if variants:
        for key, stochastic in (("amdf-imu[dropout]", "dropout"), ("amdf-imu[none]", None)):
            config = AlphaMDFConfig.cpu(
                STATE_DIM, MODALITY_SETS["amdf-imu"], ACTION_DIM, stochastic=stochastic
            )
            models[key] = {
                "model": make_latent_filter("amdf", config).eval(),
                "kind": "amdf",
                "modalities": MODALITY_SETS["amdf-imu"],
            }
    return models


def make_inputs(batch: int, steps: int, seed: int) -> dict:
    """Random inputs of every modality (drawn on the CPU, so every device sees the same ones)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "imu": torch.randn(batch, steps, IMU_DIM, generator=g),
        "rgb_vec": torch.randn(batch, steps, FEATURE_DIM, generator=g),
        "depth_vec": torch.randn(batch, steps, FEATURE_DIM, generator=g),
        "rgb_img": torch.rand(batch, steps, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g),
        "depth_img": torch.rand(batch, steps, 1, IMAGE_SIZE, IMAGE_SIZE, generator=g),
        "actions": torch.randn(batch, steps, ACTION_DIM, generator=g),
        "initial_states": 0.1 * torch.randn(batch, 3, STATE_DIM, generator=g),
    }


def make_call(entry: dict, inputs: dict) -> Callable[[], object]:
    """A no-argument call that filters the whole batch of sequences once (under no_grad)."""
    model, actions = entry["model"], inputs["actions"]
    if entry["kind"] == "learned":
        batch = actions.shape[0]
        eye = torch.eye(STATE_DIM, device=actions.device).expand(batch, STATE_DIM, STATE_DIM)
        initial = Gaussian(inputs["initial_states"][:, -1], 0.01 * eye)
        observations = {"imu": inputs["imu"]}

        def call():
            with torch.no_grad():
                return model(observations, initial=initial, actions=actions)

        return call
    observations = {}
    for name, spec in entry["modalities"].items():
        observations[name] = inputs[
            name if name == "imu" else f"{name}_{'img' if isinstance(spec, list) else 'vec'}"
        ]
    initial_states = inputs["initial_states"]

    def call():
        with torch.no_grad():
            return model(observations, actions=actions, initial_states=initial_states)

    return call


def inputs_on(inputs: dict, device: torch.device) -> dict:
    """``inputs`` moved to ``device``."""
    return {name: value.to(device) for name, value in inputs.items()}
