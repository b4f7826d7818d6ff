"""The two variants of KalmanNet's Lorenz benchmark (``benchmarks/lorenz_kalmannet.py``): each
one's true and mismatched models, its classical rows, its learned rows and where its results go."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"


@dataclass(frozen=True)
class Variant:
    """One observation variant: the data's model and the filters' mismatched model (options of
    :func:`~filterkit.tasks.lorenz`), the classical rows {row: (filter, its model's options,
    label)}, the learned rows and their labels, where the results and the docs section go."""

    name: str
    truth: dict
    wrong: dict
    classical: dict
    learned: dict
    results: Path
    section: str
    title: str
    data: str


LINEAR = Variant(
    name="linear",
    truth={"rotation_deg": 1.0},
    wrong={"rotation_deg": 0.0},
    classical={
        "oracle-ekf": ("ekf", {"rotation_deg": 1.0}, "true H, exact Jacobian"),
        "oracle-ekf-F": (
            "ekf",
            {"rotation_deg": 1.0, "linearization": "transition"},
            "true H, F(x) as Jacobian",
        ),
        "ekf": ("ekf", {"rotation_deg": 0.0}, "H = I, exact Jacobian"),
        "ekf-F": (
            "ekf",
            {"rotation_deg": 0.0, "linearization": "transition"},
            "H = I, F(x) as Jacobian",
        ),
        "ukf": ("ukf", {"rotation_deg": 0.0}, "H = I"),
        "enkf": ("enkf", {"rotation_deg": 0.0}, "H = I, 200 members"),
        "pf": ("pf", {"rotation_deg": 0.0}, "H = I"),
    },
    learned={
        "kalmannet": "H = I, known F (its exact Jacobian only in the covariance)",
        "dattn": "H = I, known F (members sampled)",
        "dekf": "H = I, known F, exact Jacobian, learned Q and R",
        "amdf": "none: learned latent model, encoder and decoder; started from the first 3 true "
        "states",
    },
    results=RESULTS_DIR / "lorenz_kalmannet.json",
    section="lorenz-kalmannet",
    title="Lorenz attractor, rotated observations (KalmanNet's benchmark)",
    data="observed through a rotation by 1 degree about each axis; q^2 = r^2 / 100. Every row "
    "but the oracles assumes H = I",
)
_SPHERICAL_TRUTH = {"observation": "spherical", "rotation_deg": 0.0}
_SPHERICAL_J2 = {**_SPHERICAL_TRUTH, "taylor_order": 2}
"""The spherical variant's mismatched model: the filters' F the 2nd-order Taylor series."""
SPHERICAL = Variant(
    name="spherical",
    truth=_SPHERICAL_TRUTH,
    wrong=_SPHERICAL_J2,
    classical={
        "oracle-ekf": ("ekf", _SPHERICAL_TRUTH, "true F (J = 5), exact Jacobian"),
        "ekf": ("ekf", _SPHERICAL_J2, "F with J = 2, exact Jacobian"),
        "ukf": (
            "ukf",
            _SPHERICAL_J2,
            "F with J = 2 (sigma-point azimuths taken within pi of the centre's)",
        ),
        "enkf": (
            "enkf",
            _SPHERICAL_J2,
            "F with J = 2, 200 members (their azimuths taken within pi of their circular mean)",
        ),
        "pf": ("pf", _SPHERICAL_J2, "F with J = 2 (wrapped azimuth residuals)"),
    },
    learned={
        "kalmannet": "F with J = 2 (its exact Jacobian only in the covariance)",
        "dekf": "F with J = 2, exact Jacobian, learned Q and R",
        "amdf": "none: learned latent model, encoder (azimuth read as sin, cos) and decoder; "
        "started from the first 3 true states",
    },
    results=RESULTS_DIR / "lorenz_kalmannet_spherical.json",
    section="lorenz-kalmannet-spherical",
    title="Lorenz attractor, spherical observations (KalmanNet's nonlinear-observation variant)",
    data="observed as spherical coordinates (radius, polar angle from the x3 axis, azimuth; the "
    "filters' innovations wrap the azimuth to [-pi, pi)) with noise r^2 on each; q^2 = r^2 / "
    "100. The data's F is the Taylor series of order J = 5; every row but the oracle assumes "
    "J = 2 (the paper's partial-information process mismatch), h known",
)
VARIANTS = {v.name: v for v in (LINEAR, SPHERICAL)}
