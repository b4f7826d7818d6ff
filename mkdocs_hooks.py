"""mkdocs hooks and a griffe extension for the documentation site (see mkdocs.yml).

* The notebooks stay in ``notebooks/`` (the test suite executes them there, ``pytest --nbmake``);
  every ``notebooks/*.ipynb`` is added to the site as ``notebooks/<name>/`` and to the nav's
  ``Tutorials`` section, so a new notebook is rendered without editing mkdocs.yml. mkdocs-jupyter
  executes them when ``FILTERKIT_DOCS_EXECUTE=true`` (``make docs``), so the pages show their
  outputs and figures; the test suite's build renders them as saved (without outputs), to stay fast.
* :class:`SphinxRoles` turns the Sphinx roles of the docstrings (``:class:`~filterkit.Filter```,
  ``:meth:`update_one```) into cross-references that mkdocstrings resolves. They are *optional*
  references: a role naming something the API pages do not render (a private helper) becomes plain
  code rather than a build error. Links written in the Markdown pages stay strict.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import griffe
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parent
NOTEBOOKS = ROOT / "notebooks"
TUTORIALS = NOTEBOOKS.name  # the site mirrors the repository: notebooks/<name>/
NAV_SECTION = "Tutorials"


def _notebooks() -> list[Path]:
    return sorted(p for p in NOTEBOOKS.glob("*.ipynb") if not p.name.startswith("."))


def _title(notebook: Path) -> str:
    """The notebook's first Markdown heading, else its file name."""
    try:
        cells = json.loads(notebook.read_text())["cells"]
    except (OSError, ValueError, KeyError):
        cells = []
    for cell in cells:
        if cell.get("cell_type") != "markdown":
            continue
        source = cell.get("source", "")
        text = "".join(source) if isinstance(source, list) else source
        for line in text.splitlines():
            if line.startswith("# "):
                return line[2:].strip()
    return notebook.stem.replace("_", " ")


def on_config(config: Any) -> Any:
    """Fill the nav's Tutorials section with one entry per notebook."""
    entries = [{_title(nb): f"{TUTORIALS}/{nb.name}"} for nb in _notebooks()]
    for item in config.nav or []:
        if isinstance(item, dict) and NAV_SECTION in item:
            item[NAV_SECTION] = entries
    return config


@event_priority(100)  # before mkdocs-jupyter's on_files, which wraps every .ipynb it is given
def on_files(files: Files, config: Any) -> Files:
    """Add every notebooks/*.ipynb to the site's files (under notebooks/, outside docs/)."""
    for nb in _notebooks():
        files.append(
            File(f"{TUTORIALS}/{nb.name}", str(ROOT), config.site_dir, config.use_directory_urls)
        )
    return files


_ROLE = re.compile(
    r":(?:py:)?(?:class|meth|func|attr|mod|data|exc|obj):`(~?)([A-Za-z_][\w.]*)(\(\))?`"
)


class SphinxRoles(griffe.Extension):
    """Rewrite Sphinx roles in docstrings as optional mkdocstrings cross-references."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        """Rewrite every docstring of ``pkg`` (modules, classes, functions, attributes)."""
        self._visit(pkg)

    def _visit(self, obj: griffe.Object) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(lambda m: self._reference(obj, m), obj.docstring.value)
        for member in obj.members.values():
            if not member.is_alias:
                self._visit(member)

    @staticmethod
    def _reference(obj: griffe.Object, match: re.Match) -> str:
        tilde, name, call = match.groups()
        shown = (name.rsplit(".", 1)[-1] if tilde else name) + (call or "")
        head, _, rest = name.partition(".")
        target = None
        for scope in (obj, obj.parent):
            if scope is None:
                continue
            try:
                target = scope.resolve(head)
                break
            except Exception:  # noqa: BLE001 - a name outside griffe's view stays plain code
                continue
        if target is None and head == "filterkit":
            target = head
        if target is None:
            return f"`{shown}`"
        path = f"{target}.{rest}" if rest else target
        return f'<autoref identifier="{path}" optional><code>{shown}</code></autoref>'
