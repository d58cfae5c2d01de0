"""Robot logs: reading a recorded trajectory (CSV) into arrays the replay and the identification use.

Owns the log format of ``jointguard replay``, ``identify`` and ``calibrate --log``, the column
maps for other CSV layouts, and the checks of a log (one-line errors naming the row and the
column).  It must not run observers (``host_tools.replay``) or fit models
(``host_tools.identify``).

The native format
-----------------
Comma-separated, one header row of column names that end in their unit, one row per sample —
what ``jointguard simulate --out`` writes in ``timeseries.csv`` (``host_tools.plots``):

* ``t_s`` — time stamp (s), strictly increasing; the steps may vary.
* ``q_j1_rad … q_jN_rad`` — joint positions (rad).
* ``qd_j1_rad_s …`` — joint velocities (rad/s), optional; sampled at the time stamp.
* ``current_j1_a …`` — motor currents (A), turned into τ_m = n·T_c·i by the robot's drive data,
  **or** ``tau_j1_nm …`` — measured joint torques (N·m), taken as τ_m.

``timeseries.csv``'s own names are accepted for what the observer saw: ``q_meas_j*_rad``
(positions from the encoder counts), ``qd_est_j*_rad_s`` (the front end's velocity estimate:
the mean over the last step, not a point sample) and ``current_meas_j*_a`` (currents decoded
from the ADC codes).  Other columns are ignored.  Without velocities, the replay estimates them
as the front end does, from position differences over each step.

Column maps
-----------
Another layout is described by a column map, a built-in name (:data:`COLUMN_MAPS`) or a TOML
file with one ``[log]`` table::

    [log]
    header = false                 # no header row: columns are 0-based indices
    delimiter = ","
    time = 0                       # a column index, or a header name when header = true
    position = [1, 2, 3, 4, 5, 6]
    velocity = [7, 8, 9, 10, 11, 12]     # optional
    velocity_sampling = "point"    # "point" (sampled at the stamp) or "mean" (over the last step)
    current = [13, 14, 15, 16, 17, 18]   # or: torque = [...]
    time_scale_s = 1.0             # optional: seconds per time unit (0.001 for ms stamps)

Checks (:class:`LogError`, a ValueError: the CLI prints it on one line and exits 2): a file or
a column that is missing, a joint count that differs from the robot's, a cell that is not a
finite number (row and column named), time stamps that repeat or go back (row named).
"""

from __future__ import annotations

import csv
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["JointLog", "ColumnMap", "LogError", "COLUMN_MAPS", "read_log", "column_map", "VELOCITY_SAMPLINGS",
           "write_log"]

#: What a velocity column means: sampled at the time stamp, or the mean over the step that ends
#: there (a backward difference or an edge-timed estimate).
VELOCITY_SAMPLINGS = ("point", "mean")


class LogError(ValueError):
    """A log that cannot be used; the message names the file, the row and the column."""


@dataclass(frozen=True)
class ColumnMap:
    """Where a CSV layout keeps each quantity (module docstring, "Column maps").

    Attributes
    ----------
    name : what the map is called (a built-in name or the TOML file).
    header : whether the first row holds column names.
    delimiter : the field separator.
    time, position, velocity, current, torque : column index (0-based) or header name, one per
        joint for the per-joint quantities; velocity and one of current/torque may be None.
    velocity_sampling : one of :data:`VELOCITY_SAMPLINGS`.
    time_scale_s : seconds per unit of the time column.
    """

    name: str
    header: bool
    delimiter: str = ","
    time: object = "t_s"
    position: tuple | None = None
    velocity: tuple | None = None
    current: tuple | None = None
    torque: tuple | None = None
    velocity_sampling: str = "point"
    time_scale_s: float = 1.0

    def __post_init__(self):
        if self.position is None:
            raise LogError(f"column map {self.name}: no 'position' columns")
        if self.current is not None and self.torque is not None:
            raise LogError(f"column map {self.name}: both 'current' and 'torque' columns; expected one of them")
        if self.current is None and self.torque is None:
            raise LogError(f"column map {self.name}: neither 'current' nor 'torque' columns; expected one of them")
        n = len(self.position)
        for what in ("velocity", "current", "torque"):
            cols = getattr(self, what)
            if cols is not None and len(cols) != n:
                raise LogError(f"column map {self.name}: {len(cols)} {what} columns for {n} position columns; "
                               "expected one per joint")
        if self.velocity_sampling not in VELOCITY_SAMPLINGS:
            raise LogError(f"column map {self.name}: velocity_sampling {self.velocity_sampling!r}; expected one of "
                           f"{', '.join(VELOCITY_SAMPLINGS)}")
        if not (math.isfinite(self.time_scale_s) and self.time_scale_s > 0):
            raise LogError(f"column map {self.name}: time_scale_s = {self.time_scale_s}; expected > 0 (s per unit)")

    @property
    def n_dof(self) -> int:
        return len(self.position)


#: Built-in column maps of known log layouts.
COLUMN_MAPS = {
    # The UR10 real-time-interface logs of ext_observer (Mamedov & Mikhel 2020; branch "ur",
    # folder ur/), as its own test program reads them: no header; t, q1..q6, q̇1..q̇6 (the
    # controller's actual velocities, taken as point samples), i1..i6 (actual motor currents, A).
    "ur10-ext-observer": ColumnMap(
        name="ur10-ext-observer", header=False, time=0, position=tuple(range(1, 7)),
        velocity=tuple(range(7, 13)), current=tuple(range(13, 19)), velocity_sampling="point"),
}


@dataclass(frozen=True)
class JointLog:
    """One recorded trajectory, m samples of n joints.

    Attributes
    ----------
    path : where it came from.
    time_s : (m,) strictly increasing time stamps (s), as logged (not shifted to 0).
    position_rad : (m, n).
    velocity_rad_s : (m, n) or None (not logged).
    velocity_sampling : "point" or "mean" (:data:`VELOCITY_SAMPLINGS`), for a logged velocity.
    current_a : (m, n) motor currents (A) or None.
    torque_nm : (m, n) measured joint torques (N·m) or None (exactly one of the two is set).
    columns : {quantity: [column names or indices]} that were read (for the summary).
    """

    path: str
    time_s: np.ndarray
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray | None
    velocity_sampling: str
    current_a: np.ndarray | None
    torque_nm: np.ndarray | None
    columns: dict = field(default_factory=dict)

    @property
    def n_dof(self) -> int:
        return self.position_rad.shape[1]

    @property
    def samples(self) -> int:
        return self.time_s.shape[0]

    @property
    def steps_s(self) -> np.ndarray:
        """(m − 1,) the time steps Δt_k = t_k − t_{k−1} (s)."""
        return np.diff(self.time_s)

    def motor_torque_nm(self, robot) -> np.ndarray:
        """(m, n) τ_m (N·m): the currents times the robot's n·T_c, or the measured torques."""
        if self.torque_nm is not None:
            return self.torque_nm.copy()
        return self.current_a * robot.torque_per_amp()[None, :]

    def slice(self, start: int, stop: int) -> "JointLog":
        """Rows ``start … stop − 1`` as a log of their own."""
        if not 0 <= start < stop <= self.samples or stop - start < 2:
            raise LogError(f"{self.path}: rows {start}..{stop}; expected 0 <= start < stop <= {self.samples}, "
                           "at least 2 rows")
        pick = lambda a: None if a is None else a[start:stop]          # noqa: E731
        return JointLog(f"{self.path}[{start}:{stop}]", self.time_s[start:stop], self.position_rad[start:stop],
                        pick(self.velocity_rad_s), self.velocity_sampling, pick(self.current_a),
                        pick(self.torque_nm), dict(self.columns))


_NATIVE = {
    "position": (("q_meas", "_rad"), ("q", "_rad")),
    "velocity": (("qd_est", "_rad_s"), ("qd", "_rad_s")),
    "current": (("current_meas", "_a"), ("current", "_a")),
    "torque": (("tau_meas", "_nm"), ("tau", "_nm")),
}


def _joint_columns(names: list[str], stem: str, unit: str, path: str) -> tuple | None:
    """``{stem}_j1{unit}, {stem}_j2{unit}, …`` from the header, or None if it has none; a gap in
    the joint numbers is an error naming the missing column."""
    pattern = re.compile(rf"^{re.escape(stem)}_j(\d+){re.escape(unit)}$")
    joints = sorted(int(m.group(1)) for m in map(pattern.match, names) if m)
    if not joints:
        return None
    expected = list(range(1, joints[-1] + 1))
    if joints != expected:
        missing = sorted(set(expected) - set(joints))[0]
        raise LogError(f"{path}: column '{stem}_j{missing}{unit}' missing (the header has "
                       f"{', '.join(f'{stem}_j{j}{unit}' for j in joints)})")
    return tuple(f"{stem}_j{j}{unit}" for j in joints)


def _native_map(names: list[str], path: str) -> ColumnMap:
    """The column map of a native-format header (module docstring)."""
    if "t_s" not in names:
        raise LogError(f"{path}: no time column 't_s' in the header (columns: {', '.join(names[:12])}"
                       f"{', …' if len(names) > 12 else ''}); expected the native format or a column map")
    found, stems = {}, {}
    for what, stem_units in _NATIVE.items():
        for stem, unit in stem_units:
            cols = _joint_columns(names, stem, unit, path)
            if cols is not None:
                found[what], stems[what] = cols, (stem, unit)
                break
    if "position" not in found:
        raise LogError(f"{path}: no position columns 'q_j1_rad', … (or 'q_meas_j1_rad', …) in the header")
    if "current" in found and "torque" in found:
        found.pop("torque")          # currents are what the observer's drive model expects
    if "current" not in found and "torque" not in found:
        raise LogError(f"{path}: neither motor currents 'current_j1_a', … nor joint torques 'tau_j1_nm', … "
                       "in the header")
    n = len(found["position"])
    for what in ("velocity", "current", "torque"):
        if what in found and len(found[what]) != n:
            stem, unit = stems[what]
            k = len(found[what])
            detail = f"'{stem}_j{k + 1}{unit}' missing" if k < n else f"'{found[what][n]}' has no position column"
            raise LogError(f"{path}: {k} {what} columns for {n} position columns ({detail})")
    sampling = "mean" if stems.get("velocity", ("",))[0] == "qd_est" else "point"
    return ColumnMap(name="native", header=True, time="t_s", velocity_sampling=sampling, **found)


def column_map(spec: str | None) -> ColumnMap | None:
    """A column map: None (the native format, read from the header), a built-in name
    (:data:`COLUMN_MAPS`) or a TOML file with a ``[log]`` table (module docstring)."""
    if spec is None:
        return None
    if spec in COLUMN_MAPS:
        return COLUMN_MAPS[spec]
    path = Path(spec)
    if not path.is_file():
        raise LogError(f"column map {spec!r}: neither a built-in map ({', '.join(COLUMN_MAPS)}) nor a file")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise LogError(f"column map {spec}: not valid TOML ({exc})") from None
    if "log" not in table or not isinstance(table["log"], dict):
        raise LogError(f"column map {spec}: no [log] table")
    entries = dict(table["log"])
    allowed = {"header", "delimiter", "time", "position", "velocity", "current", "torque", "velocity_sampling",
               "time_scale_s"}
    unknown = set(entries) - allowed
    if unknown:
        raise LogError(f"column map {spec}: unknown keys {sorted(unknown)}; expected some of {sorted(allowed)}")
    for key in ("position", "velocity", "current", "torque"):
        if key in entries:
            if not isinstance(entries[key], list) or not entries[key]:
                raise LogError(f"column map {spec}: {key} = {entries[key]!r}; expected a list of columns, "
                               "one per joint")
            entries[key] = tuple(entries[key])
    return ColumnMap(name=str(path), header=bool(entries.pop("header", True)), **entries)


def _resolve(col, names: list[str] | None, path: str, what: str) -> int:
    if isinstance(col, bool) or not isinstance(col, (int, str)):
        raise LogError(f"{path}: {what} column {col!r}; expected a 0-based index or a header name")
    if isinstance(col, int):
        if col < 0:
            raise LogError(f"{path}: {what} column {col}; expected a 0-based index >= 0")
        return col
    if names is None:
        raise LogError(f"{path}: {what} column {col!r} is a name, but the map says the file has no header")
    if col not in names:
        raise LogError(f"{path}: column '{col}' ({what}) missing from the header")
    return names.index(col)


def read_log(path, robot=None, columns: ColumnMap | str | None = None) -> JointLog:
    """Read and check one log (module docstring).

    Parameters
    ----------
    path : the CSV file.
    robot : jointguard.sim.robot.Robot, optional
        When given, the log's joint count must be the robot's.
    columns : ColumnMap, a built-in map name, a TOML file, or None for the native format.

    Raises
    ------
    LogError
        One line naming the file, the row (1-based, counting the header) and the column.
    FileNotFoundError
        No such file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log {path}: no such file")
    cmap = column_map(columns) if not isinstance(columns, ColumnMap) else columns
    delimiter = cmap.delimiter if cmap is not None else ","
    with path.open(newline="") as handle:
        rows = [row for row in csv.reader(handle, delimiter=delimiter) if row and any(c.strip() for c in row)]
    if not rows:
        raise LogError(f"{path}: empty log")
    names = None
    first_data_line = 1
    if cmap is None or cmap.header:
        names = [c.strip() for c in rows[0]]
        rows = rows[1:]
        first_data_line = 2
        if cmap is None:
            cmap = _native_map(names, str(path))
    label = str(path)
    n = cmap.n_dof
    if robot is not None and n != robot.n_dof:
        raise LogError(f"{label}: {n} joints in the log; the robot '{robot.name}' has {robot.n_dof}")
    if len(rows) < 2:
        raise LogError(f"{label}: {len(rows)} data row(s); expected at least 2")
    wanted = {"time": [cmap.time]}
    for what in ("position", "velocity", "current", "torque"):
        if getattr(cmap, what) is not None:
            wanted[what] = list(getattr(cmap, what))
    index = {what: [_resolve(c, names, label, what) for c in cols] for what, cols in wanted.items()}
    width = max(i for cols in index.values() for i in cols) + 1
    title = lambda i: names[i] if names is not None and i < len(names) else f"column {i}"   # noqa: E731
    arrays = {what: np.empty((len(rows), len(cols))) for what, cols in index.items()}
    for r, row in enumerate(rows):
        line = r + first_data_line
        if len(row) < width:
            raise LogError(f"{label}: row {line} has {len(row)} columns; expected at least {width} "
                           f"({title(len(row))} missing)")
        for what, cols in index.items():
            target = arrays[what][r]
            for j, c in enumerate(cols):
                text = row[c].strip()
                try:
                    value = float(text)
                except ValueError:
                    value = math.nan
                if not math.isfinite(value):
                    joint = "" if what == "time" else f" of joint {j + 1}"
                    raise LogError(f"{label}: row {line}, {title(c)} ({what}{joint}): {text!r} is not a finite number")
                target[j] = value
    time = arrays["time"][:, 0] * cmap.time_scale_s
    steps = np.diff(time)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        kind = "repeats" if steps[bad[0]] == 0 else "goes back from"
        raise LogError(f"{label}: row {k + first_data_line}, {title(index['time'][0])}: time stamp {time[k]:.9g} s "
                       f"{kind} the previous row's {time[k - 1]:.9g} s; expected strictly increasing time stamps")
    used = {what: [title(c) for c in cols] for what, cols in index.items()}
    return JointLog(str(path), time, arrays["position"], arrays.get("velocity"), cmap.velocity_sampling,
                    arrays.get("current"), arrays.get("torque"), used)


def write_log(path, time_s, position_rad, *, velocity_rad_s=None, current_a=None, torque_nm=None) -> Path:
    """Write a native-format log (module docstring), e.g. a simulated campaign's."""
    time_s = np.asarray(time_s, dtype=float)
    blocks, names = [time_s[:, None]], ["t_s"]
    for stem, unit, values in (("q", "_rad", position_rad), ("qd", "_rad_s", velocity_rad_s),
                               ("current", "_a", current_a), ("tau", "_nm", torque_nm)):
        if values is None:
            continue
        values = np.asarray(values, dtype=float)
        names += [f"{stem}_j{j + 1}{unit}" for j in range(values.shape[1])]
        blocks.append(values)
    path = Path(path)
    np.savetxt(path, np.hstack(blocks), delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    return path
