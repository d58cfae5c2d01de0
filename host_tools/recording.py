"""Recorded closed-loop runs with the bit-exact FPGA controller, as streams the HDL replays.

Owns :func:`record_closed_loop` (a run as ``host_tools.runs`` makes it, every update's engine
inputs, controller inputs, segments, reaction resets and the models' commands recorded by
delegating wrappers around the bit-exact models) and :class:`ControlRecording` (that stream, as
``host_tools.control_sim.ControlStep``).  It must not change the models or the loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jointguard.hdl.joint_control import ControlConfig

from .control_sim import ControlStep
from .program import ObserverProgram

__all__ = ["ControlRecording", "record_closed_loop"]


@dataclass
class ControlRecording:
    """A closed-loop run with the bit-exact FPGA controller, as the stream the HDL replays.

    Arrays ``(updates, n)``: ``current``, ``position``, ``velocity`` (engine input codes),
    ``control_position``, ``control_velocity`` (the controller model's inputs), ``command``
    (the model's current commands, CURRENT_A codes); ``reaction`` (updates,) the model's reaction
    after each update; ``segments`` [(update, joint, target, N)] offered before the update's
    command, ``statuses`` the model's answer to each; ``reaction_resets`` [update];
    ``hold_counts`` the controller's start pose; ``program``, ``config``; ``summary`` of the run.
    """

    program: ObserverProgram
    config: ControlConfig
    hold_counts: tuple
    current: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    control_position: np.ndarray
    control_velocity: np.ndarray
    command: np.ndarray
    reaction: np.ndarray
    segments: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    reaction_resets: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    @property
    def updates(self) -> int:
        return len(self.command)

    def steps(self, start: int = 0, stop: int | None = None):
        """:class:`ControlStep` of updates ``start``..``stop`` (lazily; a window not starting at 0
        restarts the engine and starts the controller afresh, so compare from 0)."""
        stop = self.updates if stop is None else stop
        by_update: dict = {}
        for k, joint, target, duration in self.segments:
            by_update.setdefault(k, []).append((joint, target, duration))
        resets = set(self.reaction_resets)
        for k in range(start, stop):
            yield ControlStep(tuple(self.current[k]), tuple(self.position[k]), tuple(self.velocity[k]),
                              segments=tuple(by_update.get(k, ())), control_position=tuple(self.control_position[k]),
                              control_velocity=tuple(self.control_velocity[k]), reaction_reset=k in resets,
                              restart=k == start)


class _RecordingEngine:
    """The bit-exact engine with its inputs recorded (delegates everything else)."""

    def __init__(self, model, rec):
        self._model, self._rec = model, rec

    def __getattr__(self, name):
        return getattr(self._model, name)

    def update(self, currents, counts, velocities):
        self._rec["current"].append([int(c) for c in currents])
        self._rec["position"].append([int(c) for c in counts])
        self._rec["velocity"].append([int(v) for v in velocities])
        return self._model.update(currents, counts, velocities)


class _RecordingControl:
    """The bit-exact controller with its segments, inputs and commands recorded, and the
    operator's reset (and return move) scheduled (delegates everything else)."""

    def __init__(self, model, controller, rec, update_hz, reset_after_s, return_after_s, return_duration_s, hold):
        self._model, self._controller, self._rec = model, controller, rec
        self._update_hz, self._hold = update_hz, hold
        self._reset_after_s, self._return_after_s, self._return_duration_s = reset_after_s, return_after_s,             return_duration_s
        self.segments, self.statuses, self.resets = [], [], []
        self._reset_at = None

    def __getattr__(self, name):
        return getattr(self._model, name)

    def push_segment(self, joint, target, duration):
        reason = self._model.push_segment(joint, target, duration)
        self.segments.append((len(self._rec["current"]) - 1, int(joint), int(target), int(duration)))
        self.statuses.append(reason)
        return reason

    def update(self, position, velocity, gravity, residual, contact, collision):
        model, rec = self._model, self._rec
        k = len(rec["current"]) - 1
        if self._reset_at is None and self._reset_after_s is not None and model.reaction != 0:
            self._reset_at = k + round(self._reset_after_s * self._update_hz)
        if k == self._reset_at:
            # the reset arrives before this update: as a CPU write between updates
            model.reaction_reset()
            self.resets.append(k)
            if self._return_after_s is not None:
                return_at = k + round(self._return_after_s * self._update_hz)
                n_updates = round(self._return_duration_s * self._update_hz)
                # pushed by command_a of that update, before this method is called
                self._controller.segments.setdefault(return_at, [])
                self._controller.segments[return_at] += [(j, q, n_updates) for j, q in enumerate(self._hold)]
        rec["control_position"].append([int(c) for c in position])
        rec["control_velocity"].append([int(v) for v in velocity])
        codes = model.update(position, velocity, gravity, residual, contact, collision)
        rec["command"].append(list(codes))
        rec["reaction"].append(model.reaction)
        return codes


def record_closed_loop(settings, *, reset_after_s: float | None = None, return_after_s: float | None = None,
                       return_duration_s: float = 3.0) -> ControlRecording:
    """Run ``settings`` (``observer="fixed"``) as ``host_tools.runs.simulate_run`` does, with the
    bit-exact FPGA controller, and record every update's inputs and the model's commands.

    ``reset_after_s``: ``reaction_reset`` that long after the reaction began (the operator's
    release); ``return_after_s``: that long after the reset, a segment per joint back to the
    start pose over ``return_duration_s`` (tracking resumed after the reaction).
    """
    from jointguard.sim.closed_loop import ClosedLoop, run_loop

    from .runs import fixed_point_observer, fpga_controller

    if settings.observer != "fixed":
        raise ValueError(f"observer '{settings.observer}': the recording needs the bit-exact observer ('fixed')")
    loop = ClosedLoop(settings)
    observer = fixed_point_observer(loop)
    chosen = fpga_controller(loop, observer)
    if chosen is None:
        raise ValueError(f"scenario '{settings.scenario}' with reaction '{settings.reaction}' does not run the FPGA "
                         "controller (a quintic move and a reaction the FPGA implements are needed)")
    controller = chosen[0]
    loop.set_controller(*chosen)
    hold = tuple(st.hold for st in controller.model.trajectory.joints)
    rec = {key: [] for key in ("current", "position", "velocity", "control_position", "control_velocity", "command",
                               "reaction")}
    observer.model = observer.engine_state = _RecordingEngine(observer.model, rec)
    control = controller.model = _RecordingControl(controller.model, controller, rec, round(1.0 / loop.period),
                                                   reset_after_s, return_after_s, return_duration_s, hold)
    run_loop(loop, observer)
    n = settings.robot.n_dof
    arrays = {key: np.array(value, dtype=np.int64).reshape(-1, n) for key, value in rec.items() if key != "reaction"}
    return ControlRecording(program=observer.program, config=controller.config, hold_counts=hold,
                            reaction=np.array(rec["reaction"], dtype=np.int64), segments=control.segments,
                            statuses=control.statuses, reaction_resets=control.resets, summary=loop.result().summary,
                            **arrays)
