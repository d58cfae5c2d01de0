"""The house follows the data flow (design notes §3): the import-linter contracts in pyproject.toml.

The folders are subpackages of ``jointguard`` mapped by setuptools ``package-dir``, which an import
graph builder cannot walk from the installed package; the test lays them out as one package tree
in a temporary directory (what a normal install produces) and runs ``lint-imports`` on it.
"""

import os
import pathlib
import shutil
import subprocess
import sys


ROOT = pathlib.Path(__file__).resolve().parents[1]
FOLDERS = ("hdl", "sim", "host_tools", "protocol", "daemon")


def _package_tree(target: pathlib.Path) -> pathlib.Path:
    package = target / "jointguard"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "jointguard", package, ignore=ignore)
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, package / folder, ignore=ignore)
    return target


def _lint(tree: pathlib.Path, config: pathlib.Path) -> subprocess.CompletedProcess:
    lint = pathlib.Path(sys.executable).with_name("lint-imports")
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run([str(lint), "--config", str(config), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


def test_import_contracts_are_kept(tmp_path):
    result = _lint(_package_tree(tmp_path), ROOT / "pyproject.toml")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "0 broken" in result.stdout


def test_a_forbidden_import_breaks_a_contract(tmp_path):
    """The check is live: gateware that imports the simulator is reported."""
    tree = _package_tree(tmp_path)
    (tree / "jointguard" / "hdl" / "_layer_probe.py").write_text("from jointguard.sim import robot  # noqa\n")
    result = _lint(tree, ROOT / "pyproject.toml")
    assert result.returncode != 0
    assert "jointguard.hdl._layer_probe -> jointguard.sim.robot" in result.stdout
