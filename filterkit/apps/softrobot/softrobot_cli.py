"""The command line ``filterkit generate softrobot``: its parser and :func:`main_generate`."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from .generation import PRESETS, generate
from .rendering import gl_backend_info


def build_parser(prog: str = "filterkit generate softrobot") -> argparse.ArgumentParser:
    """The argument parser of ``filterkit generate softrobot``."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Simulate the five-segment soft arm (40 pressures, 5 IMUs, front camera) and write a filterkit dataset.",
    )
    parser.add_argument(
        "--trials", type=int, required=True, help="number of trials (one sequence each)"
    )
    parser.add_argument(
        "--size",
        type=int,
        default=None,
        help="image side in pixels (default: the preset's, 64 or 224)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="output HDF5 path")
    parser.add_argument(
        "--steps", type=int, default=None, help="frames per trial at 30 Hz (default 90)"
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument(
        "--background-blend",
        type=float,
        default=0.0,
        help="0..1: mix of the alternative background",
    )
    parser.add_argument(
        "--background-seed", type=int, default=1, help="seed of the alternative background picture"
    )
    parser.add_argument("--no-images", action="store_true", help="leave out obs/rgb and obs/depth")
    parser.add_argument(
        "--workers", type=int, default=1, help="processes simulating chains in parallel"
    )
    parser.add_argument("--trials-per-chain", type=int, default=10)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main_generate(argv: Sequence[str] | None = None) -> int:
    """``filterkit generate softrobot --trials N --size 64 --seed S --out PATH``; exit status."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    try:
        path = generate(
            args.trials,
            args.size,
            args.seed,
            args.out,
            steps_per_trial=args.steps,
            preset=args.preset,
            background_blend=args.background_blend,
            background_seed=args.background_seed,
            images=not args.no_images,
            trials_per_chain=args.trials_per_chain,
            workers=args.workers,
            progress=not args.quiet,
            overwrite=args.overwrite,
        )
    except (ValueError, FileExistsError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    steps = args.steps or PRESETS[args.preset].steps_per_trial
    frames = args.trials * steps
    backend = gl_backend_info().describe() if not args.no_images else "no images"
    print(
        f"wrote {path}: {args.trials} trials x {steps} frames in {elapsed:.1f} s ({frames / elapsed:.0f} frames/s); {backend}"
    )
    return 0
