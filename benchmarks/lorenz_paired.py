#!/usr/bin/env python
"""Two rows of saved Lorenz results compared paired over the same test sequences.

Each row is ``FILE:ROW`` (a results JSON of ``lorenz_kalmannet.py`` and a row's filter name);
both must come from the same level and seed, so that they were scored on the same test
sequences. Prints each row's MSE in dB over the sequences both kept, and the first minus the
second with the standard error of that difference (``lorenz_tables.paired_se_db``).
``--leave-out`` sets test sequences aside (by index) for a check of what the mean hides; it is
not a score.

    python benchmarks/lorenz_paired.py \\
        benchmarks/results/lorenz_kalmannet_budget_m10db.json:kalmannet \\
        benchmarks/results/lorenz_kalmannet_budget_m10db.json:ekf --level -10 --seed 0
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from lorenz_tables import load, paired_se_db


def _row(spec: str, level: str, seed: str) -> dict:
    path, _, name = spec.rpartition(":")
    if not path or not name:
        raise SystemExit(f"row: expected FILE:ROW, got {spec!r}")
    if not Path(path).is_file():
        raise SystemExit(f"row: file {path!r} does not exist")
    runs = load(Path(path))["levels"].get(level, {}).get("seeds", {})
    if seed not in runs:
        raise SystemExit(f"row: {path} has no run at level {level} dB, seed {seed}")
    rows = {r["filter"]: r for r in runs[seed]["rows"]}
    if name not in rows:
        raise SystemExit(f"row: expected one of {sorted(rows)} in {path}, got {name!r}")
    if "sequence_mse" not in rows[name]:
        raise SystemExit(
            f"row: {spec} has no per-sequence errors (a run saved before they were kept)"
        )
    return rows[name]


def compare(first: dict, second: dict, leave_out: set[int]) -> dict:
    """MSE in dB of each row over the sequences both kept (less ``leave_out``), their difference
    and its paired standard error."""
    a, b = first["sequence_mse"], second["sequence_mse"]
    kept = [
        i
        for i, (x, y) in enumerate(zip(a, b))
        if x is not None and y is not None and i not in leave_out
    ]
    rows = [{"sequence_mse": [r["sequence_mse"][i] for i in kept]} for r in (first, second)]
    dbs = [10.0 * math.log10(sum(r["sequence_mse"]) / len(kept)) for r in rows]
    return {
        "sequences": len(kept),
        "first_db": dbs[0],
        "second_db": dbs[1],
        "difference_db": dbs[0] - dbs[1],
        "se_db": paired_se_db(*rows),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("first", help="FILE:ROW")
    parser.add_argument("second", help="FILE:ROW")
    parser.add_argument("--level", required=True, help="1/r^2 in dB, as saved (e.g. -10)")
    parser.add_argument("--seed", required=True)
    parser.add_argument("--leave-out", default="", help="test sequence indices, comma-separated")
    parser.add_argument(
        "--digits",
        type=int,
        choices=range(1, 7),
        default=2,
        metavar="N",
        help="decimals of the printed dB values (default 2; 3 resolves a 2000-sequence test split)",
    )
    args = parser.parse_args(argv)
    level = f"{float(args.level):g}"
    leave_out = {int(i) for i in args.leave_out.split(",") if i}
    result = compare(
        _row(args.first, level, args.seed), _row(args.second, level, args.seed), leave_out
    )
    n = args.digits
    print(
        f"{args.first}: {result['first_db']:.{n}f} dB; {args.second}: {result['second_db']:.{n}f} dB; "
        f"difference {result['difference_db']:+.{n}f} ± {result['se_db']:.{n}f} dB (paired over "
        f"{result['sequences']} sequences{'; left out ' + args.leave_out if leave_out else ''})"
    )


if __name__ == "__main__":
    main()
