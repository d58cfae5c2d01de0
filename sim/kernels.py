"""Compiled kernels: generated source written to an on-disk cache and compiled with numba.

Owns how generated code becomes fast code: :func:`load_module` writes a module's source (e.g.
the plant's integrator with the dynamics traced by ``sim.dynamics``) to a cache directory under a
name that hashes the source and everything it imports, imports it, and lets numba compile its
``@jit`` functions with ``cache=True`` next to it, so a robot's kernel is compiled once per
machine, not once per run.  :data:`jit` is numba's ``njit(cache=True)`` when numba is installed
and the identity otherwise (the same code then runs as plain Python, with the same results, more
slowly), or when ``JOINTGUARD_NO_JIT=1``.  It knows nothing about robots or physics.

Cache directory: ``$JOINTGUARD_CACHE_DIR``, else ``$XDG_CACHE_HOME/jointguard/kernels``, else
``~/.cache/jointguard/kernels``; deleting it is always safe.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["jit", "JIT_ENABLED", "ARGUMENT_ERRORS", "cache_dir", "load_module"]


def _numba_jit():
    if os.environ.get("JOINTGUARD_NO_JIT", "") not in ("", "0"):
        return None
    try:
        import numba
    except ImportError:
        return None
    return numba


_numba = _numba_jit()
#: True when kernels are compiled by numba (else they run as Python).
JIT_ENABLED = _numba is not None
#: What a compiled kernel's call raises for arguments it cannot take (numba's typing of a new
#: type), before any of it runs: catching these retries nothing half done.
ARGUMENT_ERRORS = (TypeError, _numba.core.errors.TypingError) if _numba is not None else ()


def jit(function):
    """``numba.njit(cache=True)`` (nopython, no fastmath: IEEE results as in Python), or identity."""
    if _numba is None:
        return function
    return _numba.njit(cache=True)(function)


def cache_dir() -> Path:
    """Where generated modules and numba's compiled code live (created on demand)."""
    root = os.environ.get("JOINTGUARD_CACHE_DIR")
    if root:
        path = Path(root)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(base) / "jointguard" / "kernels"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.touch()
        probe.unlink()
    except OSError:
        path = Path(tempfile.gettempdir()) / f"jointguard-kernels-{os.getuid()}"
        path.mkdir(parents=True, exist_ok=True)
    return path


def load_module(stem: str, source: str, depends_on: tuple = ()):
    """Import generated ``source`` as a module (compiled by numba where it uses :data:`jit`).

    ``depends_on``: files whose content the generated code relies on (the modules it imports its
    ``@jit`` helpers from): numba's cache tracks the generated file only, so their content goes
    into the file name's hash, and editing a helper makes a new module.
    """
    digest = hashlib.sha256(source.encode())
    for dependency in depends_on:
        digest.update(Path(dependency).read_bytes())
    digest.update(f"jit={JIT_ENABLED} numba={getattr(_numba, '__version__', '')}".encode())
    name = f"jg_{stem}_{digest.hexdigest()[:16]}"
    module = sys.modules.get(name)
    if module is not None:
        return module
    path = cache_dir() / f"{name}.py"
    if not path.exists() or path.read_text() != source:
        # atomic: concurrent runs never import a half-written file
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as handle:
            handle.write(source)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module
