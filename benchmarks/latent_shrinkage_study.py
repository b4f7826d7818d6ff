"""Would shrinking α-MDF's ensemble covariance remove the collapsed steps its fitted scale
leaves? (issue 23, item 2)

α-MDF reports the sample covariance ``S`` of its E decoded members (E = 16 by default) times a
scale fitted on held-out windows. With E members in D dimensions the smallest eigenvalues of
``S`` fall well below the true ones (for D / (E - 1) = 7 / 15 a random-matrix estimate puts
the smallest near a tenth), so NEES along them is inflated. Shrinkage towards a target is the
classical remedy (Ledoit and Wolf 2004): ``(1 - rho) S + rho T`` with ``T`` the scaled
identity ``tr(S) / D I`` or the diagonal of ``S``.

Runs ``compare_dataset`` (α-MDF alone; IMU; 3 folds; the default 'windows' calibration) and
re-runs every trained α-MDF, in normalised units, on its fold's validation windows and test
trials (steps N.., as the comparison scores it). For each target and ``rho`` in
:data:`RHOS` the scale is fitted as the library fits it (mean NEES / D on the validation
windows), and ``rho`` itself is also chosen by the Gaussian likelihood of the validation
errors; the test trials' mean NEES and collapsed steps (NEES beyond the chi-square quantile
1 - 1e-6) are reported for each. The means (the errors) do not change.

    python benchmarks/latent_shrinkage_study.py --data arm.h5 --seed 0 --out arm_s0.json
    python benchmarks/latent_shrinkage_study.py --data robot.h5 --trial-window 90 --seed 0 ...
"""

from __future__ import annotations

import json
import time

import numpy as np
import torch
from calibration_floor_study import run_record, study_arguments, trained_folds
from scipy.stats import chi2

from filterkit.atomic import write_json_atomic
from filterkit.protocol import run_latent_filter

RHOS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)
TARGETS = ("identity", "diagonal")


def shrunk(covariance: torch.Tensor, rho: float, target: str) -> torch.Tensor:
    """``(1 - rho) S + rho T`` [..., D, D]: ``T`` is ``tr(S) / D I`` ('identity') or the
    diagonal of ``S`` ('diagonal')."""
    if target == "identity":
        dim = covariance.shape[-1]
        trace = covariance.diagonal(dim1=-2, dim2=-1).sum(-1)
        aim = trace[..., None, None] / dim * torch.eye(dim, dtype=covariance.dtype)
    elif target == "diagonal":
        aim = torch.diag_embed(covariance.diagonal(dim1=-2, dim2=-1))
    else:
        raise ValueError(f"target: expected one of {TARGETS}, got {target!r}")
    return (1.0 - rho) * covariance + rho * aim


def _steps(model, data, valid: torch.Tensor | None, seed: int) -> tuple[torch.Tensor, ...]:
    """Errors [N, D] and unscaled sample covariances [N, D, D] of the scored steps (N..) of
    ``data`` (normalised units), ``valid`` [B, T - N] marking them (None: all)."""
    scale = float(model.covariance_scale)
    model.covariance_scale.fill_(1.0)
    try:
        with torch.no_grad():
            result, rest = run_latent_filter(
                model, data, generator=torch.Generator().manual_seed(seed)
            )
    finally:
        model.covariance_scale.fill_(scale)
    if model.cfg.state_angles:
        raise RuntimeError("angle columns: this study reads plain differences, expected none")
    error = (rest.states - result.means).double()
    covariance = result.covariances.double()
    if valid is None:
        return error.flatten(0, 1), covariance.flatten(0, 1)
    return error[valid], covariance[valid]


def _nees(error: torch.Tensor, covariance: torch.Tensor) -> torch.Tensor:
    """e^T P^-1 e [N], ``inf`` where P is not positive definite."""
    factor, info = torch.linalg.cholesky_ex(covariance)
    eye = torch.eye(error.shape[-1], dtype=error.dtype)
    factor = torch.where((info != 0)[:, None, None], eye, factor)
    whitened = torch.linalg.solve_triangular(factor, error.unsqueeze(-1), upper=False)
    return whitened.square().sum((-1, -2)).masked_fill(info != 0, float("inf"))


def _log_likelihood(error, covariance) -> float:
    """Mean Gaussian log-density of ``error`` under ``covariance`` (constants dropped)."""
    logdet = torch.linalg.slogdet(covariance).logabsdet
    return float(-0.5 * (logdet + _nees(error, covariance)).mean())


def evaluate(val: tuple, test: tuple) -> dict:
    """Every target and rho: the scale fitted on ``val`` (mean NEES / D), the validation
    log-likelihood and the test trials' mean NEES and collapsed steps."""
    dim = val[0].shape[-1]
    threshold = chi2.isf(1e-6, dim)
    out = {}
    for target in TARGETS:
        for rho in RHOS:
            if rho == 0.0 and target != TARGETS[0]:
                continue  # the sample covariance itself: one row
            val_cov = shrunk(val[1], rho, target)
            scale = float(_nees(val[0], val_cov).mean()) / dim
            test_nees = _nees(test[0], scale * shrunk(test[1], rho, target)).numpy()
            out[f"{target} {rho:g}" if rho else "sample covariance"] = {
                "target": target,
                "rho": rho,
                "scale": scale,
                "validation_log_likelihood": _log_likelihood(val[0], scale * val_cov),
                "test_mean_nees": float(np.mean(test_nees)),
                "test_collapsed": int((test_nees > threshold).sum()),
                "test_steps": int(test_nees.size),
            }
    best = max(out, key=lambda k: out[k]["validation_log_likelihood"])
    return {"variants": out, "chosen_by_validation_likelihood": best}


def main() -> None:
    args = study_arguments(__doc__.splitlines()[0], particles=False)
    start = time.perf_counter()
    comparison, captured = trained_folds(args, ["amdf"], kind="latent")
    records = []
    for fold, models in captured:
        normalized = fold.stats.normalize_sequences
        for name, model in models.items():
            model.eval()
            window = model.cfg.window
            # The validation windows as the calibration reads them; the test trials as scored.
            val = _steps(model, normalized(fold.val.data), None, fold.protocol.seed + 2000)
            test = _steps(
                model,
                normalized(fold.test.data),
                fold.test.valid[:, window:],
                args.seed + fold.index,
            )
            records.append({"fold": fold.index, "filter": name, **evaluate(val, test)})
            chosen = records[-1]["chosen_by_validation_likelihood"]
            variants = records[-1]["variants"]
            print(
                f"{name} fold {fold.index}: sample covariance "
                f"{variants['sample covariance']['test_mean_nees']:.1f} / "
                f"{variants['sample covariance']['test_collapsed']}; chosen {chosen}: "
                f"{variants[chosen]['test_mean_nees']:.1f} / {variants[chosen]['test_collapsed']}",
                flush=True,
            )
    write_json_atomic(
        args.out,
        run_record("latent_shrinkage_study.py", args, ["amdf"], comparison, start, records),
    )
    print(json.dumps({"wall_seconds": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
