"""The FPGA's joint controller in the closed loop (bit-exact model), behind the float controller's API.

Owns :class:`FpgaJointController`: the interface of ``sim.controller.JointController``
(``trigger``, ``command_a``) running ``host_tools.bitexact_control.BitExactJointControl`` on the
codes the FPGA would see — positions in counts, velocities in ``VELOCITY_CPS``, and g(q), the
residual and the latched flags of the bit-exact observer (``host_tools.loop_observers``) when it
is attached — with the reference given as quintic segments (:func:`segments_from_quintic`).
It must not change the controller's arithmetic, and it does not touch ``sim/``.

Use: ``host_tools.runs.fpga_controller`` (a ``make_controller`` for ``sim.closed_loop.simulate``)
builds it with ``FpgaJointController.for_loop(loop, observer)``.
"""

from __future__ import annotations


import numpy as np

from jointguard.hdl.qformat import CURRENT_A, VELOCITY_CPS

from .bitexact_control import BitExactJointControl
from .fpga import CONTROL_BANDWIDTH_HZ, control_config_for

__all__ = ["FpgaJointController", "segments_from_quintic"]


def segments_from_quintic(robot, quintic, update_hz: int) -> dict:
    """{update index: [(joint, target counts, N updates)]} reproducing a rest-to-rest
    ``sim.trajectory.Quintic`` (offered before the update after its start, so that the FPGA's
    k = 1 falls on t = t0 + 1/f)."""
    n_updates = max(1, round(quintic.duration_s * update_hz))
    first = round(quintic.t0_s * update_hz) + 1
    return {first: [(j, target, n_updates) for j, target in enumerate(robot.to_counts(quintic.goal))]}


class FpgaJointController:
    """Bit-exact FPGA controller with ``sim.controller.JointController``'s interface.

    Parameters
    ----------
    robot, program : the robot and its compiled observer program (``gravity=True``).
    period_s : the update period; q0 : start pose (rad): the hold position before any segment.
    segments : {update index: [(joint, target counts, N)]} offered before those updates.
    observer : optional ``FixedPointLoopObserver``: g(q), residual and flags are then the
        bit-exact engine's; without it g(q) is computed by a private bit-exact engine and the
        collision flag comes from :meth:`trigger`.
    reaction : "none", "stop", "zero-g" or "reflex" (the collision level; contact: none).
    bandwidth_hz, reflex_gain : gains as ``sim.controller`` (critically damped on diag M(q0)).
    """

    def __init__(self, robot, dynamics, program, period_s: float, q0, segments=None, observer=None,
                 reaction: str = "zero-g", bandwidth_hz: float = CONTROL_BANDWIDTH_HZ, reflex_gain: float = 1.0):
        self.robot, self.program = robot, program
        self.update_hz = round(1.0 / period_s)
        self.config = control_config_for(robot, program, dynamics, q0, bandwidth_hz=bandwidth_hz,
                                         reflex_gain=reflex_gain,
                                         collision_reaction=reaction if reaction != "admittance" else "stop")
        self.model = BitExactJointControl(self.config)
        self.model.trajectory.abort(robot.to_counts(q0))
        self.segments = dict(segments or {})
        self.observer = observer
        if observer is None:
            from .bitexact import BitExactObserver
            self._gravity_engine = BitExactObserver(program)
        self._collision = 0
        self.reacting = False
        self.reacted_at_s = None
        self.refusals = []
        self.k = 0

    @classmethod
    def for_loop(cls, loop, observer=None, **kw) -> "FpgaJointController":
        """For a ``sim.closed_loop.ClosedLoop`` whose reference is a ``Quintic``."""
        if observer is not None:
            program = observer.program
        else:
            from .compiler import compile_observer
            program = compile_observer(loop.robot, loop.settings.observer_config, dynamics=loop.dynamics)
        segments = segments_from_quintic(loop.robot, loop.scenario.reference, round(1.0 / loop.period))
        return cls(loop.robot, loop.dynamics, program, loop.period, loop.scenario.q0, segments, observer,
                   reaction=loop.settings.reaction, **kw)

    def trigger(self, t_s: float, q_meas) -> None:
        """The loop saw the stop (a latched collision): raise the collision flag input."""
        self._collision = (1 << self.robot.n_dof) - 1
        if not self.reacting:
            self.reacting, self.reacted_at_s = True, t_s

    def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s) -> np.ndarray:
        """Current commands (A) of this update; ``reference_now`` is not used (the FPGA follows
        its segments)."""
        n = self.robot.n_dof
        for seg in self.segments.get(self.k, ()):
            reason = self.model.push_segment(*seg)
            if reason:
                self.refusals.append((self.k, seg, reason))
        counts = self.robot.to_counts(q_meas)
        velocity = [VELOCITY_CPS.to_int(float(v), saturate=True) for v in self.robot.to_counts_per_s(qd_est)]
        if self.observer is not None:
            engine = self.observer.engine_state
            gravity, residual = engine.gravity_codes, engine.residual_codes
            flags = engine.flags
            contact = sum(((flags >> (2 * i)) & 1) << i for i in range(n))
            collision = sum(((flags >> (2 * i + 1)) & 1) << i for i in range(n)) | self._collision
        else:
            out = self._gravity_engine.update([0] * n, counts, [0] * n)
            gravity = out.gravity_codes
            residual = [self.program.residual_format.to_int(float(r), saturate=True) for r in residual_nm]
            contact, collision = 0, self._collision
        codes = self.model.update(counts, velocity, gravity, residual, contact, collision)
        self.k += 1
        return np.array(codes, dtype=float) * CURRENT_A.lsb
