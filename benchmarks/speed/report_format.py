"""Number formats of the reports and the loader of their text templates (``templates/*.md``)."""

from __future__ import annotations

import functools
from pathlib import Path
from string import Template

TEMPLATES = Path(__file__).resolve().parent / "templates"


@functools.cache
def blocks(name: str) -> dict[str, Template]:
    """The blocks of ``templates/<name>``: a line ``@@ block`` starts one, ``@@#`` lines are
    comments; leading and trailing blank lines of a block are dropped."""
    out: dict[str, list[str]] = {}
    current = None
    for line in (TEMPLATES / name).read_text(encoding="utf-8").split("\n"):
        if line.startswith("@@#"):
            continue
        if line.startswith("@@ "):
            current = line[3:].strip()
            out[current] = []
        elif current is not None:
            out[current].append(line)
    return {key: Template("\n".join(lines).strip("\n")) for key, lines in out.items()}


def text(template: str, block: str, **values: object) -> str:
    """Block ``block`` of ``templates/<template>`` with ``values`` filled in (all must be given)."""
    return blocks(template)[block].substitute(**values)


def fmt_ms(value: float) -> str:
    if value >= 1000:
        return f"{value:,.0f}"
    if value >= 100:
        return f"{value:.0f}"
    if value >= 10:
        return f"{value:.1f}"
    return f"{value:.2f}"


fmt_us = fmt_ms


def fmt_ratio(value: float | None) -> str:
    """A speed-up: '132x', '1.5x', '0.29x' ('' for None)."""
    if value is None:
        return ""
    if value >= 10:
        return f"{value:,.0f}x"
    return f"{value:.2f}x" if value < 1 else f"{value:.1f}x"


def fmt_fraction(value: float) -> str:
    """A time ratio: '0.87', '2.21', '19.2', '140'."""
    if value >= 100:
        return f"{value:,.0f}"
    if value >= 10:
        return f"{value:.1f}"
    return f"{value:.2f}"


def fmt_diff(agreement: dict | None) -> tuple[str, str]:
    if not agreement:
        return "(reference)", "(reference)"
    return f"{agreement['mean']:.1e}", f"{agreement['cov']:.1e}"


def markdown_table(head: list[str], rows: list[list[str]], align: str | None = None) -> str:
    """A markdown table; ``align`` is the separator row's cells ('---' each by default)."""
    separator = "|" + (align or "---|" * len(head))
    lines = ["| " + " | ".join(head) + " |", separator]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines)
