"""The daemon's configuration: one TOML file, checked against the node's EDS before anything is sent.

Owns :class:`DaemonConfig` (what ``jointguard daemon --config FILE.toml`` runs with),
:func:`load_config` and :class:`ConfigError`.  The shipped ``daemon/example.toml`` documents
every field.  Values of node objects are given in physical units (the EDS's ``Unit``; raw =
value / ``Factor``, rounded) and checked against the EDS's ``LowLimit``/``HighLimit``: no range
is written here, the EDS (``jointguard protocol export``) is the one source.  A refused value
raises :class:`ConfigError` (a ``ValueError``: exit 2, one line naming the key, the value and
the allowed range).  It must not touch the bus.

Sections
--------
``[bus]`` python-can configuration only (``can.Bus(**bus)``), or ``config_file`` (+``context``)
naming a python-can INI file; ``[node]`` node-ID, EDS, the daemon's own heartbeat node-ID;
``[heartbeat]``; ``[telemetry]``; ``[observer]`` and ``[drive]`` objects of the node by their
EDS name (a number for every joint, or a list of one per joint); ``[motion]``; ``[reactions]``;
``[logs]``; ``[control]`` (the socket).
"""

from __future__ import annotations

import math
import os
import pathlib
import tomllib
from dataclasses import dataclass, field

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from jointguard.can_bus import bus_config
from jointguard.protocol.messages import MODE_CSP
from jointguard.protocol.registers import REACTION_NAMES

__all__ = ["ConfigError", "DaemonConfig", "NodeValue", "ReactionPlan", "load_config", "DAEMON_REACTIONS",
           "BUS_LOG_FORMATS", "default_socket_path"]

#: What the daemon does after the FPGA's immediate reaction (module docstring of ``daemon.reactions``).
DAEMON_REACTIONS = ("none", "hold", "backoff", "admittance")
#: Raw bus log formats (python-can writers by suffix).  BLF is compact but buffers up to 128 KiB
#: blocks in memory: a SIGKILL loses the unflushed tail (``benchmarks/bench_daemon_logs.py``).
BUS_LOG_FORMATS = ("blf", "asc", "log")
_LEVELS = ("contact", "collision")
_SECTIONS = {"bus", "node", "heartbeat", "telemetry", "observer", "drive", "motion", "reactions", "logs", "control"}


class ConfigError(ValueError):
    """A configuration the daemon refuses (one line: key, value, what was expected)."""


@dataclass(frozen=True)
class NodeValue:
    """One object value to write: ``key`` as in the file (``observer.gain_per_s[1]``), the object
    (index, sub-index, EDS name), the physical value, its raw value and unit."""

    key: str
    index: int
    subindex: int
    name: str
    value: float
    raw: int
    unit: str


@dataclass(frozen=True)
class ReactionPlan:
    """A level's reaction: ``fpga`` (the FPGA's immediate one, ``REACTION_NAMES``) and
    ``daemon`` (what follows, :data:`DAEMON_REACTIONS`)."""

    fpga: str
    daemon: str


@dataclass
class DaemonConfig:
    """The checked configuration (module docstring; every field in ``daemon/example.toml``)."""

    path: pathlib.Path
    bus: dict
    node_id: int
    eds_path: pathlib.Path
    od: canopen.ObjectDictionary
    n_joints: int
    master_id: int
    node_heartbeat_ms: int
    node_heartbeat_timeout_ms: int
    daemon_heartbeat_ms: int
    daemon_heartbeat_timeout_ms: int
    sync_period_updates: int
    telemetry_divider: int
    update_hz: float
    node_values: list
    counts_per_rad: list
    velocity_limit_rad_s: list
    acceleration_limit_rad_s2: list
    reactions: dict
    fault_reaction: str
    backoff_rad: float
    admittance_gain: list
    admittance_speed_limit_rad_s: float
    log_dir: pathlib.Path
    bus_log_format: str
    bus_log_max_bytes: int
    mcap: bool
    socket_path: pathlib.Path
    bringup_timeout_s: float = 5.0
    lockstep: bool = False
    extra: dict = field(default_factory=dict)

    @property
    def sync_period_s(self) -> float:
        return self.sync_period_updates / self.update_hz

    @property
    def csp_supported(self) -> bool:
        return _csp_supported(self.od)


def default_socket_path() -> pathlib.Path:
    """``$XDG_RUNTIME_DIR/jointguard.sock`` (else ``/tmp/jointguard-$UID.sock``)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return pathlib.Path(runtime) / "jointguard.sock"
    return pathlib.Path(f"/tmp/jointguard-{os.getuid()}.sock")


def _csp_supported(od) -> bool:
    try:
        var = od[0x6060]
    except KeyError:
        return False
    return var.max is not None and var.min is not None and var.min <= MODE_CSP <= var.max


def _take(table: dict, section: str, key: str, kind, default=None, required: bool = False):
    if key not in table:
        if required:
            raise ConfigError(f"config: [{section}] {key} is missing")
        return default
    value = table[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise ConfigError(f"config: {section}.{key} = {value!r}; expected {names}")
    return value


def _int_in(table, section, key, low, high, default=None, required=False, unit="") -> int:
    value = _take(table, section, key, int, default, required)
    if not low <= value <= high:
        raise ConfigError(f"config: {section}.{key} = {value} out of range; expected {low} .. {high}{' ' + unit if unit else ''}")
    return value


def _per_joint(section: str, key: str, value, n: int) -> list:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [value] * n
    if isinstance(value, list) and len(value) == n and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                           for v in value):
        return list(value)
    raise ConfigError(f"config: {section}.{key} = {value!r}; expected a number or a list of {n} numbers (one per joint)")


def _object_variables(od, name: str):
    """The EDS variables of object ``name`` (an ARRAY's per-joint sub-indices, or a VAR)."""
    for obj in od.values():
        if obj.name != name:
            continue
        if isinstance(obj, ODVariable):
            return [obj]
        if isinstance(obj, (ODArray, ODRecord)):
            return [obj[s] for s in sorted(obj.subindices) if s != 0]
    return None


def _physical_range(var) -> str:
    factor = var.factor or 1
    low, high = var.min * factor, var.max * factor
    fmt = (lambda x: f"{x:g}") if factor != 1 else (lambda x: str(int(x)))
    return f"{fmt(low)} .. {fmt(high)}{' ' + var.unit if var.unit else ''}"


def _node_value(section, key, joint, value, var, eds_name) -> NodeValue:
    label = f"{section}.{key}" + ("" if joint is None else f"[{joint + 1}]")
    if not var.writable:
        raise ConfigError(f"config: {label}: object 0x{var.index:04X} {var.name} of {eds_name} is not writable")
    if var.min is None or var.max is None:
        raise ConfigError(f"config: {label}: object 0x{var.index:04X} {var.name} of {eds_name} has no range")
    factor = var.factor or 1
    if not math.isfinite(value):
        raise ConfigError(f"config: {label} = {value!r}; expected a finite number in {_physical_range(var)}")
    raw = round(value / factor)
    if not var.min <= raw <= var.max:
        raise ConfigError(f"config: {label} = {value:g} out of range; expected {_physical_range(var)} "
                          f"(object 0x{var.index:04X} sub {var.subindex} {var.name} in {eds_name})")
    return NodeValue(label, var.index, var.subindex, var.name, float(value), int(raw), var.unit or "")


def _node_values(section: str, table: dict, od, n: int, eds_name: str) -> list:
    out = []
    for key, value in table.items():
        variables = _object_variables(od, key)
        if variables is None:
            raise ConfigError(f"config: {section}.{key}: no object named {key!r} in {eds_name}")
        if len(variables) == 1 and variables[0].subindex == 0:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"config: {section}.{key} = {value!r}; expected a number")
            out.append(_node_value(section, key, None, value, variables[0], eds_name))
            continue
        values = _per_joint(section, key, value, len(variables))
        out.extend(_node_value(section, key, j, v, var, eds_name) for j, (v, var) in enumerate(zip(values, variables)))
    return out


def _reaction_var(od, name: str, reaction: str, key: str, eds_name: str) -> NodeValue:
    if reaction not in REACTION_NAMES:
        raise ConfigError(f"config: {key} = {reaction!r}; expected one of {', '.join(REACTION_NAMES)}")
    variables = _object_variables(od, name)
    if not variables:
        raise ConfigError(f"config: {key}: no object {name!r} in {eds_name}")
    var = variables[0]
    code = REACTION_NAMES.index(reaction)
    if not (var.min is None or var.min <= code <= var.max):
        raise ConfigError(f"config: {key} = {reaction!r} (code {code}) out of range {var.min} .. {var.max} of {name}")
    return NodeValue(key, var.index, var.subindex, var.name, float(code), code, "")


def _joint_count(od) -> int:
    position = _object_variables(od, "position")
    if not position:
        raise ConfigError("config: the EDS has no 'position' array; expected a jointguard node's EDS "
                          "(jointguard protocol export)")
    return len(position)


def _update_hz(od) -> float:
    period_us = od[0x1006].default
    updates = od[0x3000].default
    if not period_us or not updates:
        raise ConfigError("config: the EDS gives no SYNC period (0x1006, 0x3000); expected a jointguard node's EDS")
    return updates * 1e6 / period_us


def _bus(table: dict, base: pathlib.Path) -> dict:
    if not table:
        raise ConfigError("config: [bus] is missing; expected python-can settings (interface = ..., channel = ...)")
    if "config_file" in table:
        path = base / table["config_file"]
        try:
            return bus_config(config_file=path, context=table.get("context"))
        except ValueError as exc:
            raise ConfigError(f"config: bus.config_file: {exc}") from None
    config = dict(table)
    interface = config.get("interface")
    if not isinstance(interface, str):
        raise ConfigError(f"config: bus.interface = {interface!r}; expected a python-can interface name")
    try:
        checked = bus_config(interface=interface, channel=config.get("channel"),
                             port=config.get("port") if interface == "socketcand" else None)
    except ValueError as exc:
        raise ConfigError(f"config: bus: {exc}") from None
    config = {**checked, **config}         # socketcand: host, port and tcp_tune default to the bus server's
    if "bitrate" in config:
        _int_in(config, "bus", "bitrate", 10_000, 1_000_000, unit="bit/s")
    return config


def load_config(path) -> DaemonConfig:
    """Read and check ``path`` (module docstring).  Raises :class:`ConfigError`."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"config: {path}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {path}: not valid TOML: {exc}") from None
    unknown = set(data) - _SECTIONS
    if unknown:
        raise ConfigError(f"config: unknown section [{sorted(unknown)[0]}]; expected some of {', '.join(sorted(_SECTIONS))}")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ConfigError(f"config: {name} = {table!r}; expected a [{name}] table")
    base = path.parent
    bus = _bus(data.get("bus", {}), base)

    node = data.get("node", {})
    eds_text = _take(node, "node", "eds", str, required=True)
    eds_path = (base / eds_text) if not pathlib.Path(eds_text).is_absolute() else pathlib.Path(eds_text)
    if not eds_path.is_file():
        raise ConfigError(f"config: node.eds = {eds_text!r}: no such file; expected the node's EDS "
                          "(jointguard protocol export --robot R --out DIR)")
    try:
        od = canopen.import_od(str(eds_path))
    except Exception as exc:                       # the EDS parser raises many kinds
        raise ConfigError(f"config: node.eds = {eds_text!r}: not a readable EDS: {exc}") from None
    eds_name = eds_path.name
    n = _joint_count(od)
    node_id = _int_in(node, "node", "id", 1, 127, required=True)
    master_id = _int_in(node, "node", "master_id", 1, 127, default=127)
    if master_id == node_id:
        raise ConfigError(f"config: node.master_id = {master_id} is the node's own id; expected another 1 .. 127")

    hb = data.get("heartbeat", {})
    hb_var = od[0x1017]
    node_hb = _int_in(hb, "heartbeat", "node_period_ms", max(1, hb_var.min), hb_var.max, default=100, unit="ms")
    node_timeout = _int_in(hb, "heartbeat", "node_timeout_ms", node_hb + 1, 60_000, default=3 * node_hb, unit="ms")
    daemon_hb = _int_in(hb, "heartbeat", "daemon_period_ms", 1, 10_000, default=100, unit="ms")
    consumer = od[0x1016][1]
    timeout_max = min(0xFFFF, consumer.max & 0xFFFF)
    daemon_timeout = _int_in(hb, "heartbeat", "daemon_timeout_ms", daemon_hb + 1, timeout_max,
                             default=min(timeout_max, 5 * daemon_hb), unit="ms")
    if (master_id << 16 | daemon_timeout) > consumer.max:
        raise ConfigError(f"config: node.master_id = {master_id} does not fit object 0x1016 "
                          f"(maximum 0x{consumer.max:X} in {eds_name})")

    tele = data.get("telemetry", {})
    sync_var = od[0x3000]
    sync_period = _int_in(tele, "telemetry", "sync_period_updates", sync_var.min, sync_var.max,
                          default=sync_var.default, unit="updates")
    tpdo_type = od[0x1801][2]
    divider = _int_in(tele, "telemetry", "divider", tpdo_type.min or 1, tpdo_type.max or 1, default=1, unit="SYNCs")
    if divider & (divider - 1):
        raise ConfigError(f"config: telemetry.divider = {divider}; expected a power of two 1 .. {tpdo_type.max}")
    lockstep = _take(tele, "telemetry", "lockstep", bool, default=False)

    values = _node_values("observer", data.get("observer", {}), od, n, eds_name)
    values += _node_values("drive", data.get("drive", {}), od, n, eds_name)

    motion = data.get("motion", {})
    counts = _per_joint("motion", "counts_per_rad", _take(motion, "motion", "counts_per_rad", (int, float, list),
                                                           required=True), n)
    vel = _per_joint("motion", "velocity_limit_rad_s", _take(motion, "motion", "velocity_limit_rad_s",
                                                              (int, float, list), default=1.0), n)
    acc = _per_joint("motion", "acceleration_limit_rad_s2", _take(motion, "motion", "acceleration_limit_rad_s2",
                                                                   (int, float, list), default=2.0), n)
    for key, vals in (("counts_per_rad", counts), ("velocity_limit_rad_s", vel), ("acceleration_limit_rad_s2", acc)):
        for j, v in enumerate(vals):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"config: motion.{key}[{j + 1}] = {v!r}; expected a positive number")

    react = data.get("reactions", {})
    reactions = {}
    for level in _LEVELS:
        table = _take(react, "reactions", level, dict, default={"fpga": "stop" if level == "collision" else "none",
                                                                 "daemon": "hold" if level == "collision" else "none"})
        fpga = table.get("fpga", "none")
        daemon = table.get("daemon", "none")
        values.append(_reaction_var(od, f"{level}_reaction", fpga, f"reactions.{level}.fpga", eds_name))
        if daemon not in DAEMON_REACTIONS:
            raise ConfigError(f"config: reactions.{level}.daemon = {daemon!r}; expected one of {', '.join(DAEMON_REACTIONS)}")
        if daemon == "admittance" and not _csp_supported(od):
            raise ConfigError(f"config: reactions.{level}.daemon = 'admittance' needs cyclic synchronous position "
                              f"(mode 8), which {eds_name} does not offer (0x6060)")
        reactions[level] = ReactionPlan(fpga, daemon)
    fault = _take(react, "reactions", "fault", str, default="stop")
    values.append(_reaction_var(od, "fault_reaction", fault, "reactions.fault", eds_name))
    backoff = _take(react, "reactions", "backoff_rad", (int, float), default=0.05)
    if not (math.isfinite(backoff) and 0 <= backoff <= math.pi):
        raise ConfigError(f"config: reactions.backoff_rad = {backoff!r} out of range; expected 0 .. {math.pi:.4f} rad")
    adm = _per_joint("reactions", "admittance_gain", _take(react, "reactions", "admittance_gain", (int, float, list),
                                                            default=0.05), n)
    adm_limit = _take(react, "reactions", "admittance_speed_limit_rad_s", (int, float), default=0.5)
    if not (math.isfinite(adm_limit) and adm_limit > 0):
        raise ConfigError(f"config: reactions.admittance_speed_limit_rad_s = {adm_limit!r}; expected a positive number")

    logs = data.get("logs", {})
    log_dir = pathlib.Path(_take(logs, "logs", "dir", str, default="logs"))
    log_dir = log_dir if log_dir.is_absolute() else base / log_dir
    fmt = _take(logs, "logs", "bus_format", str, default="blf")
    if fmt not in BUS_LOG_FORMATS:
        raise ConfigError(f"config: logs.bus_format = {fmt!r}; expected one of {', '.join(BUS_LOG_FORMATS)}")
    max_bytes = _int_in(logs, "logs", "bus_max_bytes", 64 * 1024, 1 << 40, default=64 * 1024 * 1024, unit="bytes")
    mcap = _take(logs, "logs", "mcap", bool, default=True)

    control = data.get("control", {})
    sock = _take(control, "control", "socket", str, default="")
    socket_path = pathlib.Path(sock) if sock else default_socket_path()
    bringup_timeout = _take(control, "control", "bringup_timeout_s", (int, float), default=5.0)
    if not (math.isfinite(bringup_timeout) and 0.1 <= bringup_timeout <= 600):
        raise ConfigError(f"config: control.bringup_timeout_s = {bringup_timeout!r} out of range; expected 0.1 .. 600 s")

    return DaemonConfig(
        path=path, bus=bus, node_id=node_id, eds_path=eds_path, od=od, n_joints=n, master_id=master_id,
        node_heartbeat_ms=node_hb, node_heartbeat_timeout_ms=node_timeout, daemon_heartbeat_ms=daemon_hb,
        daemon_heartbeat_timeout_ms=daemon_timeout, sync_period_updates=sync_period, telemetry_divider=divider,
        update_hz=_update_hz(od), node_values=values, counts_per_rad=[float(c) for c in counts],
        velocity_limit_rad_s=[float(v) for v in vel], acceleration_limit_rad_s2=[float(a) for a in acc],
        reactions=reactions, fault_reaction=fault, backoff_rad=float(backoff), admittance_gain=[float(a) for a in adm],
        admittance_speed_limit_rad_s=float(adm_limit), log_dir=log_dir, bus_log_format=fmt,
        bus_log_max_bytes=max_bytes, mcap=mcap, socket_path=socket_path, bringup_timeout_s=float(bringup_timeout),
        lockstep=lockstep)
