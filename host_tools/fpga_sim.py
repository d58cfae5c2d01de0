"""The whole FPGA (``hdl.fpga.JointGuardFpga``: top + CAN node) on CXXRTL, frame by frame and update by update.

Owns :class:`HdlFpga`, the gateware behind the interface the emulator gives the bit-exact
models (``host_tools.bitexact_node.BitExactNode`` over ``host_tools.bitexact_top.BitExactTop``):
frames in (:meth:`HdlFpga.receive`), frames out (:meth:`HdlFpga.take`), one update per call
(:meth:`HdlFpga.update`) with the update's outputs.  Every clock of the whole design is
simulated (``host_tools.cxxrtl``: the port protocol below runs as port sequences, one call into
the compiled model per frame or update).  It must not model the gateware nor interpret a frame.

Boundaries (what is not the gateware's own doing)
-------------------------------------------------
- The sample: the sensor pins are not simulated (ADC data and encoder inputs held at 0); at the
  clock after each front-end sample (``samples.valid``) the top's sample registers (the engine's
  current, homed position, velocity and the sensor flags, which the engine, the controller, the
  register bus and the node read) are overwritten with the emulator's sample — the bit-exact
  models' inputs, so that both FPGAs see the same numbers.  The front end's own
  conversion and decoding run on the idle pins and are not observed.
- Power-on: the board's ``reaction_reset`` write (the node owns the register bus) is the
  controller's ``resume`` register set before the first update, what that write does.
- Time: the update is the front end's, every ``clock_hz / update_hz`` clocks (the first one
  period after reset); :meth:`update` runs the clock to the next sample and then to
  ``update_done``.  A received frame is handed to the node's ``rx`` stream and the clock runs
  until the node is idle again (its answers sent), at most up to the clock before the next
  sample: its answers then come with that update.  The node's millisecond timers count these
  clocks as the hardware does.

Internal objects are reached by their CXXRTL names (:data:`_NAMES`).
"""

from __future__ import annotations

import logging
import time

from amaranth.hdl import Const

from jointguard.hdl.can_node import CanFrame
from jointguard.hdl.qformat import POSITION_COUNTS

from .cxxrtl import CxxrtlSimulator

__all__ = ["HdlFpga", "FpgaOutputs"]

log = logging.getLogger("jointguard.emulator")

#: CXXRTL names of the internal objects used (``{j}``: the joint).
_NAMES = {
    "samples_valid": "top samples_valid", "update_done": "top update_done", "tick": "top frontend tick",
    "current": "top engine_current__{j}", "position": "top position__{j}", "velocity": "top velocity__{j}",
    "flags": "top sample_flags__{j}", "home_offset": "top home_offset{j}", "residual": "top residual__{j}",
    "contact": "top contact", "collision": "top collision", "reaction": "top reaction",
    "reaction_level": "top reaction_level", "resume": "top control resume",
    "setpoint": "top control position_setpoint__{j}", "collision_reaction": "top control collision_reaction",
    "sync_period_updates": "node sync_period_updates", "error_register": "node error_register",
    "node_state": "node node_state", "rx_level": "node rx_fifo level",
}
_TAIL_CYCLES = 32        # clocks per look at the node after a frame


class FpgaOutputs:
    """One update's outputs, as ``host_tools.bitexact_top.TopOutputs`` names them."""

    __slots__ = ("current_command", "residual_codes", "contact", "collision", "reaction", "reaction_level",
                 "drive_enable")

    def __init__(self, **values):
        for key, value in values.items():
            setattr(self, key, value)


class HdlFpga:
    """The whole FPGA of ``device`` (``host_tools.protocol_export.RobotDevice``) on CXXRTL.

    Attributes
    ----------
    node_id, cycles_per_update, clock_hz
    outbox : frames the node sent, ``(can_id, bytes)`` (``take()`` empties it).
    sim : the :class:`~jointguard.host_tools.cxxrtl.CxxrtlSimulator`.
    cycles_per_s : simulated clocks per wall second, measured at start.
    """

    def __init__(self, device, *, cache_dir=None):
        self.device = device
        self.node_id = device.profile.node_id
        self.clock_hz = device.design.clock_hz
        self.cycles_per_update = self.clock_hz // device.profile.update_hz
        dut = self.dut = device.fpga()
        n = self.n = device.program.n_dof
        self.outbox: list = []

        def compiling(key):
            log.info("--fpga hdl: compiling the whole FPGA with CXXRTL (model %s…; several minutes the first "
                     "time, then cached)", key[:12])
        sim = self.sim = CxxrtlSimulator(dut, cache_dir=cache_dir, on_compile=compiling)
        names = {key: [name.format(j=j) for j in range(n)] if "{j}" in name else name for key, name in _NAMES.items()}
        period = self.cycles_per_update
        limit = 2 * period + 16

        def sink(seq):
            seq.capture(dut.can_tx.valid, dut.can_tx.payload)

        # to the clock after the next sample: the sample registers hold the front end's sample
        seq = self._to_sample = sim.sequence()
        sink(seq)
        seq.until(names["samples_valid"], limit, capture=True)
        self._home = [seq.get(name, signed=True) for name in names["home_offset"]]
        # the emulator's sample in the registers, then to the end of the update
        seq = self._finish = sim.sequence()
        sink(seq)
        for key in ("current", "position", "velocity", "flags"):
            for name in names[key]:
                seq.set(name)
        seq.until(names["update_done"], limit, capture=True)
        self._outputs = {
            "current_command": [seq.get(dut.current_command[j]) for j in range(n)],
            "residual": [seq.get(name) for name in names["residual"]],
            **{key: seq.get(names[key]) for key in ("contact", "collision", "reaction", "reaction_level")},
            "drive_enable": seq.get(dut.drive_enable)}
        self._setpoint_width = sim._model.objects(names["setpoint"][0])[0][0].width
        self.residual_width = sim._model.objects(names["residual"][0])[0][0].width
        # a frame into the node
        seq = self._rx = sim.sequence()
        sink(seq)
        seq.set(dut.can_rx.payload)
        seq.set(dut.can_rx.valid, 1)
        seq.until(dut.can_rx.ready, limit, capture=True)
        seq.set(dut.can_rx.valid, 0)
        # a look at the node: some clocks, then whether it is idle
        seq = self._look = sim.sequence()
        sink(seq)
        seq.tick(_TAIL_CYCLES, capture=True)
        self._look_state = (seq.get(names["node_state"]), seq.get(names["rx_level"]), seq.get(dut.can_tx.valid),
                            seq.get(names["tick"]))
        seq = self._state = sim.sequence()
        self._state_slots = {key: seq.get(names[key]) for key in ("sync_period_updates", "error_register",
                                                                  "collision_reaction")}
        self._state_slots["setpoint"] = [seq.get(name) for name in names["setpoint"]]
        seq = self._resume = sim.sequence()
        seq.set(names["resume"], 1)
        # power-on: pins idle, the node boots (its boot-up heartbeat); the node's idle state is
        # the one it rests in then
        start = sim.sequence()
        for j in range(n):
            start.set(dut.encoder[j].a, 0)
            start.set(dut.encoder[j].b, 0)
            start.set(dut.encoder[j].z, 0)
        start.set(dut.adc.sdata, 0)
        start.set(dut.can_tx.ready, 1)
        sink(start)
        begun = time.perf_counter()
        start.tick(min(period // 2, 20_000), capture=True)
        state = start.get(names["node_state"])
        self._idle_state = start.run()[state]
        self._take_captured(start)
        self.cycles_per_s = sim.cycles / max(time.perf_counter() - begun, 1e-9)

    # ----------------------------------------------------------------- the emulator's interface
    def take(self) -> list:
        """The frames sent since the last call."""
        out, self.outbox = self.outbox, []
        return out

    def _take_captured(self, seq) -> None:
        for _cycle, raw in seq.captured:
            frame = CanFrame.const(CanFrame.from_bits(raw))
            self.outbox.append((int(frame.id), int(frame.data).to_bytes(8, "little")[:int(frame.dlc)]))

    def power_on(self) -> None:
        """The board's power-on ``reaction_reset`` (module docstring)."""
        self._resume.run()

    def advance(self, cycles: int) -> None:
        """Nothing: the gateware's clock runs in :meth:`update` (the model's ``advance``)."""

    def receive(self, can_id: int, data: bytes) -> None:
        """A frame into the node's ``rx`` stream; the clock runs until the node is idle (at most
        to the clock before the next sample)."""
        frame = CanFrame.const({"id": can_id, "dlc": len(data), "data": int.from_bytes(bytes(data).ljust(8, b"\0"),
                                                                                       "little")})
        self._rx.run((Const.cast(frame).value,))
        self._take_captured(self._rx)
        state, level, valid, tick = self._look_state
        while True:
            values = self._look.run()
            self._take_captured(self._look)
            if values[state] == self._idle_state and values[level] == 0 and not values[valid]:
                return
            if values[tick] + 2 * _TAIL_CYCLES >= self.cycles_per_update - 2:
                return                      # the next sample is near: the rest comes with that update

    def update(self, current_codes, position_counts, velocity_codes, sensor_flags=None) -> FpgaOutputs:
        """One update from the emulator's sample (as ``BitExactNode.update``)."""
        n = self.n
        home = self._to_sample.run()
        self._take_captured(self._to_sample)
        homed = [POSITION_COUNTS.wrap(int(q) + home[self._home[j]]) for j, q in enumerate(position_counts)]
        flags = [int(f) for f in sensor_flags] if sensor_flags is not None else [0] * n
        values = self._finish.run([*(int(c) for c in current_codes), *homed, *(int(v) for v in velocity_codes),
                                   *flags])
        self._take_captured(self._finish)
        o = self._outputs
        w = self.residual_width
        return FpgaOutputs(
            current_command=tuple(values[i] for i in o["current_command"]),
            residual_codes=tuple(_signed(values[i], w) for i in o["residual"]),
            contact=values[o["contact"]], collision=values[o["collision"]], reaction=values[o["reaction"]],
            reaction_level=values[o["reaction_level"]], drive_enable=bool(values[o["drive_enable"]]))

    def _state_values(self):
        """The node's and the controller's state the emulator reads (SYNC period, error register,
        collision reaction, setpoints)."""
        return self._state.run()

    @property
    def sync_period_updates(self) -> int:
        return self._state_values()[self._state_slots["sync_period_updates"]]

    @property
    def error_register(self) -> int:
        return self._state_values()[self._state_slots["error_register"]]

    @property
    def collision_reaction(self) -> int:
        return self._state_values()[self._state_slots["collision_reaction"]]

    def setpoints(self) -> list[int]:
        """The trajectory's position setpoints (counts << 16) after the last update."""
        values = self._state_values()
        return [_signed(values[i], self._setpoint_width) for i in self._state_slots["setpoint"]]


def _signed(value: int, width: int) -> int:
    value &= (1 << width) - 1
    return value - (1 << width) if value >> (width - 1) else value
