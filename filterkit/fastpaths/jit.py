"""Runtime compilation of the host step: casadi's JIT with the system's C compiler, in a
per-user temporary directory, switched off by ``FILTERKIT_HOST_COMPILE=0`` and skipped (the
virtual machine runs the step, with the same numbers) without a compiler or a writable
directory."""

from __future__ import annotations

import functools
import getpass
import os
import shutil
import tempfile
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import casadi as ca

# step key (see host_compiled._kernels_for) -> its compiled chunk (None: no working compiler)
_compiled: dict[tuple, ca.Function | None] = {}
_lock = threading.Lock()


COMPILE_VARIABLE = "FILTERKIT_HOST_COMPILE"
"""Set to ``0`` to switch runtime compilation off: the host step then always runs on casadi's
virtual machine (the same numbers, about a microsecond per system and step slower)."""


def compilation_enabled() -> bool:
    """Whether the host step may be compiled to C at run time (see :data:`COMPILE_VARIABLE`)."""
    return os.environ.get(COMPILE_VARIABLE, "1").strip().lower() not in ("0", "false", "no", "off")


@functools.cache
def _jit_directory() -> str | None:
    """The directory for casadi's generated sources and libraries: one per user in the system's
    temporary directory (casadi names each file uniquely and removes it with its function), or
    None where it cannot be made or written (a read-only temporary directory: no compile)."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no user name (some containers): the numeric id
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    path = os.path.join(tempfile.gettempdir(), f"filterkit-jit-{user}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError:
        return None
    return path if os.access(path, os.W_OK | os.X_OK) else None


def compile_chunk(chunk: ca.Function, key: tuple) -> ca.Function | None:
    """``chunk`` compiled to C by casadi's JIT, None without a working C compiler or a writable
    directory for its files (cached by ``key``, the content the chunk is built from: the same
    step compiles once per process)."""
    import casadi as ca

    with _lock:
        if key not in _compiled:
            compiler = shutil.which("gcc") or shutil.which("cc")
            directory = _jit_directory()
            compiled = None
            if compiler is not None and directory is not None:
                inputs = [ca.MX.sym(f"in{i}", chunk.sparsity_in(i)) for i in range(chunk.n_in())]
                options = {
                    "jit": True,
                    "compiler": "shell",
                    "jit_name": "filterkit_chunk",
                    "jit_temp_suffix": True,
                    "jit_options": {
                        "compiler": compiler,
                        "flags": ["-O1"],  # -O2 compiles twice as long for little more
                        "verbose": False,
                        # casadi writes the C source and the library into the working
                        # directory otherwise.
                        "directory": directory + os.sep,
                    },
                }
                try:
                    compiled = ca.Function("chunk", inputs, chunk(*inputs), options)
                except (RuntimeError, OSError):
                    pass  # the compiler failed: the virtual machine runs it
            _compiled[key] = compiled
        return _compiled[key]
