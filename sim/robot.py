"""Robot descriptions: the one entry point to an arm's definition, which everything else reads.

Owns the registry of built-in robots (``sim/robots/*.toml``) and :func:`load_robot`, and
re-exports the data model and the readers, so that ``jointguard.sim.robot`` is the one place to
import them from:

* ``sim.robot_model``: the data model and its validation (:class:`Robot`, :class:`Joint`, ...),
* ``sim.robot_dh``: standard and modified DH tables (:func:`robot_from_dh`),
* ``sim.robot_urdf``: URDF files (:func:`robot_from_urdf`),
* ``sim.robot_toml``: our TOML robot files (:func:`robot_from_toml`),
* ``sim.robot_frames``: the frame arithmetic the DH and URDF readers share.

It must not compute dynamics (``sim.dynamics``) or simulate anything (``sim.plant``).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .robot_dh import robot_from_dh
from .robot_model import (OBSERVER_OPTION_KEYS, CurrentSensor, Encoder, FrictionParams, Inertial, Joint, Robot,
                          RobotDescriptionError, checked_observer_options, example_robot_data_dir)
from .robot_toml import robot_from_toml
from .robot_urdf import robot_from_urdf

__all__ = [
    "RobotDescriptionError", "Inertial", "FrictionParams", "CurrentSensor", "Encoder",
    "Joint", "Robot", "load_robot", "builtin_robot_names", "robot_from_dh", "robot_from_toml",
    "robot_from_urdf", "example_robot_data_dir", "OBSERVER_OPTION_KEYS", "checked_observer_options",
]


# ----------------------------------------------------------------------------- registry

def builtin_robot_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in resources.files("jointguard.sim.robots").iterdir()
                  if p.name.endswith(".toml"))


def load_robot(name_or_path: str | Path) -> Robot:
    """A built-in robot by name, or a robot file (``.toml`` or ``.urdf``) by path."""
    text = str(name_or_path)
    if text in builtin_robot_names():
        with resources.as_file(resources.files("jointguard.sim.robots") / f"{text}.toml") as file:
            return robot_from_toml(file)
    path = Path(text)
    if path.suffix.lower() == ".urdf":
        if not path.is_file():
            raise RobotDescriptionError(f"robot file '{path}' not found")
        return robot_from_urdf(path)
    if path.suffix.lower() == ".toml":
        if not path.is_file():
            raise RobotDescriptionError(f"robot file '{path}' not found")
        return robot_from_toml(path)
    raise RobotDescriptionError(
        f"unknown robot '{text}'; expected one of {builtin_robot_names()} or a .toml/.urdf file")
