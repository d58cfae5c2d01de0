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
"""

from __future__ import annotations

from dataclasses import replace

from jointguard.hdl.joint_control import (INV_KT_FORMAT, KD_FORMAT, KP_FORMAT, KR_FORMAT, LEVEL_COLLISION,
                                          LEVEL_CONTACT, LEVEL_FAULT, LIMIT_REGISTERS, POSITION_ERROR_LIMIT,
                                          REACTION_CUT_TORQUE, REACTION_NONE, REACTION_REFLEX, REACTION_ZERO_G,
                                          TORQUE_NM, ControlConfig, _rnd)
from jointguard.protocol.registers import Status
from jointguard.hdl.trajectory import (ACCEL_PEAK_Q16, REFUSE_ACCELERATION, REFUSE_DURATION, REFUSE_INHIBITED,
                                       REFUSE_JOINT, REFUSE_NONE, REFUSE_POSITION, REFUSE_QUEUE_FULL,
                                       REFUSE_VELOCITY)

__all__ = ["BitExactTrajectory", "BitExactJointControl"]

_FRAC = 32
_HALF = _FRAC - 1                # _rnd(x, _FRAC)'s first shift
_ONE = 1 << _FRAC


class _Joint:
    __slots__ = ("hold", "start", "delta", "inv", "rate", "length", "k", "active", "queued", "q_target", "q_length")

    def __init__(self):
        self.hold = self.start = self.delta = self.inv = self.rate = self.length = self.k = 0
        self.active = self.queued = False
        self.q_target = self.q_length = 0


class BitExactTrajectory:
    """Integer model of :class:`~jointguard.hdl.trajectory.TrajectoryInterpolator`.

    Parameters
    ----------
    limits : per joint ``JointLimits``; update_hz : integer update rate.
    """

    def __init__(self, limits, update_hz: int):
        self.limits = list(limits)
        self.update_hz = int(update_hz)
        self.n = len(self.limits)
        self.joints = [_Joint() for _ in range(self.n)]
        self.status = REFUSE_NONE
        self.position = [0] * self.n
        self.velocity = [0] * self.n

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
        for j, st in enumerate(self.joints):
            if not st.active and st.queued:
                st.start, st.delta, st.hold = st.hold, st.q_target - st.hold, st.q_target
                st.length, st.k, st.active, st.queued = st.q_length, 0, True, False
                st.inv = (1 << 32) // st.length
                st.rate = _rnd(_rnd(st.delta * st.inv, 16) * self.update_hz, 8)
            if st.active and st.k + 1 >= st.length:
                st.active, st.k = False, st.length
                self.position[j], self.velocity[j] = st.hold << 16, 0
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
                self.position[j] = (st.start << 16) + (((st.delta * blend >> 15) + 1) >> 1)
                self.velocity[j] = ((st.rate * vel >> _HALF) + 1) >> 1
            else:
                self.position[j], self.velocity[j] = st.hold << 16, 0
        return list(self.position), list(self.velocity)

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
    """

    def __init__(self, config: ControlConfig):
        self.config = config
        n = self.n = config.n
        self.trajectory = BitExactTrajectory(config.limits, config.update_hz)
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
        rose_contact = bool(contact & ~self._prev[0])
        rose_collision = bool(collision & ~self._prev[1])
        rose_fault = bool(fault) and not self._prev[2]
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
        the fault input.  Returns the current commands (CURRENT_A codes)."""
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
        reaction, kp, kd, kr = self.reaction, self.kp, self.kd, self.kr
        residual_shift, gravity_shift = 16 + cfg.residual_frac - 20, cfg.gravity_frac - 20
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
