"""The documentation site builds with warnings as errors, and the public API is fully documented.

* ``mkdocs build --strict`` of the real site (``mkdocs.yml``): a broken link or anchor, an
  unresolved cross-reference or a docstring that griffe cannot match to its signature fails.
* The same configuration rejects a page with a broken link, a missing anchor and an unknown
  cross-reference (so a relaxed ``validation`` setting cannot slip in unnoticed).
* ``interrogate`` (configured in pyproject.toml) holds docstring coverage of ``filterkit/`` at 100%.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
API_PAGES = sorted((ROOT / "docs" / "api").glob("*.md"))

needs_mkdocs = pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None,
    reason="mkdocs is not installed: pip install -c constraints.txt -e '.[docs]' (make setup does)",
)
needs_interrogate = pytest.mark.skipif(
    importlib.util.find_spec("interrogate") is None,
    reason="interrogate is not installed: pip install -c constraints.txt -e '.[docs]' (make setup does)",
)


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


@needs_mkdocs
def test_site_builds_strict(tmp_path: Path) -> None:
    site = tmp_path / "site"
    proc = _run(
        "-m",
        "mkdocs",
        "build",
        "--strict",
        "--config-file",
        str(ROOT / "mkdocs.yml"),
        "-d",
        str(site),
        cwd=ROOT,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    for page in (
        "index.html",
        "swapping-gains/index.html",
        "training/index.html",
        "results/index.html",
    ):
        assert (site / page).is_file(), page
    for api in API_PAGES:  # every API page rendered something from the docstrings
        path = site / "api" / ("index.html" if api.stem == "index" else f"{api.stem}/index.html")
        assert 'class="doc doc-heading"' in path.read_text(), f"{api.name}: no object rendered"
    for notebook in NOTEBOOKS:  # every notebook is on the site, rendered without being executed
        assert (site / "notebooks" / notebook.stem / "index.html").is_file(), notebook.name
    assert not (ROOT / ".cache").exists(), "the build must not leave a cache in the repository"


@needs_mkdocs
def test_broken_references_fail_the_build(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Home\n\n## Present\n\nText.\n")
    (docs / "broken.md").write_text(
        "# Broken\n\n"
        "[a page that does not exist](missing-page.md)\n\n"
        "[an anchor that does not exist](index.md#absent)\n\n"
        "[an object that does not exist][filterkit.NoSuchThing]\n"
    )
    config = tmp_path / "mkdocs.yml"
    # The real configuration, with this docs folder, no notebooks hook and a two-page nav.
    config.write_text(
        json.dumps(
            {
                "INHERIT": str(ROOT / "mkdocs.yml"),
                "docs_dir": "docs",
                "hooks": [],
                "nav": ["index.md", "broken.md"],
            }
        )
    )
    proc = _run(
        "-m",
        "mkdocs",
        "build",
        "--strict",
        "--config-file",
        str(config),
        "-d",
        str(tmp_path / "site"),
        cwd=tmp_path,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0, f"a broken link must fail the strict build:\n{output}"
    for target in ("missing-page.md", "#absent", "filterkit.NoSuchThing"):
        assert target in output, f"no warning about {target}:\n{output}"


@needs_interrogate
def test_public_api_docstring_coverage() -> None:
    proc = _run("-m", "interrogate", "-vv", "--fail-under", "100", "filterkit", cwd=ROOT)
    missed = "\n".join(line for line in proc.stdout.splitlines() if "MISSED" in line)
    assert proc.returncode == 0, (
        f"public API docstring coverage below 100%; missing:\n{missed}\n{proc.stderr}"
    )
    assert "actual: 100.0%" in proc.stdout, proc.stdout
