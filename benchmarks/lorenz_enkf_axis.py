"""Where the EnKF fails on the spherical Lorenz variant: the test sequences that pass near the x3
axis (where the azimuth is undefined), against the EKF and UKF over the same mismatched model.

    python benchmarks/lorenz_enkf_axis.py --level 0 --members 50,200,1000 --seeds 0,1

Prints, per level: the test sequences whose x1-x2 distance from the axis falls below
``--near`` at some step after the start, each filter's MSE on each of them, and each filter's
MSE in dB on the other sequences; then, for every ensemble size and EnKF seed (on the same
data), the sequences whose MSE is more than 10 times the EnKF's median. The data, models and seeds are the benchmark's
(``lorenz_kalmannet.py --observation spherical``).
"""

from __future__ import annotations

import argparse
import math

import torch
from lorenz_variants import SPHERICAL

from filterkit import FilterNumericalError
from filterkit.registry import FilterOptions, make_filter
from filterkit.tasks import lorenz, lorenz_splits


def per_sequence_mse(kind: str, level: float, options: FilterOptions) -> torch.Tensor:
    """MSE [B] of each test sequence of the benchmark's seed-0 split under the mismatched
    model; ``options.seed`` seeds the filter's own draws (members, perturbed observations)."""
    task = lorenz(inverse_r2_db=level, **SPHERICAL.truth)
    test = lorenz_splits(task, seed=0).test
    model = lorenz(inverse_r2_db=level, **SPHERICAL.wrong)
    with torch.no_grad():
        out = make_filter(kind, model, options)(
            test.observations,
            initial=task.initial,
            generator=torch.Generator().manual_seed(options.seed),
        )
    return (out.means - test.states).square().mean(dim=(1, 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--level", type=float, default=0.0, help="1/r^2 in dB")
    parser.add_argument("--near", type=float, default=1.25, help="x1-x2 distance from the axis")
    parser.add_argument("--members", default="200", help="EnKF ensemble sizes, comma-separated")
    parser.add_argument(
        "--seeds",
        default="0",
        help="the EnKF's own seeds (the data stay seed 0's), comma-separated",
    )
    args = parser.parse_args()
    task = lorenz(inverse_r2_db=args.level, **SPHERICAL.truth)
    test = lorenz_splits(task, seed=0).test
    distance = test.states[:, 1:, :2].norm(dim=-1).min(dim=-1).values
    near = distance < args.near
    print(
        f"1/r^2 = {args.level:g} dB, seed 0: {int(near.sum())} test sequences within "
        f"{args.near:g} of the x3 axis: {near.nonzero().flatten().tolist()}"
    )
    print("| filter | MSE on each near sequence | MSE [dB] on the others |")
    print("|---|---|---:|")
    for kind in ("ekf", "ukf", "enkf"):
        mse = per_sequence_mse(kind, args.level, FilterOptions(seed=0))
        far = 10 * math.log10(float(mse[~near].mean()))
        cells = ", ".join(f"{v:.3g}" for v in mse[near].tolist())
        print(f"| {kind} | {cells} | {far:.2f} |")
    for members in (int(v) for v in args.members.split(",")):
        for seed in (int(v) for v in args.seeds.split(",")):
            options = FilterOptions(ensemble_size=members, seed=seed)
            try:
                mse = per_sequence_mse("enkf", args.level, options)
            except FilterNumericalError as error:
                # The Filter refuses a non-finite step: a member set that left the attractor.
                print(f"EnKF, {members} members, seed {seed}: stopped, {error}")
                continue
            off = (~(mse < 10 * mse.median())).nonzero().flatten().tolist()
            print(f"EnKF, {members} members, seed {seed}: more than 10x the median MSE on {off}")


if __name__ == "__main__":
    main()
