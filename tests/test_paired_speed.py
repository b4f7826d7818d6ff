"""benchmarks/paired_speed.py without dynamax: its statistics, and the interleaved pairs against
a stand-in server that speaks the worker's protocol."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"

# A server that answers every request with a fixed time and fault count, as
# `dynamax_worker.py --serve` does, and logs the requests it got.
FAKE_SERVER = """
import sys
log = open(sys.argv[3] + ".log", "w")  # beside the data file
print("ready", flush=True)
for line in sys.stdin:
    log.write(line)
    log.flush()
    print(repr(0.5), 7, flush=True)
"""


@pytest.fixture(scope="module")
def paired(request):
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(BENCHMARKS))
        patch.setenv("TORCHINDUCTOR_CACHE_DIR", str(ROOT / "build" / "unused-inductor-cache"))
        yield importlib.import_module("paired_speed")


@pytest.fixture(scope="module")
def report(paired):
    """The statistics and table (speed/paired_report.py), imported as the script does."""
    return importlib.import_module("speed.paired_report")


def _coverage(n: int, j: int) -> float:
    """P(j <= Binomial(n, 1/2) <= n - j): the coverage of the order statistics (j, n + 1 - j)."""
    return sum(math.comb(n, k) for k in range(j, n - j + 1)) / 2.0**n


@pytest.mark.parametrize("n", [10, 11, 50, 200])
def test_median_interval_is_the_tightest_order_statistics_with_95_percent(report, n) -> None:
    values = [float(v) for v in range(n, 0, -1)]  # unsorted on purpose: ranks are the values
    low, high = report.median_interval(values)
    j = int(low)
    assert high == n + 1 - j
    assert _coverage(n, j) >= 0.95 > _coverage(n, j + 1)


def test_median_interval_of_few_values_is_their_range(report) -> None:
    assert report.median_interval([3.0, 1.0, 2.0]) == (1.0, 3.0)  # no j reaches 95%


def test_verdict_reads_the_interval_against_one(report) -> None:
    assert report.verdict((0.8, 0.99)) == "met"
    assert report.verdict((0.8, 1.0)) == "met"  # "at least as fast"
    assert report.verdict((0.9, 1.1)) == "undecided"
    assert report.verdict((1.01, 1.2)) == "not met"


def test_summarise_takes_ratios_pair_by_pair(report) -> None:
    # filterkit twice as slow in every pair, while the machine's speed drifts by 10x.
    dynamax = [0.001 * (1 + 9 * (i % 2)) for i in range(20)]
    filterkit = [2 * t for t in dynamax]
    s = report.summarise(filterkit, dynamax)
    assert s["median_ratio"] == pytest.approx(2.0)
    assert s["median_ratio_95"] == pytest.approx([2.0, 2.0])
    assert s["filterkit_faster_share"] == 0.0 and s["verdict"] == "not met"
    assert s["filterkit_best_ms"] == pytest.approx(2.0) and s["dynamax_best_ms"] == pytest.approx(
        1.0
    )


def test_run_case_alternates_the_order_and_gives_each_cold_call_new_parameters(
    paired, tmp_path: Path, monkeypatch
) -> None:
    worker = tmp_path / "fake_server.py"
    worker.write_text(FAKE_SERVER)
    system = paired.LinearSystem(paired.linear_task(), 4, 12, seed=0)
    server = paired.DynamaxServer(
        Path(sys.executable), {}, {"z": system.z}, tmp_path, worker=worker
    )
    order: list[str] = []
    ours = paired.run_filterkit

    def recorded(*args, **kwargs):
        order.append("filterkit")
        return ours(*args, **kwargs)

    served = server.call

    def recorded_call(job, index):
        order.append("dynamax")
        return served(job, index)

    monkeypatch.setattr(paired, "run_filterkit", recorded)
    monkeypatch.setattr(server, "call", recorded_call)
    args = argparse.Namespace(batch=4, warmup=2, pairs=10)
    try:
        out = paired.run_case("kf", system, server, args, lambda message: None)
    finally:
        server.close()
    requests = (tmp_path / f"{id(server)}.npz.log").read_text().splitlines()
    # Warm pairs, then cold pairs whose dynamax calls get parameters 1, 2, ..., as filterkit's filters.
    assert requests == ["lgssm warm"] * 12 + [f"lgssm cold {k + 1}" for k in range(12)]
    # filterkit first in even pairs, dynamax first in odd ones.
    expected = [
        ["filterkit", "dynamax"] if k % 2 == 0 else ["dynamax", "filterkit"] for k in range(12)
    ]
    assert order == [who for pair in expected * 2 for who in pair]
    for mode in ("warm", "cold"):
        result = out[mode]
        assert result["pairs"] == 10 and result["warmup_pairs"] == 2
        assert result["dynamax_s"] == [0.5] * 12 and result["dynamax_faults"] == [7] * 12
        assert len(result["filterkit_s"]) == 12 and all(t > 0 for t in result["filterkit_s"])
        ratios = sorted(t / 0.5 for t in result["filterkit_s"][2:])
        assert result["median_ratio"] == pytest.approx((ratios[4] + ratios[5]) / 2)
        assert result["verdict"] == "met"  # a tiny filter against half a second


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--label", "x", "--cases", "kf,nope"], "--cases: unknown"),
        (["--label", "x", "--pairs", "3"], "--pairs: at least 10"),
        (["--label", "x", "--out", "/proc/nope/x.json"], "--out: cannot create"),
        (["--label", "x", "--cpus", "zero"], "--cpus: expected CPUs"),
        (["--label", "x", "--cpus", "0,999"], "--cpus: expected some of"),
        (["--cases", "kf"], "--label: required"),
        (["--table", "--out", "missing.json"], "--table: no results"),
    ],
)
def test_bad_arguments_are_refused_before_anything_is_timed(
    paired, monkeypatch, capsys, tmp_path: Path, arguments, message
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["paired_speed.py", *arguments])
    monkeypatch.setattr(paired, "run_case", lambda *a, **k: pytest.fail("timed a case"))
    with pytest.raises(SystemExit):
        paired.main()
    assert message in capsys.readouterr().err


def test_the_saved_runs_make_one_table(paired, monkeypatch, capsys) -> None:
    monkeypatch.setattr(sys, "argv", ["paired_speed.py", "--table"])
    paired.main()
    lines = capsys.readouterr().out.splitlines()
    saved = json.loads(paired.DEFAULT_OUT.read_text())["runs"]
    rows = sum(2 * len(run["cases"]) for run in saved)
    assert len(lines) == 2 + rows
    first = saved[0]["cases"]["kf"]["cold"]
    low, high = first["median_ratio_95"]
    assert f"{first['median_ratio']:.2f} [{low:.2f}, {high:.2f}]" in lines[3]
    assert lines[3].endswith(f"| {first['verdict']} |")
