"""Joint-space motion as the node's segments: quintic point-to-point durations within limits, waypoint files, back-off paths.

Owns :func:`quintic_duration_s` (the shortest rest-to-rest quintic a joint can follow: a
quintic of amplitude D over T peaks at 15D/(8T) rad/s and 10D/(√3·T²) rad/s²),
:func:`plan_move` (one segment per joint of a common duration, in node updates),
:func:`read_waypoints` (a text file: one line per waypoint, the joint positions in rad,
separated by spaces or commas; ``#`` starts a comment) and :func:`backoff_target` (the point a
given joint-space distance back along the path the arm came).  The node interpolates each
segment (target counts, duration updates) with a quintic of its own; this module only chooses
the targets and durations.  It must not send frames.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

__all__ = ["QUINTIC_PEAK_VELOCITY", "QUINTIC_PEAK_ACCELERATION", "quintic_duration_s", "Segment", "plan_move",
           "read_waypoints", "backoff_target", "MotionError"]

#: Rest-to-rest quintic s(τ) = 10τ³ − 15τ⁴ + 6τ⁵: peak ds/dτ = 15/8, peak |d²s/dτ²| = 10/√3.
QUINTIC_PEAK_VELOCITY = 15.0 / 8.0
QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


class MotionError(ValueError):
    """A move the daemon refuses (one line)."""


def quintic_duration_s(distance_rad: float, velocity_limit_rad_s: float, acceleration_limit_rad_s2: float) -> float:
    """The shortest T of a rest-to-rest quintic over ``distance_rad`` within both limits."""
    d = abs(distance_rad)
    if d == 0:
        return 0.0
    return max(QUINTIC_PEAK_VELOCITY * d / velocity_limit_rad_s,
               math.sqrt(QUINTIC_PEAK_ACCELERATION * d / acceleration_limit_rad_s2))


@dataclass(frozen=True)
class Segment:
    """One segment for every joint: targets (counts) and the common duration (updates)."""

    targets_counts: tuple
    duration_updates: int

    def duration_s(self, update_hz: float) -> float:
        return self.duration_updates / update_hz


def plan_move(start_counts, target_rad, counts_per_rad, velocity_limit_rad_s, acceleration_limit_rad_s2,
              update_hz: float, max_duration_updates: int = 0xFFFF) -> Segment:
    """The segment from ``start_counts`` to ``target_rad`` (module docstring); at least one update."""
    n = len(counts_per_rad)
    if len(target_rad) != n:
        raise MotionError(f"move target has {len(target_rad)} joint positions; expected {n}")
    targets, duration = [], 0.0
    for j, (start, goal, cpr) in enumerate(zip(start_counts, target_rad, counts_per_rad)):
        if not math.isfinite(goal):
            raise MotionError(f"move target joint {j + 1} = {goal!r}; expected a finite angle in rad")
        target = round(goal * cpr)
        targets.append(target)
        distance = (target - start) / cpr
        duration = max(duration, quintic_duration_s(distance, velocity_limit_rad_s[j], acceleration_limit_rad_s2[j]))
    updates = max(1, math.ceil(duration * update_hz))
    if updates > max_duration_updates:
        raise MotionError(f"move of {duration:.1f} s needs {updates} updates; a segment lasts at most "
                          f"{max_duration_updates} (split it into waypoints)")
    return Segment(tuple(targets), updates)


def read_waypoints(path, n_joints: int) -> list:
    """Joint positions (rad) of every waypoint of ``path`` (module docstring)."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise MotionError(f"waypoint file {path}: {exc.strerror or exc}") from None
    out = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise MotionError(f"waypoint file {path} line {number}: {line!r}; expected {n_joints} numbers (rad)") from None
        if len(values) != n_joints:
            raise MotionError(f"waypoint file {path} line {number}: {len(values)} values; expected {n_joints} (rad)")
        out.append(values)
    if not out:
        raise MotionError(f"waypoint file {path}: no waypoint; expected lines of {n_joints} joint positions (rad)")
    return out


def backoff_target(path_rad, distance_rad: float) -> list | None:
    """The point ``distance_rad`` (joint-space Euclidean arc length) back along ``path_rad``
    (oldest first; the last point is where the arm is); the path's start if it is shorter;
    None for an empty path."""
    if not path_rad:
        return None
    travelled = 0.0
    point = list(path_rad[-1])
    for previous in reversed(path_rad[:-1]):
        step = math.dist(previous, point)
        if travelled + step >= distance_rad and step > 0:
            a = (distance_rad - travelled) / step
            return [p + a * (q - p) for p, q in zip(point, previous)]
        travelled += step
        point = list(previous)
    return point
