"""Optional dependencies: import them on first use, or fail with the extra that installs them.

The soft robot needs mujoco (``pip install 'filterkit[softrobot]'``) and the BROAD VQF peer needs
vqf (``pip install 'filterkit[broad]'``); the rest of filterkit works without them. A missing one
raises :class:`ModuleNotFoundError` (so ``except ImportError`` and ``pytest.importorskip`` still
work) whose message names the extra, rather than a bare ``No module named 'mujoco'``.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

__all__ = ["check_installed", "missing_message", "require"]


def missing_message(name: str, *, extra: str, purpose: str | None = None) -> str:
    """The error text for a missing ``name``: what needs it and the ``pip install`` line to run."""
    what = f"{purpose} needs" if purpose else "this needs"
    return (
        f"{what} the optional package {name!r}, which is not installed: "
        f"pip install 'filterkit[{extra}]' (or pip install -e '.[{extra}]' in a clone)"
    )


def check_installed(name: str, *, extra: str, purpose: str | None = None) -> None:
    """Raise ``ModuleNotFoundError`` naming ``extra`` unless ``name`` is importable; import nothing.

    For modules whose import has side effects that must come later (mujoco fixes its OpenGL
    backend when first imported).
    """
    try:
        found = importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a parent package missing, or a broken __spec__
        found = False
    if not found:
        raise ModuleNotFoundError(missing_message(name, extra=extra, purpose=purpose), name=name)


def require(name: str, *, extra: str, purpose: str | None = None) -> ModuleType:
    """Import and return the optional module ``name``; if it is missing, say which extra installs it.

    Args:
        name: the module to import, e.g. ``"mujoco"``.
        extra: the filterkit extra that installs it, e.g. ``"softrobot"``.
        purpose: what needs it, for the message, e.g. ``"the simulated soft robot"``.

    Raises:
        ModuleNotFoundError: ``name`` is not installed; the message reads
            ``pip install 'filterkit[<extra>]'``.
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        # Only the module itself (or its parent package) missing means "install the extra"; a
        # dependency of an installed module failing is a different problem, shown as it is.
        if error.name is None or not (name == error.name or name.startswith(f"{error.name}.")):
            raise
        raise ModuleNotFoundError(
            missing_message(name, extra=extra, purpose=purpose), name=name
        ) from error
