"""The layer contracts of setup.cfg hold: the core imports nothing above it, and only the command
line imports the applications (import-linter's ``lint-imports``)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept() -> None:
    executable = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if executable is None:
        pytest.fail("lint-imports is not installed: it is in the 'test' extra (import-linter)")
    result = subprocess.run([executable, "setup.cfg"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_no_module_name_is_repeated_across_packages() -> None:
    # A name says what a module holds; the one shared name is base.py, each package's base classes.
    names: dict[str, list[str]] = {}
    for path in sorted((ROOT / "filterkit").rglob("*.py")):
        if path.name != "__init__.py":
            names.setdefault(path.name, []).append(str(path.relative_to(ROOT)))
    repeated = {name: paths for name, paths in names.items() if len(paths) > 1}
    assert set(repeated) <= {"base.py"}, repeated


def test_no_module_is_shadowed_by_a_name_of_its_package() -> None:
    """``import filterkit.x.y as m`` must give the module: a package that re-exports a function
    under its module's name (``from .y import y``) hands out the function instead."""
    import importlib
    import pkgutil
    import types

    import filterkit

    shadowed = []

    def walk(package: types.ModuleType) -> None:
        for info in pkgutil.iter_modules(package.__path__):
            if info.name == "__main__":
                continue
            module = importlib.import_module(f"{package.__name__}.{info.name}")
            if not isinstance(getattr(package, info.name), types.ModuleType):
                shadowed.append(module.__name__)
            if info.ispkg:
                walk(module)

    walk(filterkit)
    assert shadowed == [], shadowed
