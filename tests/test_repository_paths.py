"""No absolute machine paths in the repository: results, docs and code name files relative to the
project, the user's home (``~``) or by what made them, never by where one machine kept them."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# A path under one machine's home, scratch or temporary folders (the top folder, then a name);
# URLs and '~' paths are not machine paths.
MACHINE_FOLDERS = ("work", "root", r"home/[\w.-]+", r"Users/[\w.-]+", r"tmp/[\w.-]+")
MACHINE_PATH = re.compile(r"(?<![\w:/.~])/(?:" + "|".join(MACHINE_FOLDERS) + r")/")


def _tracked_files() -> list[Path]:
    try:
        listed = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files cannot be listed")
    return [ROOT / name for name in listed]


def test_no_tracked_file_names_a_machine_path():
    found = []
    for path in _tracked_files():
        if path.suffix not in {".py", ".md", ".json", ".cfg", ".txt", ".ipynb", ".toml", ".yml"}:
            continue
        if path == Path(__file__).resolve() or not path.is_file():
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not found, "absolute machine paths:\n" + "\n".join(found[:20])
