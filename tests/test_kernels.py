"""sim.kernels: generated modules are cached on disk under a content hash, and compiled when numba is present."""

import importlib.util
import os
import subprocess
import sys

import pytest

from jointguard.sim import kernels

_SOURCE = '''from jointguard.sim.kernels import jit


@jit
def twice(x):
    return 2.0 * x
'''


def test_jit_compiles_with_numba_and_can_be_switched_off():
    def plus_one(x):
        return x + 1.0

    compiled = kernels.jit(plus_one)
    assert compiled(1.5) == 2.5
    if importlib.util.find_spec("numba") is not None:
        assert kernels.JIT_ENABLED and compiled.py_func is plus_one       # a numba dispatcher
    else:
        assert not kernels.JIT_ENABLED and compiled is plus_one
    probe = "import jointguard.sim.kernels as k; print(k.JIT_ENABLED)"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                            env={**os.environ, "JOINTGUARD_NO_JIT": "1"})
    assert result.stdout.strip() == "False"


def test_load_module_writes_once_and_reuses(tmp_path, monkeypatch):
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path))
    source = _SOURCE + f"\n# {tmp_path.name}\n"          # a source no other test run has loaded
    module = kernels.load_module("test_twice", source)
    assert module.twice(1.25) == 2.5
    files = list(tmp_path.glob("jg_test_twice_*.py"))
    assert len(files) == 1 and files[0].read_text() == source
    assert kernels.load_module("test_twice", source) is module            # same process: same module
    del sys.modules[module.__name__]
    again = kernels.load_module("test_twice", source)                     # fresh import of the cached file
    assert again is not module and again.twice(2.0) == 4.0
    assert list(tmp_path.glob("jg_test_twice_*.py")) == files


def test_dependencies_change_the_module_name(tmp_path, monkeypatch):
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path / "cache"))
    helper = tmp_path / "helper.py"
    helper.write_text("A = 1\n")
    source = _SOURCE + f"\n# {tmp_path.name} deps\n"
    first = kernels.load_module("test_deps", source, depends_on=(helper,))
    helper.write_text("A = 2\n")
    second = kernels.load_module("test_deps", source, depends_on=(helper,))
    assert first.__name__ != second.__name__


def test_cache_dir_falls_back_when_not_writable(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(blocked / "kernels"))
    path = kernels.cache_dir()
    assert path.is_dir() and "jointguard-kernels" in path.name


def test_generated_errors_do_not_leave_a_module_behind(tmp_path, monkeypatch):
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path))
    with pytest.raises(ZeroDivisionError):
        kernels.load_module("test_broken", "X = 1 / 0\n")
    assert not [name for name in sys.modules if name.startswith("jg_test_broken_")]
