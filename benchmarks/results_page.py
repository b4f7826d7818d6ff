"""docs/results.md is assembled from sections, one per benchmark script, each replaced in place."""

from __future__ import annotations

from pathlib import Path

from filterkit.atomic import atomic_path

HEADER = """# Results

Every figure on this page comes from a script in `benchmarks/`, named with its command in each
section; the JSON behind it (with seeds and configurations) is in `benchmarks/results/`.
"""


def replace_section(page: Path, name: str, body: str) -> None:
    """Put ``body`` between this section's markers in ``page`` (appended when new), atomically."""
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    text = page.read_text() if page.exists() else HEADER
    block = f"{begin}\n{body.strip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    with atomic_path(page) as temporary:
        temporary.write_text(text)
