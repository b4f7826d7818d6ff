#!/usr/bin/env python
"""Issue 23's "robot-shaped file": one simulated recording shaped like the issue's real one.

    python benchmarks/robot_shaped_file.py --out robot_shaped.h5
    filterkit compare --data robot_shaped.h5 --filters dekf,dpf,dpf-m-lrn,denkf --modalities imu \\
        --folds 3 --seed 0 --train-steps 300 --particles 1000 --trial-window 90

The simulated soft arm (``filterkit generate softrobot --trials 20 --seed 23 --trials-per-chain
20 --no-images``: one chain, so every trial starts where the previous one came to rest) is
concatenated into one 1800-frame recording; the tip position is written in mm; every IMU channel
gets a constant offset (s.d. 0.05), a random-walk bias (steps of s.d. 0.002 per frame) and white
noise (s.d. 0.02) on top of the simulator's own noise, all drawn from ``--noise-seed``. IMU only
(5 IMUs, 30 channels), 40 actions, state = tip position (mm) and orientation quaternion. The
comparison cuts it into 90-frame trials (``--trial-window 90``). The file is the same on every
run with the same options (the generator and the draws are seeded); nothing is kept in the
repository. The write is atomic, and an existing file is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from filterkit.atomic import check_writable  # noqa: E402
from filterkit.data import SequenceRecord, load_dataset, save_dataset  # noqa: E402

TRIALS = 20
"""Trials of the one chain the recording is made of (90 frames each: 1800 frames)."""
GENERATOR_SEED = 23
OFFSET_STD = 0.05
"""Constant per-channel offset of every IMU channel (s.d., the channel's own units)."""
BIAS_STEP_STD = 0.002
"""Random-walk bias: the s.d. of its step per frame."""
WHITE_STD = 0.02
"""White noise added at every frame (s.d.)."""
MM_PER_M = 1000.0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python benchmarks/robot_shaped_file.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, help="the HDF5 file to write")
    parser.add_argument(
        "--noise-seed",
        type=int,
        default=GENERATOR_SEED,
        help="seed of the IMU offsets, bias and noise (23)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    return parser


def corrupt_imu(imu: np.ndarray, *, rng: np.random.Generator) -> np.ndarray:
    """``imu`` [T, C] plus a constant offset, a random-walk bias and white noise per channel
    (same dtype). The bias starts at zero: the offset is its value at the first frame."""
    steps, channels = imu.shape
    offset = rng.normal(0.0, OFFSET_STD, size=channels)
    bias = np.cumsum(rng.normal(0.0, BIAS_STEP_STD, size=(steps, channels)), axis=0)
    bias -= bias[0]
    white = rng.normal(0.0, WHITE_STD, size=(steps, channels))
    return (imu + offset + bias + white).astype(imu.dtype)


def robot_shaped_record(trials: list[SequenceRecord], *, noise_seed: int) -> SequenceRecord:
    """The trials [T_i, ...] of one chain as one recording [sum T_i, ...]: position in mm, the
    IMU corrupted by :func:`corrupt_imu` with the draws of ``noise_seed``."""
    state = np.concatenate([r.state for r in trials]).copy()
    state[:, :3] *= MM_PER_M
    action = np.concatenate([r.action for r in trials])
    imu = np.concatenate([r.obs["imu"] for r in trials])
    rng = np.random.default_rng(noise_seed)
    return SequenceRecord(state=state, action=action, obs={"imu": corrupt_imu(imu, rng=rng)})


def write_robot_shaped_file(out: Path, *, noise_seed: int, overwrite: bool) -> tuple[Path, int]:
    """Generate the chain, build the recording and write it to ``out`` (atomically); returns the
    path and the recording's frames."""
    if out.exists() and not overwrite:
        raise FileExistsError(f"--out: {str(out)!r} exists; pass --overwrite to replace it")
    check_writable("--out", out)  # before the simulation, not after it
    # Imported here: mujoco is an optional extra, and the checks above need none of it.
    from filterkit.apps.softrobot.generation import dataset_metadata, generate

    with tempfile.TemporaryDirectory(prefix="robot-shaped-") as folder:
        chain = generate(
            TRIALS,
            seed=GENERATOR_SEED,
            out=Path(folder) / "chain.h5",
            images=False,
            trials_per_chain=TRIALS,
            progress=False,
        )
        trials = load_dataset(chain).records
    metadata = dataset_metadata(images=False)
    metadata["state_units"] = ("mm", "mm", "mm", *metadata["state_units"][3:])
    record = robot_shaped_record(trials, noise_seed=noise_seed)
    return save_dataset(out, [record], overwrite=overwrite, **metadata), record.steps


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        path, frames = write_robot_shaped_file(
            args.out, noise_seed=args.noise_seed, overwrite=args.overwrite
        )
    except (ValueError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}: 1 recording of {TRIALS} trials ({frames} frames), position in mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
