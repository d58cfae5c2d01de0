"""Bit-exact model of the FPGA top: its register bus and its update path, from the same register map.

Owns :class:`BitExactTop`, the Python-integer reading of ``hdl.top.JointGuardTop``: the bus's
semantics (``write(address, word) -> Status``, ``read(address) -> (Status, word)``) decoded from
the same ``protocol.registers.RegisterMap`` the gateware is generated from, and the update path
(a front-end sample → homing offset → :class:`~jointguard.host_tools.bitexact.BitExactObserver`
→ :class:`~jointguard.host_tools.bitexact_control.BitExactJointControl` → current commands,
flags, reaction, drive enable).  The sensor front end is not modelled: its registers are held
(so that they read back as the gateware's) and each update takes the sample the front end
produced (:meth:`BitExactTop.update`), or a sensor sample and the front end's conversions with
their nominal registers (:meth:`BitExactTop.update_sample`, ``loop_observers.FrontEndCodes``:
the emulator's; there the whole update is one compiled call where the two models run their
compiled steps, ``host_tools.top_kernel``).  Bus requests are applied between updates.  It must
not define a register, a format or an arithmetic step of its own (the map, ``hdl``, and the two
models do).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

from jointguard.hdl.joint_control import ControlConfig
from jointguard.hdl.qformat import POSITION_COUNTS
from jointguard.hdl.top import REFUSAL_STATUS, telemetry_shift
from jointguard.protocol.registers import RegisterMap, Status

from .bitexact import BitExactObserver
from .bitexact_control import BitExactJointControl
from .compiler import ObserverProgram
from .observer_kernel import KernelUnavailable
from .top_kernel import ALL_DONE, NOTHING_DONE, TopKernel

__all__ = ["BitExactTop", "TopOutputs"]

_FRONTEND = ("adc_offset", "adc_gain", "filter_length", "index_mode", "stuck_limit")
_HELD = ("home_offset", "segment_target")


class TopOutputs(NamedTuple):
    """One update's outputs, as the top's ports show them at ``update_done``: current commands
    (CURRENT_A codes), latched flag masks (bit j = joint j), reaction and its level,
    ``drive_enable``, and the engine's residual and gravity codes (program formats).
    (Immutable; a named tuple, which builds in a third of a frozen dataclass's time: one per update.)"""

    current_command: tuple
    contact: int
    collision: int
    reaction: int
    reaction_level: int
    drive_enable: bool
    residual_codes: tuple
    gravity_codes: tuple


class BitExactTop:
    """The top's integer model (module docstring).

    Parameters
    ----------
    program, control : the compiled observer and the controller's constants (as the top's).
    register_map : the map the top was built from.
    compiled : the engine's and the control's models' choice of their compiled steps
        (``BitExactObserver``, ``BitExactJointControl``; default None: where they can be had).
    """

    def __init__(self, program: ObserverProgram, control: ControlConfig, register_map: RegisterMap,
                 compiled: bool | None = None):
        if register_map.n_joints != program.n_dof or control.n != program.n_dof:
            raise ValueError(f"joints: program {program.n_dof}, control {control.n}, map {register_map.n_joints}")
        self.program, self.config, self.map = program, control, register_map
        self.n = program.n_dof
        self.observer = BitExactObserver(program, compiled=compiled)
        self.control = BitExactJointControl(control, compiled=compiled)
        self.held = {(r.name, r.joint): r.reset_code for r in register_map if r.name in _FRONTEND + _HELD}
        self._params = {(p.name, p.joint): p.address for p in program.params}
        self._shift = telemetry_shift(program.word_width)
        self.fault = False
        self.timestamp = 0                  # not modelled (the top's free-running counter)
        n = self.n
        self.sample = {"position": [0] * n, "velocity": [0] * n, "current": [0] * n, "sensor_flags": [0] * n}
        self.cycles = 0
        self._readers: dict = {}            # address -> (register, its value's reader): the routes are static
        self._mask_cache = (None, (0, 0))   # (engine flags, their masks)
        self._home_keys = [("home_offset", j) for j in range(n)]
        half = 1 << (POSITION_COUNTS.width - 1)
        self._wrap = (half, (half << 1) - 1)   # POSITION_COUNTS.wrap's (half range, mask)
        self._no_flags = (0,) * n              # the sample's sensor flags when none are given
        self._fused = None                     # update_sample's TopKernel (built when first wanted)
        self._fuse_failed = False
        self._cycles = program.cycles_per_update()

    # ----------------------------------------------------------------- bus
    def write(self, address: int, word: int) -> Status:
        """A bus write of the 32-bit ``word``; refused writes change nothing."""
        reg = self.map.at(address)
        if reg is None:
            return Status.BAD_ADDRESS
        if not reg.writable:
            return Status.READ_ONLY
        code = reg.code_of(word)
        if not reg.min_code <= code <= reg.max_code:
            return Status.OUT_OF_RANGE
        key = (reg.name, reg.joint)
        if key in self.held:
            self.held[key] = code
        elif reg.group == "observer":
            assert self.observer.write_register(self._params[key], code)
        elif reg.group == "control":
            assert self.control.write_register(self.config.register_address(*key), reg.word_of(code))
        elif reg.name == "clear_flags":
            self.observer.clear()
        elif reg.name == "reaction_reset":
            self.control.reaction_reset()
        elif reg.name == "observer_restart":
            self.observer.restart()
        elif reg.name == "segment_duration":
            target = self.held["segment_target", reg.joint]
            return REFUSAL_STATUS[self.control.push_segment(reg.joint, target, code)]
        else:
            raise AssertionError(f"register {reg.name}: no write route")
        return Status.OK

    def read(self, address: int) -> tuple[Status, int]:
        """A bus read: ``(status, 32-bit word)``; a ``wo`` register reads 0."""
        route = self._route(address)
        if route is None:
            return Status.BAD_ADDRESS, 0
        reg, reader = route
        if reader is None:
            return Status.OK, 0
        return Status.OK, reg.word_of(reader())

    def code_reader(self, address: int):
        """A function of no argument giving the present code of the register at ``address``
        (what :meth:`read` carries in its word; 0 for a ``wo`` register): for a reader that
        reads the same register again and again (the CAN node's PDOs)."""
        route = self._route(address)
        if route is None:
            raise ValueError(f"address 0x{address:X}: no register there")
        return route[1] or (lambda: 0)

    def _route(self, address: int):
        """(register, its value's reader or None if not readable), or None for no register."""
        route = self._readers.get(address)
        if route is None:
            reg = self.map.at(address)
            if reg is None:
                return None
            route = self._readers[address] = (reg, self._reader(reg) if reg.readable else None)
        return route

    def _reader(self, reg):
        """A function of no argument giving ``reg``'s present code: where a register's value
        comes from depends on the register only, so :meth:`read` keeps one per address."""
        key, j = (reg.name, reg.joint), reg.joint
        obs, ctl = self.observer, self.control
        if key in self.held:
            return lambda: self.held[key]
        if reg.group == "observer":
            address = self._params[key]
            return lambda: obs.params[address]
        if reg.group == "control":
            address = self.config.register_address(*key)
            return lambda: ctl.read_register(address)
        if reg.name in self.sample:
            return lambda: self.sample[reg.name][j]
        values = {
            "residual": lambda: obs.residual_codes[j] >> self._shift,
            "gravity": lambda: obs.gravity_codes[j] >> self._shift,
            "current_command": lambda: ctl.current_command[j],
            "segment_status": lambda: ctl.trajectory.status,
            "contact_mask": lambda: self._masks()[0], "collision_mask": lambda: self._masks()[1],
            "reaction": lambda: ctl.reaction, "reaction_level": lambda: ctl.reaction_level,
            "drive_enable": lambda: int(self.drive_enable), "cycles_per_update": lambda: self.cycles,
            "timestamp": lambda: self.timestamp,
        }
        if reg.name in values:
            return values[reg.name]
        if reg.access == "ro":
            code = reg.reset_code                       # the constants: program hash, joints, device id
            return lambda: code
        raise AssertionError(f"register {reg.name}: no read route")

    def _masks(self) -> tuple[int, int]:
        flags = self.observer.flags
        cached = self._mask_cache
        if cached[0] == flags:
            return cached[1]
        contact = sum(((flags >> (2 * i)) & 1) << i for i in range(self.n))
        collision = sum(((flags >> (2 * i + 1)) & 1) << i for i in range(self.n))
        self._mask_cache = (flags, (contact, collision))
        return contact, collision

    @property
    def drive_enable(self) -> bool:
        return self.control.drive_enable(*self._masks(), self.fault)

    # ----------------------------------------------------------------- update
    def update(self, current_codes, position_counts, velocity_codes, sensor_flags=None) -> TopOutputs:
        """One update from a front-end sample: currents (CURRENT_A), encoder positions (counts,
        before the homing offset), velocities (VELOCITY_CPS), sensor flags (4-bit codes); the
        ``fault`` attribute is the fault input's level."""
        held, sample = self.held, self.sample
        # POSITION_COUNTS.wrap (two's complement, signed), as one expression per joint
        half, mask = self._wrap
        homed = sample["position"] = [((int(q) + held[key] + half) & mask) - half
                                      for q, key in zip(position_counts, self._home_keys)]
        current = sample["current"] = [int(c) for c in current_codes]
        velocity = sample["velocity"] = [int(v) for v in velocity_codes]
        sample["sensor_flags"] = [int(f) for f in sensor_flags] if sensor_flags is not None else self._no_flags
        out = self.observer.update(current, homed, velocity)
        contact, collision = self._masks()
        commands = self.control.update(homed, velocity, out.gravity_codes, out.residual_codes, contact, collision,
                                       self.fault)
        return self._outputs(commands, contact, collision, out.residual_codes, out.gravity_codes)

    def update_sample(self, adc_codes, position_counts, velocity_rad_s, front_end) -> TopOutputs:
        """:meth:`update` of a sensor sample (ADC codes, encoder counts, joint velocities in rad/s)
        through ``front_end`` (a ``loop_observers.FrontEndCodes``: the front end's conversions,
        nominal registers; no sensor flags), in one compiled call where it can be had
        (``host_tools.top_kernel``: the engine's and the control's kernels and a C compiler),
        else as ``update(*front_end(...))``: the same outputs and state, bit for bit."""
        fused = self._fused
        observer, control = self.observer, self.control
        if (fused is None or fused.engine is not observer.kernel or fused.control is not control.kernel
                or fused.front_end is not front_end):
            fused = self._fused = self._fuse(front_end)
        if fused is not None:
            held = self.held
            done = fused.run(adc_codes, position_counts, velocity_rad_s, [held[key] for key in self._home_keys],
                             observer.fresh, self.fault, observer.flags)
            if done != NOTHING_DONE:
                now, contact, collision, *codes = fused.outputs()
                n, sample = self.n, self.sample
                current = sample["current"] = codes[:n]
                homed = sample["position"] = codes[n:2 * n]
                velocity = sample["velocity"] = codes[2 * n:]
                sample["sensor_flags"] = self._no_flags
                residual, gravity = observer.commit_kernel_update(now)
                if done == ALL_DONE:
                    commands = control.current_command = fused.control.outputs()
                else:                                  # the control kernel refused: the Python update
                    fused.control.refused += 1
                    commands = control.update_python(homed, velocity, gravity, residual, contact, collision,
                                                     self.fault)
                return self._outputs(commands, contact, collision, residual, gravity)
        current, velocity = front_end(adc_codes, velocity_rad_s)
        return self.update(current, position_counts, velocity)

    def _fuse(self, front_end):
        """The ``TopKernel`` of the engine's and the control's kernels and ``front_end``, or None
        while either model runs without one (or the glue cannot be had here)."""
        engine, control = self.observer.kernel, self.control.kernel
        if engine is None or control is None or self._fuse_failed:
            return None
        try:
            return TopKernel(engine, control, front_end)
        except KernelUnavailable:
            pass
        except (OSError, RuntimeError) as error:  # a build that failed: said, as the models say theirs
            warnings.warn(f"compiled top update unavailable, running the engine and the control one by one: {error}",
                          RuntimeWarning, stacklevel=3)
        self._fuse_failed = True                  # the two kernels one by one, as before
        return None

    def _outputs(self, commands, contact: int, collision: int, residual, gravity) -> TopOutputs:
        """The update's :class:`TopOutputs` from the control's commands, the flag masks and the
        engine's residual and gravity codes."""
        control = self.control
        self.cycles = self._cycles
        return TopOutputs(tuple(commands), contact, collision, control.reaction, control.reaction_level,
                          control.drive_enable(contact, collision, self.fault), residual, gravity)
