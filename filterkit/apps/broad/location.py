"""Where the BROAD data is looked for by the tests, the notebook, the benchmark and the docs.

One environment variable, one default location:

* ``FILTERKIT_BROAD``, if set, is the folder holding the BROAD trials (the ``*.hdf5`` files, or
  a ``data_hdf5`` folder with them, and ``trials.json``);
* otherwise ``../shared/data/broad`` relative to the root of the filterkit checkout, i.e. a folder
  ``shared/data/broad`` beside the repository.

The library's own functions (:func:`~filterkit.apps.broad.load_broad`, the benchmark) take a path;
only these helpers read the variable, so that scripts and tests agree on it and say the same
thing when the data is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

from .reader import DOWNLOAD_HINT

__all__ = ["BROAD_ENV", "DEFAULT_BROAD_DIR", "broad_data_dir", "has_broad_data", "missing_broad"]

BROAD_ENV = "FILTERKIT_BROAD"
"""The environment variable naming the BROAD data folder."""
DEFAULT_BROAD_DIR = Path("..", "shared", "data", "broad")
"""The default BROAD folder, relative to the repository root (beside the checkout)."""


def broad_data_dir(root: str | os.PathLike[str] = ".") -> Path:
    """The BROAD folder: ``$FILTERKIT_BROAD`` if set, else ``root/../shared/data/broad``.

    Args:
        root: the repository root that the default location is relative to (default: the
            working directory).

    Returns:
        The folder (it may not exist; see :func:`has_broad_data`).
    """
    value = os.environ.get(BROAD_ENV, "").strip()
    if value:
        return Path(value).expanduser()
    return Path(root) / DEFAULT_BROAD_DIR


def has_broad_data(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds BROAD trial files (``*.hdf5`` directly or in ``data_hdf5/``)."""
    folder = Path(path).expanduser()
    return any(folder.glob("*.hdf5")) or any((folder / "data_hdf5").glob("*.hdf5"))


def missing_broad(path: str | os.PathLike[str]) -> str:
    """The message for absent data at ``path``: what to download and where to put it."""
    return (
        f"BROAD data not found at {str(path)!r}: {DOWNLOAD_HINT}, then set {BROAD_ENV} to that "
        f"folder or put it at {DEFAULT_BROAD_DIR.as_posix()} beside the repository"
    )
