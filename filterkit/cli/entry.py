"""The command line's entry point: dispatch to a command, one line per expected failure."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .broad_command import is_broad, run_broad
from .compare_command import run_compare
from .options import build_parser
from .train_command import run_train


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status (2 on bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _dispatch(argv)
    except (ValueError, OSError) as error:
        # Expected failures (bad input, unreadable data, unwritable output, a full disk) end in
        # one line naming the path and the cause; an OSError's str() carries both.
        print(f"error: {_one_line(error)}", file=sys.stderr)
        return 2
    except ImportError as error:
        return _missing_extra(error)


def _dispatch(argv: list[str]) -> int:
    """Run the command ``argv`` names (argparse exits on malformed arguments)."""
    if is_broad(argv):  # its own parser: the BROAD options exist only with --task broad
        return run_broad(argv)
    args = build_parser().parse_args(argv)
    if args.command == "generate":
        from ..apps.softrobot import main_generate  # lazy: mujoco only when asked for

        return main_generate(args.rest)
    if args.command == "train":
        return run_train(args)
    return run_compare(args)


def _missing_extra(error: ImportError) -> int:
    """Exit status 2 with one line for a missing optional dependency; re-raise any other
    ImportError (a broken installation or a bug, where the traceback is what helps)."""
    # filterkit._optional's message names the extra that installs the package.
    if not (isinstance(error, ModuleNotFoundError) and "pip install 'filterkit[" in str(error)):
        raise error
    print(f"error: {_one_line(error)}", file=sys.stderr)
    return 2


def _one_line(error: Exception) -> str:
    """The error's message on one line (an HDF5 or OS message may span several)."""
    return " ".join(str(error).split())
