"""docs/performance-amdf.md from an α-MDF speed run's results (the JSON); the prose is in
``templates/performance-amdf.md``, the tables are made here."""

from __future__ import annotations

from .amdf_models import (
    BATCHES,
    DEKF_HIDDEN,
    FEATURE_DIM,
    IMAGE_SIZE,
    LABELS,
    MAIN,
    PAPER_ROW,
    PAPER_S,
    STATED_THREADS,
    TARGETS,
)
from .report_format import text

PAGE = "performance-amdf.md"  # the template
COMMAND = "python benchmarks/amdf_speed.py"


def _ms(value: float | None) -> str:
    if value is None:
        return "-"
    ms = value * 1e3
    return f"{ms:.2f}" if ms < 10 else f"{ms:.1f}" if ms < 100 else f"{ms:.0f}"


def _x(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _verdict(met: bool) -> str:
    return "met" if met else "**not met**"


def summarise(results: dict) -> list[str]:
    """Data-driven sentences about the profile and the what-ifs (stored as the run's findings)."""
    out = []
    profiles = results.get("profile", {})
    ops = results["passes"].get("1", {}).get("batches", {}).get("B1", {}).get("ops_per_step")
    if ops:
        b1 = results["passes"]["1"]["batches"]["B1"]["targets"]["amdf_vs_dekf"]["ratio"]
        amdf, dekf = f"{ops['amdf-imu']:.0f}", f"{ops['dekf']:.0f}"
        out.append(text(PAGE, "finding_ops", amdf=amdf, dekf=dekf, ratio=f"{b1:.2f}"))
    for key in ("amdf-imu@B32", "amdf-imu[none]@B32"):
        p = profiles.get(key)
        if p:
            tops = ", ".join(f"`{op['op']}` {100 * op['share']:.0f}%" for op in p["ops"]["top"][:3])
            parts = sorted(p["modules"]["shares"].items(), key=lambda kv: -kv[1])[:2]
            out.append(
                text(
                    PAGE,
                    "finding_profile",
                    label=p["label"],
                    part0=parts[0][0],
                    share0=f"{100 * parts[0][1]:.0f}",
                    part1=parts[1][0],
                    share1=f"{100 * parts[1][1]:.0f}",
                    tops=tops,
                )
            )
    for section in results.get("what_if", []):
        rows = {r["name"]: r for r in section["rows"]}
        parts = [f"as shipped {rows['amdf-imu']['ratio_to_dekf']:.2f}"]
        for name, label in (
            ("amdf-imu[dropout]", "with `stochastic='dropout'`"),
            ("amdf-imu[none]", "with deterministic layers"),
        ):
            parts.append(f"{label} {rows[name]['ratio_to_dekf']:.2f}")
        sentence = text(
            PAGE,
            "finding_what_if",
            threads=section["threads"],
            batch=section["batch"],
            parts=", ".join(parts),
            target=f"{TARGETS['amdf_vs_dekf']['paper_ratio']:.2f}",
        )
        three = rows.get("amdf-3vec")
        if three:
            sentence += text(
                PAGE,
                "finding_what_if_three",
                three=f"{three['ratio_to_one_modality']:.2f}",
                target=f"{TARGETS['three_vs_one']['paper_ratio']:.2f}",
            )
        out.append(sentence + ".")
    return out


def suggested_fixes(results: dict) -> list[str]:
    """The changes the profile points at, with the what-if numbers where this run measured them."""
    if not results.get("profile", {}):
        return []
    rows = {}
    for section in results.get("what_if", []):
        if section["threads"] == 1:
            rows.update({(r["name"], section["batch"]): r for r in section["rows"]})
    batch = max((b for _, b in rows), default=None)

    def measured(name: str, key: str = "ratio_to_dekf") -> str:
        row = rows.get((name, batch))
        if row is None or row.get(key) is None:
            return ""
        what = "α-MDF / dEKF" if key == "ratio_to_dekf" else "3 / 1 modalities"
        return f" ({what} {row[key]:.2f}, measured at 1 thread, B = {batch})"

    floor = rows.get(("amdf-imu[none]", batch), {}).get("ratio_to_dekf")
    below = floor is not None and floor <= TARGETS["amdf_vs_dekf"]["paper_ratio"]
    verdict = text(PAGE, "floor_below" if below else "floor_above")
    return [
        text(PAGE, "fix_dropout", measured=measured("amdf-imu[dropout]")),
        text(PAGE, "fix_floor", measured=measured("amdf-imu[none]"), verdict=verdict),
    ]


def _targets_table(results: dict) -> list[str]:
    lines = [
        f"| target | B | {STATED_THREADS} threads (stated) | 1 thread (cross-check) | paper | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for key, target in TARGETS.items():
        for batch, _ in BATCHES:
            cells, mets = [], []
            for threads in (STATED_THREADS, 1):
                passed = results["passes"].get(str(threads))
                if passed is None:
                    cells.append("-")
                    continue
                t = passed["batches"][f"B{batch}"]["targets"][key]
                cells.append(f"{t['ratio']:.2f} ({'met' if t['met'] else 'not met'})")
                mets.append(t["met"])
            if all(mets):
                verdict = "**met**"
            elif not any(mets):
                verdict = "**not met**"
            else:
                verdict = "**unclear**: the passes disagree (see the contention note)"
            lines.append(
                f"| {target['label']} | {batch} | {cells[0]} | {cells[1]} | <= {target['paper_ratio']:.2f} | {verdict} |"
            )
    return lines


def _batch_tables(section: dict, *, judged: bool = True) -> list[str]:
    """A batch size's times per filter, then its ratios against the targets and for context."""
    lines = [
        "| filter | ms per step (best) | ms per step (median) | ratio to dEKF | paper s per step | paper ratio to dEKF | aten ops per step |",
        "|---|---|---|---|---|---|---|",
    ]
    timings = section["timings"]
    dekf = timings["dekf"]["best_s"]
    for name in MAIN:
        t = timings[name]
        paper = PAPER_S.get(PAPER_ROW.get(name, ""))
        ops = section.get("ops_per_step", {}).get(name)
        lines.append(
            f"| {LABELS[name]} | {_ms(t['best_s'])} | {_ms(t['median_s'])} | {_x(t['best_s'] / dekf)} | "
            f"{'-' if paper is None else f'{paper:.3f}'} | {_x(None if paper is None else paper / PAPER_S['dekf'])} | "
            f"{'-' if ops is None else f'{ops:.0f}'} |"
        )
    lines += [
        "",
        "| ratio | best / best | median / median | paper | target |",
        "|---|---|---|---|---|",
    ]
    for target in section["targets"].values():
        r = target["ratios"]
        verdict = f"<= {target['paper_ratio']:.2f}: {_verdict(target['met'])}"
        lines.append(
            f"| {target['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | "
            f"{target['paper_ratio']:.2f} | {verdict if judged else '(context)'} |"
        )
    for ctx in section["context"].values():
        r = ctx["ratios"]
        lines.append(
            f"| {ctx['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | {_x(ctx['paper_ratio'])} | (context) |"
        )
    return lines + [""]


def _cuda(results: dict) -> tuple[list[str], str]:
    """The CUDA section's lines and the Method bullet (both empty for runs without a CUDA pass)."""
    cuda = results.get("cuda")
    if cuda is None:
        return [], ""
    if cuda.get("status") == "failed":
        return [text(PAGE, "cuda_failed", device=cuda["device"], reason=cuda["reason"]), ""], ""
    if cuda.get("status") != "ok":
        return [], text(PAGE, "cuda_none", reason=cuda.get("reason", "not run")) + "\n"
    lines = [
        text(PAGE, "cuda_head", device=cuda["device"], cuda_version=cuda.get("torch_cuda")),
        "",
    ]
    for section in cuda["batches"].values():
        lines += [
            f"#### CUDA, batch {section['batch']} (T = {section['steps']} steps per call, "
            f"{section['rounds']} interleaved rounds)",
            "",
        ]
        lines += _batch_tables(section, judged=False)
    return lines, ""


def render_docs(results: dict) -> str:
    m = results["machine"]
    t_one, t_three = TARGETS["amdf_vs_dekf"]["paper_ratio"], TARGETS["three_vs_one"]["paper_ratio"]
    lines = [text(PAGE, "intro", t_one=f"{t_one:.2f}", t_three=f"{t_three:.2f}"), ""]
    lines += _targets_table(results)
    lines += ["", text(PAGE, "batch_note")]
    if m.get("contended"):
        load = f"{m['load_average_start'][0]:.1f}"
        lines += ["", text(PAGE, "contended", load=load, cpus=m["logical_cpus"])]
    lines += ["", "### Results", ""]
    for threads, passed in results["passes"].items():
        for section in passed["batches"].values():
            lines += [
                f"#### {threads} thread(s), batch {section['batch']} (T = {section['steps']} steps per call, "
                f"{section['rounds']} interleaved rounds)",
                "",
            ]
            lines += _batch_tables(section)
    lines += [
        text(PAGE, "sizes"),
        "",
        "| model | whole filter | whole filter, mean weights | process model | process model, mean weights |",
        "|---|---|---|---|---|",
    ]
    for name, p in results["parameters"].items():
        lines.append(
            f"| {LABELS[name]} | {p['whole']['total']:,} | {p['whole']['mean_weights']:,} | "
            f"{p['process_model']['total']:,} | {p['process_model']['mean_weights']:,} |"
        )
    lines.append("")
    cuda_lines, cuda_method = _cuda(results)
    lines += cuda_lines
    if results.get("profile"):
        lines += [text(PAGE, "profile_head", threads=results["profile_threads"]), ""]
        for prof in results["profile"].values():
            shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in prof["modules"]["shares"].items())
            lines += [
                f"**{prof['label']}** (one call):",
                "",
                f"- by part (forward hooks, wall time): {shares}.",
                "- top aten operators by self CPU time (torch.profiler):",
                "",
                "| operator | share of self CPU time | calls |",
                "|---|---|---|",
            ]
            for op in prof["ops"]["top"][:6]:
                lines.append(f"| `{op['op']}` | {100 * op['share']:.0f}% | {op['calls']} |")
            lines.append("")
    if results.get("what_if"):
        lines += [
            text(PAGE, "what_if_head"),
            "",
            "| variant | threads | B | ms per step (best) | ratio to dEKF (target <= 1.34) | 3 / 1 modalities (target <= 1.44) |",
            "|---|---|---|---|---|---|",
        ]
        for section in results["what_if"]:
            for row in section["rows"]:
                lines.append(
                    f"| {row['label']} | {section['threads']} | {section['batch']} | {_ms(row['best_s'])} | "
                    f"{row['ratio_to_dekf']:.2f} | {_x(row.get('ratio_to_one_modality'))} |"
                )
        lines.append("")
    if results.get("findings"):
        lines += ["### Findings", ""] + [f"- {f}" for f in results["findings"]] + [""]
    fixes = suggested_fixes(results)
    if fixes:
        lines += ["### What would close the rest (not made here)", ""]
        lines += [f"{i}. {f}" for i, f in enumerate(fixes, 1)] + [""]
    if results.get("skipped"):
        lines += ["Skipped for the time budget: " + "; ".join(results["skipped"]) + ".", ""]
    lines += [
        text(
            PAGE,
            "method",
            command=COMMAND,
            wall=f"{results['wall_s']:.0f}",
            cpu=m["cpu_model"],
            cpus=m["logical_cpus"],
            platform=m["platform"],
            python=m["python"],
            torch=m["torch"],
            load_start=f"{m['load_average_start'][0]:.1f}",
            load_end=f"{m['load_average_end'][0]:.1f}",
            probe_start=f"{m['contention_probe_us_start']:.0f}",
            probe_end=f"{m['contention_probe_us_end']:.0f}",
            features=FEATURE_DIM,
            image=IMAGE_SIZE,
            hidden=DEKF_HIDDEN,
            cuda=cuda_method,
        ),
        "",
    ]
    return "\n".join(lines)
