"""Bit-exact models of the FPGA's joint control: the trajectory interpolator and the position loop.

Owns Python-integer readings of ``hdl.trajectory.TrajectoryInterpolator`` and
``hdl.joint_control.JointControl``: the same operations, rounding, clamps, refusal order and
reaction state machine, from the same constants (``hdl.joint_control.ControlConfig``) and
formats, so the HDL and these models agree bit for bit (``tests/test_joint_control.py``).  It
must not define a format or a constant of its own: those live with the gateware.

Against the float controller (``sim.controller.JointController`` with law "pd"): the same
τ = g(q) + Kp·e + Kd·ė and the same reactions, except that (1) there is no acceleration
feed-forward M(q_d)·q̈_d (the FPGA has no M(q)), (2) g(q) comes from the observer engine's
program (within ``program.gravity_error_bound_nm``) at the *measured* position, (3) the
reference is the FPGA's own quintic segments, (4) the gains are per count and rounded to their
formats, (5) a reaction holds the position through the trajectory (stop) and needs an explicit
reset, and (6) the admittance reaction is not in hardware.

State and speed.  The state of both models (gains, reactions, the trajectory's joints and
setpoints) lives in one int64 buffer (``host_tools.control_kernel``); the attributes read and
write it (list-like views, properties; a value beyond int64 raises OverflowError).  The code
below is the reference.  Where a C++ compiler is found (``host_tools.cxxrtl.find_compiler``)
and ``JOINTGUARD_NO_JIT`` is not set, :meth:`BitExactJointControl.update` is one call of the
same update compiled as C (``control_kernel``: one library for every configuration, built
once per machine), with the same results bit for bit (``tests/test_control_kernel.py``); an
update the C does not take (inputs that are not n int64 integers, values beyond its bounds)
runs this Python code.  ``benchmarks/bench_joint_control.py`` prints both costs.
"""

from __future__ import annotations

import ctypes
import operator
import warnings
from dataclasses import replace

from jointguard.hdl.joint_control import (INV_KT_FORMAT, KD_FORMAT, KP_FORMAT, KR_FORMAT, LEVEL_COLLISION,
                                          LEVEL_CONTACT, LEVEL_FAULT, LIMIT_REGISTERS, POSITION_ERROR_LIMIT,
                                          REACTION_CUT_TORQUE, REACTION_NONE, REACTION_REFLEX, REACTION_ZERO_G,
                                          TORQUE_NM, ControlConfig, _rnd)
from jointguard.protocol.registers import Status
from jointguard.hdl.trajectory import (_FRAC, ACCEL_PEAK_Q16, REFUSE_ACCELERATION, REFUSE_DURATION,
                                       REFUSE_INHIBITED, REFUSE_JOINT, REFUSE_NONE, REFUSE_POSITION,
                                       REFUSE_QUEUE_FULL, REFUSE_VELOCITY)

from . import control_kernel
from .bitexact import _codes_property, _compiled_step_wanted
from .observer_kernel import Int64Registers, KernelUnavailable

__all__ = ["BitExactTrajectory", "BitExactJointControl"]

_HALF = _FRAC - 1                # _rnd(x, _FRAC)'s first shift
_ONE = 1 << _FRAC


_INT64 = 1 << 63


def _checked(index: int):
    """Setter of word ``index`` of an int64 array: an integer within int64 (OverflowError else;
    ctypes itself would wrap it)."""
    def put(words, value) -> None:
        if not -_INT64 <= value < _INT64:
            raise OverflowError(f"code {value} does not fit int64 (a word of the state buffer)")
        words[index] = value
    return put


def _flag(index: int, doc: str) -> property:
    """Word ``index`` of an int64 array as a bool."""
    def put(words, value) -> None:
        words[index] = 1 if value else 0
    return property(lambda words: bool(words[index]), put, doc=doc)


def _words(buffer, start: int, count: int):
    return (ctypes.c_int64 * count).from_buffer(buffer, 8 * start)


class _Joint(ctypes.c_int64 * len(control_kernel.JOINT_FIELDS)):
    """One joint's trajectory state (``control_kernel.JOINT_FIELDS``): words of the buffer (a
    ctypes array over them; the attributes read its items)."""

    __slots__ = ()


for _index, _name in enumerate(control_kernel.JOINT_FIELDS):
    setattr(_Joint, _name, _flag(_index, f"the segment's {_name}") if _name in ("active", "queued") else
            property(operator.itemgetter(_index), _checked(_index), doc=f"the segment's {_name}"))


def _scalar(name: str, flag: bool = False) -> property:
    """Header word ``name`` of the buffer (``control_kernel.SCALARS``) through ``self._words``."""
    index = control_kernel.SCALARS.index(name)
    if flag:
        def get(self):
            return bool(self._words[index])

        def put(self, value) -> None:
            self._words[index] = 1 if value else 0
    else:
        check = _checked(index)

        def get(self):
            return self._words[index]

        def put(self, value) -> None:
            check(self._words, value)
    return property(get, put, doc=f"{name} (a word of the state buffer)")


_PREV_CONTACT, _PREV_COLLISION, _PREV_FAULT, _REACTION = (
    control_kernel.SCALARS.index(name) for name in ("prev_contact", "prev_collision", "prev_fault", "reaction"))


def _store(words, values: list) -> None:
    """``words[:] = values`` (ctypes int64 array, list of ints of its length), checked at once."""
    if not (-_INT64 <= min(values) and max(values) < _INT64):
        raise OverflowError(f"codes {values} do not fit int64 (words of the state buffer)")
    words[:] = values


class BitExactTrajectory:
    """Integer model of :class:`~jointguard.hdl.trajectory.TrajectoryInterpolator`.

    Parameters
    ----------
    limits : per joint ``JointLimits``; update_hz : integer update rate.
    storage : ``(buffer, layout)`` from ``control_kernel.allocate`` to keep the state in (the
        joint control's); None: a buffer of its own.

    Attributes
    ----------
    joints : per joint the segment state (``hold``, ``start`` ... ``q_length``).
    position, velocity : the last setpoints (SETPOINT_COUNTS, VELOCITY_CPS), list-like.
    status : the last push's ``REFUSE_*`` code.
    """

    def __init__(self, limits, update_hz: int, storage=None):
        self.limits = list(limits)
        n = self.n = len(self.limits)
        buffer, lay = control_kernel.allocate(n) if storage is None else storage
        self._words = _words(buffer, 0, len(control_kernel.SCALARS))
        self.update_hz = int(update_hz)
        at = lay.at["joints"]
        width = len(control_kernel.JOINT_FIELDS)
        self.joints = [_Joint.from_buffer(buffer, 8 * (at + j * width)) for j in range(n)]
        self.status = REFUSE_NONE
        self._position = Int64Registers(buffer, lay.at["position"], n)
        self._velocity = Int64Registers(buffer, lay.at["velocity"], n)
        self._position_words = _words(buffer, lay.at["position"], n)
        self._velocity_words = _words(buffer, lay.at["velocity"], n)

    update_hz = _scalar("update_hz")
    status = _scalar("status")
    position = _codes_property("_position", "The last position setpoints (SETPOINT_COUNTS codes).")
    velocity = _codes_property("_velocity", "The last velocity setpoints (VELOCITY_CPS codes).")

    def check(self, joint: int, target: int, duration: int, inhibit: bool = False) -> int:
        """Refusal reason of a segment (``REFUSE_*``), without queuing it."""
        if not 0 <= joint < self.n:
            return REFUSE_JOINT
        if inhibit:
            return REFUSE_INHIBITED
        st, lim, f = self.joints[joint], self.limits[joint], self.update_hz
        if st.queued:
            return REFUSE_QUEUE_FULL
        if duration == 0:
            return REFUSE_DURATION
        if not lim.position_min <= target <= lim.position_max:
            return REFUSE_POSITION
        origin = st.q_target if st.queued else st.hold
        d_abs = abs(target - origin)
        if d_abs * (15 * f * 256) > (lim.velocity_max * duration) << 3:
            return REFUSE_VELOCITY
        if d_abs * (ACCEL_PEAK_Q16 * f * f) > (lim.acceleration_max * duration * duration) << 16:
            return REFUSE_ACCELERATION
        return REFUSE_NONE

    def push(self, joint: int, target: int, duration: int, inhibit: bool = False) -> int:
        """Offer a segment (the stream port): queue it or refuse it; returns the reason code."""
        joint, target, duration = int(joint), int(target), int(duration)
        if not (0 <= joint < 256 and -(1 << 31) <= target < 1 << 31 and 0 <= duration < 1 << 16):
            raise ValueError(f"segment (joint {joint}, target {target}, duration {duration}) does not fit the layout")
        reason = self.check(joint, target, duration, inhibit)
        self.status = reason
        if reason == REFUSE_NONE:
            st = self.joints[joint]
            st.queued, st.q_target, st.q_length = True, target, duration
        return reason

    def abort(self, hold_positions) -> None:
        for st, q in zip(self.joints, hold_positions):
            st.active = st.queued = False
            st.hold = int(q)

    def step(self, abort: bool = False, hold_positions=None):
        """One update: ``(positions SETPOINT_COUNTS, velocities VELOCITY_CPS)``."""
        if abort:
            self.abort(hold_positions)
        position, velocity = [0] * self.n, [0] * self.n     # copied into the buffer at the end
        for j, st in enumerate(self.joints):
            if not st.active and st.queued:
                st.start, st.delta, st.hold = st.hold, st.q_target - st.hold, st.q_target
                st.length, st.k, st.active, st.queued = st.q_length, 0, True, False
                st.inv = (1 << 32) // st.length
                st.rate = _rnd(_rnd(st.delta * st.inv, 16) * self.update_hz, 8)
            if st.active and st.k + 1 >= st.length:
                st.active, st.k = False, st.length
                position[j], velocity[j] = st.hold << 16, 0
            elif st.active:
                st.k += 1
                s = st.k * st.inv
                # _rnd(x, _FRAC) = ((x >> _HALF) + 1) >> 1, written out (the hot path of a move)
                s3 = ((((((s * s >> _HALF) + 1) >> 1) * s) >> _HALF) + 1) >> 1
                h = ((((6 * s - 15 * _ONE) * s >> _HALF) + 1) >> 1) + 10 * _ONE
                blend = ((h * s3 >> _HALF) + 1) >> 1
                u = ((s * (_ONE - s) >> _HALF) + 1) >> 1
                sq = ((u * u >> _HALF) + 1) >> 1
                vel = (sq << 5) - (sq << 1)
                position[j] = (st.start << 16) + (((st.delta * blend >> 15) + 1) >> 1)
                velocity[j] = ((st.rate * vel >> _HALF) + 1) >> 1
            else:
                position[j], velocity[j] = st.hold << 16, 0
        _store(self._position_words, position)
        _store(self._velocity_words, velocity)
        return position, velocity

    @property
    def moving(self):
        return [st.active for st in self.joints]

    @property
    def pending(self):
        return [st.queued for st in self.joints]


class BitExactJointControl:
    """Integer model of :class:`~jointguard.hdl.joint_control.JointControl`.

    Parameters
    ----------
    config : ``ControlConfig`` (the same object the HDL is built from).
    compiled : True: the compiled update (built now if the kernel cache does not hold it;
        raises ``observer_kernel.KernelUnavailable`` where it cannot be had).  False: the Python
        update.  None (default): the compiled one where a compiler is found and
        ``JOINTGUARD_NO_JIT`` is not set (a build that fails warns and keeps Python).  The
        results are the same.

    Attributes
    ----------
    kp, kd, kr : gain codes per joint (list-like; assigning copies in).
    contact_reaction, collision_reaction, fault_reaction, reaction, reaction_level : codes.
    current_command : the last update's current commands (CURRENT_A codes).
    trajectory : the :class:`BitExactTrajectory` (its state in the same buffer).
    kernel : the ``control_kernel.ControlKernel`` in use, or None (chosen at construction).
    """

    def __init__(self, config: ControlConfig, compiled: bool | None = None):
        self.config = config
        n = self.n = config.n
        storage = self._buffer, lay = control_kernel.allocate(n)
        self._words = _words(self._buffer, 0, len(control_kernel.SCALARS))
        self.trajectory = BitExactTrajectory(config.limits, config.update_hz, storage)
        self._kp, self._kd, self._kr = (Int64Registers(self._buffer, lay.at[name], n) for name in ("kp", "kd", "kr"))
        self._gain_words = tuple(_words(self._buffer, lay.at[name], n) for name in ("kp", "kd", "kr"))
        self.kp, self.kd, self.kr = list(config.kp_init), list(config.kd_init), list(config.kr_init)
        self.contact_reaction, self.collision_reaction = config.reaction_init
        self.fault_reaction = config.fault_reaction_init
        self.reaction = REACTION_NONE
        self.reaction_level = 0
        self.reg_error = False
        self.reg_status = Status.OK
        self._prev = (0, 0, False)
        self._resume = False
        self.current_command = [0] * n
        self.updates = 0
        self.kernel = None
        if compiled or (compiled is None and _compiled_step_wanted()):
            try:
                control_kernel.check_config(config)
                control_kernel.write_config(self._buffer, lay, config)
                self.kernel = control_kernel.ControlKernel(self._buffer, lay, build=True)
                self.update = self.kernel.update_function(self)
            except KernelUnavailable:
                if compiled:
                    raise
            except (OSError, RuntimeError) as error:
                if compiled:
                    raise
                warnings.warn(f"compiled joint control unavailable, running the Python update: {error}",
                              RuntimeWarning, stacklevel=2)

    kp = _codes_property("_kp", "Kp codes per joint (KP_FORMAT).")
    kd = _codes_property("_kd", "Kd codes per joint (KD_FORMAT).")
    kr = _codes_property("_kr", "K_R codes per joint (KR_FORMAT).")
    contact_reaction = _scalar("contact_reaction")
    collision_reaction = _scalar("collision_reaction")
    fault_reaction = _scalar("fault_reaction")
    reaction = _scalar("reaction")
    reaction_level = _scalar("reaction_level")
    updates = _scalar("updates")
    _resume = _scalar("resume", flag=True)

    @property
    def _prev(self):
        """(contact, collision, fault) of the last update."""
        words = self._words
        return words[_PREV_CONTACT], words[_PREV_COLLISION], bool(words[_PREV_FAULT])

    @_prev.setter
    def _prev(self, flags) -> None:
        contact, collision, fault = flags
        if not (-_INT64 <= contact < _INT64 and -_INT64 <= collision < _INT64):
            raise OverflowError(f"flag vectors {contact:#x}, {collision:#x} do not fit int64 "
                                "(words of the state buffer)")
        words = self._words
        words[_PREV_CONTACT], words[_PREV_COLLISION], words[_PREV_FAULT] = contact, collision, 1 if fault else 0

    # ----------------------------------------------------------------- host side
    def write_register(self, address: int, code: int) -> bool:
        """Register write as the HDL's local port (``hdl.joint_control`` module docstring):
        refused (False, ``reg_error``, ``reg_status``) if unknown or out of range."""
        try:
            name, joint = self.config.register_kind(address)
        except ValueError:
            self.reg_error, self.reg_status = True, Status.BAD_ADDRESS
            return False
        low, high = self.config.register_range(name)
        code = int(code) & 0xFFFFFFFF
        if low < 0 and code >> 31:
            code -= 1 << 32
        if not low <= code <= high:
            self.reg_error, self.reg_status = True, Status.OUT_OF_RANGE
            return False
        self.reg_status = Status.OK
        if name in ("kp", "kd", "kr"):
            getattr(self, name)[joint] = code
        elif name in LIMIT_REGISTERS:
            field = {"acceleration_limit": "acceleration_max"}.get(name, name)
            limits = self.trajectory.limits
            limits[joint] = replace(limits[joint], **{field: code})
        else:
            setattr(self, name, code)
        return True

    def read_register(self, address: int) -> int:
        """The code at a local address (ValueError for an unknown one)."""
        name, joint = self.config.register_kind(address)
        if name in ("kp", "kd", "kr"):
            return getattr(self, name)[joint]
        if name in LIMIT_REGISTERS:
            field = {"acceleration_limit": "acceleration_max"}.get(name, name)
            return getattr(self.trajectory.limits[joint], field)
        return getattr(self, name)

    def entering(self, contact: int, collision: int, fault: bool = False):
        """``(reaction, level)`` the next update enters for these flags and fault input (the
        rises since the last update), or None."""
        words = self._words
        rose_contact = bool(contact & ~words[_PREV_CONTACT])
        rose_collision = bool(collision & ~words[_PREV_COLLISION])
        rose_fault = bool(fault) and not words[_PREV_FAULT]
        if rose_fault and self.fault_reaction != REACTION_NONE and self.reaction_level != LEVEL_FAULT:
            return self.fault_reaction, LEVEL_FAULT
        if rose_collision and self.collision_reaction != REACTION_NONE and self.reaction_level < LEVEL_COLLISION:
            return self.collision_reaction, LEVEL_COLLISION
        if rose_contact and self.contact_reaction != REACTION_NONE and self.reaction_level == 0:
            return self.contact_reaction, LEVEL_CONTACT
        return None

    def drive_enable(self, contact: int, collision: int, fault: bool = False) -> bool:
        """The HDL's ``drive_enable`` for the engine's flags and the fault input now: low in the
        "cut-torque" reaction and as soon as a rise would enter it."""
        words = self._words
        if contact == words[_PREV_CONTACT] and collision == words[_PREV_COLLISION] and \
                bool(fault) == words[_PREV_FAULT]:
            return words[_REACTION] != REACTION_CUT_TORQUE          # no rise: nothing to enter
        entering = self.entering(contact, collision, fault)
        return self.reaction != REACTION_CUT_TORQUE and (entering is None or entering[0] != REACTION_CUT_TORQUE)

    def push_segment(self, joint: int, target: int, duration: int) -> int:
        return self.trajectory.push(joint, target, duration, inhibit=self.reaction != REACTION_NONE)

    def reaction_reset(self) -> None:
        self._resume = True

    # ----------------------------------------------------------------- update
    def update(self, position, velocity, gravity, residual, contact: int, collision: int,
               fault: bool = False) -> list[int]:
        """One update from the engine's outputs: positions (counts), velocities (VELOCITY_CPS),
        gravity and residual codes (program formats), latched flag vectors (bit j = joint j),
        the fault input.  Returns the current commands (CURRENT_A codes).

        With a kernel, the model's ``update`` is the compiled one
        (``ControlKernel.update_function``: this Python code where the C does not take an
        update); this method is the Python update."""
        return self.update_python(position, velocity, gravity, residual, contact, collision, fault)

    def update_python(self, position, velocity, gravity, residual, contact: int, collision: int,
                      fault: bool = False) -> list[int]:
        """:meth:`update` by the Python code (the reference of the compiled one)."""
        cfg, n = self.config, self.n
        fault = bool(fault)
        entering = self.entering(contact, collision, fault)
        self._prev = (contact, collision, fault)
        abort = False
        if entering is not None:
            (self.reaction, self.reaction_level), abort, self._resume = entering, True, False
        elif self._resume:
            self.reaction, self.reaction_level, abort, self._resume = REACTION_NONE, 0, True, False
        sp_pos, sp_vel = self.trajectory.step(abort, position)
        tmax, elim = TORQUE_NM.max_int, POSITION_ERROR_LIMIT
        kp, kd, kr = (words[:] for words in self._gain_words)
        reaction = self.reaction
        residual_shift, gravity_shift = control_kernel.loop_shifts(cfg)
        inv_kt, current_limit = cfg.inv_kt, cfg.current_limit
        out = []
        for j in range(n):
            # only the term the reaction uses is formed (the others have no effect)
            g = int(gravity[j])               # align(g, gravity_frac, 20), written out
            g = ((g >> (gravity_shift - 1)) + 1) >> 1 if gravity_shift > 0 else g << -gravity_shift
            if reaction == REACTION_ZERO_G:
                total = g
            elif reaction == REACTION_REFLEX:
                total = g + _rnd(kr[j] * int(residual[j]), residual_shift)
            elif reaction == REACTION_CUT_TORQUE:
                total = 0
            else:
                e = sp_pos[j] - (int(position[j]) << 16)
                e = -elim if e < -elim else (elim if e > elim else e)
                # _rnd(Kp·e, 24) + _rnd(Kd·ė, 20), written out
                total = g + (((kp[j] * e >> 23) + 1) >> 1) + (((kd[j] * (sp_vel[j] - int(velocity[j])) >> 19) + 1) >> 1)
            tau = -tmax if total < -tmax else (tmax if total > tmax else total)
            amps = ((tau * inv_kt[j] >> 36) + 1) >> 1                      # _rnd(τ·inv_kt, 37)
            lim = current_limit[j]
            out.append(-lim if amps < -lim else (lim if amps > lim else amps))
        self.current_command = out
        self.updates += 1
        return out


# formats re-exported for the tests and tools that convert codes
FORMATS = {"kp": KP_FORMAT, "kd": KD_FORMAT, "kr": KR_FORMAT, "inv_kt": INV_KT_FORMAT, "torque": TORQUE_NM}
