"""Run the whole FPGA top (``hdl.top.JointGuardTop``) in the Amaranth simulator on a recorded closed-loop run.

Owns the replay of a closed-loop run recorded as analog signals (``sim.closed_loop.ClosedLoop``
with ``record_analog``: the Hall voltage of every period, the joint angles at every plant step)
through device models — one AD7476 per joint, one quadrature encoder per motor — attached to the
top's sensor pins, at a reduced clock, with host requests on the register bus between updates,
and the comparison of every update with the bit-exact model of the top
(``host_tools.bitexact_top.BitExactTop``) fed with the sample the gateware's front end produced
(:func:`replay_top`), in the Amaranth simulator or the compiled CXXRTL one
(``host_tools.cxxrtl.make_simulator``).  The device models are ``sim.ad7476`` and
``sim.encoder_model``: Python coroutines resumed at every clock edge (the Amaranth simulator;
on CXXRTL with ``devices="python"``), or, on CXXRTL by default, the same behaviour as C++
compiled into the model (:data:`_DEVICES_CXX`, a ``CxxrtlSimulator`` harness: the AD7476s answer
the design's CS/SCLK within the clock loop, the encoders' counts come from the plant steps
interpolated per cycle, no per-cycle arrays), with the host's side one call per wait; every
CS/SCLK change is replayed through the Python AD7476 models, whose SDATA, conversions and timing
checks must agree (:class:`DeviceMismatch`).  It must not model the gateware; the device
behaviour it compiles is the Python models' (tests/test_top_sim.py compares them).
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass, field

import numpy as np

from jointguard.hdl.qformat import POSITION_COUNTS
from jointguard.protocol.registers import DATA_BITS, Status
from jointguard.sim.ad7476 import Ad7476Model, ClockEdgeCounter, voltage_to_code
from jointguard.sim.encoder_model import EncoderModel, counts_of_angles

from .bitexact_top import BitExactTop
from .cxxrtl import CxxrtlSimulator, make_simulator

__all__ = ["AnalogRecording", "replay_top", "TopReplay", "home_counts", "cycle_angles", "LEAD_PERIODS",
           "DEVICE_KINDS", "DeviceMismatch"]

#: The first update tick comes one period after reset: the replayed tick k is hardware tick k + 1.
LEAD_PERIODS = 1
#: Where the device models run on CXXRTL: ``"compiled"`` (C++ in the model, :data:`_DEVICES_CXX`)
#: or ``"python"`` (``sim.ad7476`` / ``sim.encoder_model`` coroutines, every clock edge).
DEVICE_KINDS = ("compiled", "python")


class DeviceMismatch(RuntimeError):
    """The compiled device models drove a pin otherwise than the Python model would have."""


@dataclass
class AnalogRecording:
    """A closed-loop run as analog signals: ``q_steps`` (plant steps + 1, n) joint angles (rad)
    every ``step_s``; ``hall_v`` (updates, n) the Hall voltage of each update period (V);
    ``period_s`` the update period."""

    q_steps: np.ndarray
    hall_v: np.ndarray
    step_s: float
    period_s: float

    @classmethod
    def of_loop(cls, loop) -> "AnalogRecording":
        """From a finished ``ClosedLoop(settings, record_analog=True)``."""
        return cls(np.array(loop.q_steps), np.array(loop.hall_v), loop.settings.plant.step_s, loop.period)


@dataclass
class TopReplay:
    """What :func:`replay_top` saw: per update the HDL's and the model's outputs (``(commands,
    contact, collision, reaction, level, drive_enable)``), the bus answers ``(address, word,
    hdl status, model status)`` and the number of mismatching updates.  Per update also the
    sample the engine ran on (``samples``: CURRENT_A codes, homed POSITION_COUNTS, VELOCITY_CPS
    codes, sensor flags; what a float reference is fed) and the residual codes of the HDL and of
    the model (``residuals``, program format); ``cycles``: clock cycles simulated;
    ``simulator``: the one that ran (``"cxxrtl"`` or ``"amaranth"``); ``devices``: where the
    device models ran (:data:`DEVICE_KINDS`); ``encoder_changes``: the compiled encoders' logged
    pin changes (``replay_top``'s ``log_encoder_changes``), else None; ``adc_pin_changes``: the
    CS/SCLK changes the compiled ADCs answered and the Python models checked."""

    hdl: list = field(default_factory=list)
    model: list = field(default_factory=list)
    requests: list = field(default_factory=list)
    adc_violations: int = 0
    samples: list = field(default_factory=list)
    residuals: list = field(default_factory=list)
    cycles: int = 0
    simulator: str = "amaranth"
    devices: str = "python"
    encoder_changes: np.ndarray | None = None
    adc_pin_changes: int = 0

    @property
    def mismatches(self) -> int:
        """Updates whose outputs or residuals differ between HDL and model (missing ones count)."""
        differ = [a != b or ra != rb for a, b, (ra, rb) in zip(self.hdl, self.model, self.residuals)]
        return sum(differ) + abs(len(self.hdl) - len(self.model))


def home_counts(robot, recording: AnalogRecording, start: int) -> list[int]:
    """The ``home_offset`` of each joint for a replay from update ``start``: the decoder counts
    from 0 at reset, one period before the tick of update ``start``; the absolute count there is
    the encoder's count of the angle then (``sim.encoder_model.counts_of_angles``)."""
    t = (start - LEAD_PERIODS) * recording.period_s
    index = min(max(t / recording.step_s, 0.0), len(recording.q_steps) - 1.0)
    low = int(math.floor(index))
    high = min(low + 1, len(recording.q_steps) - 1)
    q = recording.q_steps[low] * (1 - (index - low)) + recording.q_steps[high] * (index - low)
    return [int(counts_of_angles([float(q[j]) * joint.gear_ratio], joint.encoder.lines_per_rev)[0])
            for j, joint in enumerate(robot.joints)]


def cycle_angles(recording: AnalogRecording, clock_hz: float, start: int, cycles: int) -> np.ndarray:
    """(cycles, n) the joint angles (rad) the encoders show in each clock cycle of a replay from
    update ``start``: the plant steps interpolated linearly at the cycle's time (cycle 0 is
    ``LEAD_PERIODS`` periods before update ``start``'s tick).  The Python device models take
    these; the compiled ones compute the same per cycle (:data:`_DEVICES_CXX`)."""
    period = recording.period_s
    t_run = np.arange(cycles) / clock_hz - LEAD_PERIODS * period + start * period
    index = np.clip(t_run / recording.step_s, 0, len(recording.q_steps) - 1)
    low = np.floor(index).astype(int)
    high = np.minimum(low + 1, len(recording.q_steps) - 1)
    frac = (index - low)[:, None]
    return recording.q_steps[low] * (1 - frac) + recording.q_steps[high] * frac


def replay_top(top, robot, recording: AnalogRecording, *, start: int, updates: int, requests=None,
               simulator: str = "amaranth", devices: str = "compiled", log_encoder_changes: int = 0) -> TopReplay:
    """Replay updates ``start`` .. ``start + updates`` of ``recording`` through ``top`` (built
    for ``robot``, its front end's clock the simulation clock) and through its bit-exact model.

    The encoders start at the recorded angles of update ``start``; before the first update the
    host homes each joint there (``home_offset``) and resets the reaction (the trajectory holds
    the position measured at the first update).  ``requests``: ``{update index: [(address,
    word), ...]}`` bus writes issued after that update (between updates, in order, to the HDL
    and the model).  ``simulator``: ``"amaranth"`` or ``"cxxrtl"`` (``make_simulator``; without
    a C++ compiler it warns and runs the Amaranth simulator).  ``devices`` (CXXRTL only, one of
    :data:`DEVICE_KINDS`): the device models compiled into the model (default: no Python per
    clock cycle, no per-cycle arrays; their ADC side checked against the Python models at every
    pin change) or the Python models as processes (the reference; the Amaranth simulator always
    runs those).  ``log_encoder_changes`` (compiled devices): keep the first that many encoder
    pin changes (``TopReplay.encoder_changes``), for comparison with ``EncoderModel``.
    """
    if devices not in DEVICE_KINDS:
        raise ValueError(f"devices {devices!r}; expected one of {', '.join(DEVICE_KINDS)}")
    fe = top.frontend
    clock = fe.clock_hz
    period = recording.period_s
    cycles_per_period = fe.update_period_cycles
    if abs(cycles_per_period / clock - period) > 1e-9:
        raise ValueError(f"the front end's update period {cycles_per_period / clock:g} s differs from the "
                         f"recording's {period:g} s")
    if not 0 <= start and start + updates <= len(recording.hall_v):
        raise ValueError(f"updates {start} .. {start + updates}; the recording has {len(recording.hall_v)}")
    total_cycles = (updates + LEAD_PERIODS + 1) * cycles_per_period
    home = home_counts(robot, recording, start)
    timebase = ClockEdgeCounter(clock)

    def voltage_of(j):
        def volts(t_s):
            k = int(math.floor((t_s - LEAD_PERIODS * period) / period + 1e-9)) + 1 + start
            return float(recording.hall_v[min(max(k, 0), len(recording.hall_v) - 1), j])
        return volts

    adcs = [Ad7476Model(top.adc.cs_n, top.adc.sclk, top.adc.sdata[j], clock_hz=clock,
                        vref_v=joint.current_sensor.adc_reference_v, voltage=voltage_of(j), name=f"adc{j}",
                        timebase=timebase) for j, joint in enumerate(robot.joints)]
    session = _Session(top, BitExactTop(top.program, top.control_config, top.register_map), updates,
                       dict(requests or {}))
    sim = make_simulator(top, simulator, harness=_DEVICES_CXX if simulator == "cxxrtl" else "")
    if isinstance(sim, CxxrtlSimulator) and devices == "compiled":
        compiled = _CompiledDevices(sim, top, robot, recording, adcs, start=start, total_cycles=total_cycles,
                                    max_run=2 * cycles_per_period + _ACK_LIMIT_CYCLES,
                                    log_changes=log_encoder_changes)
        if compiled.counts != home:
            raise RuntimeError(f"the encoders start at counts {compiled.counts}; home_counts gives {home}")
        _run_compiled(sim, compiled, session, home, 2 * cycles_per_period)
        session.result.cycles = sim.cycles
        session.result.encoder_changes = compiled.encoder_changes if log_encoder_changes else None
        session.result.adc_pin_changes = compiled.events_checked
        session.result.devices = "compiled"
    else:
        _run_processes(sim, session, robot, recording, adcs, timebase, start, home, total_cycles)
        session.result.cycles = timebase.edges
        session.result.devices = "python"
    result = session.result
    result.adc_violations = sum(len(adc.violations) for adc in adcs)
    result.simulator = "cxxrtl" if isinstance(sim, CxxrtlSimulator) else "amaranth"
    return result


#: Clock edges a register-bus request may take to be acknowledged.
_ACK_LIMIT_CYCLES = 1000


class _Session:
    """The host side of a replay: the bit-exact top, the requests to issue, what was seen."""

    def __init__(self, top, model, updates, requests):
        self.top, self.model, self.updates, self.requests = top, model, updates, requests
        self.n = len(top.residual)
        self.result = TopReplay()
        self.mask = (1 << DATA_BITS) - 1

    def update(self, get) -> None:
        """The update just done, read with ``get(port)``, against the bit-exact top."""
        top, model, n, result = self.top, self.model, self.n, self.result
        homed = [get(top.engine_position[j]) for j in range(n)]
        raw = [POSITION_COUNTS.wrap(q - model.held["home_offset", j]) for j, q in enumerate(homed)]
        sample = (tuple(get(top.engine_current[j]) for j in range(n)), tuple(homed),
                  tuple(get(top.engine_velocity[j]) for j in range(n)),
                  tuple(get(top.sample_flags[j]) for j in range(n)))
        want = model.update(sample[0], raw, sample[2], sample[3])
        result.samples.append(sample)
        result.residuals.append((tuple(get(top.residual[j]) for j in range(n)), want.residual_codes))
        result.model.append((want.current_command, want.contact, want.collision, want.reaction,
                             want.reaction_level, want.drive_enable))
        result.hdl.append((tuple(get(top.current_command[j]) for j in range(n)), get(top.contact),
                           get(top.collision), get(top.reaction), get(top.reaction_level),
                           bool(get(top.drive_enable))))

    def read_ports(self):
        """Every port :meth:`update` reads."""
        top, n = self.top, self.n
        return [*(top.engine_position[j] for j in range(n)), *(top.engine_current[j] for j in range(n)),
                *(top.engine_velocity[j] for j in range(n)), *(top.sample_flags[j] for j in range(n)),
                *(top.residual[j] for j in range(n)), *(top.current_command[j] for j in range(n)),
                top.contact, top.collision, top.reaction, top.reaction_level, top.drive_enable]

    def first_requests(self, home) -> list:
        """Homing every joint, then the reaction reset: the writes before the first update."""
        rmap = self.top.register_map
        homing = [(rmap["home_offset", j].address, home[j]) for j in range(self.n)]
        return homing + [(rmap["reaction_reset"].address, 1)]

    def answered(self, address, word, status) -> None:
        self.result.requests.append((address, word, Status(status), self.model.write(address, word & self.mask)))


def _run_processes(sim, session, robot, recording, adcs, timebase, start, home, total_cycles) -> None:
    """The replay with the Python device models as processes (every clock edge) and a testbench."""
    top = session.top
    q_cycles = cycle_angles(recording, top.frontend.clock_hz, start, total_cycles)
    encoders = [EncoderModel.for_joint(top.encoder[j].a, top.encoder[j].b, top.encoder[j].z, joint, q_cycles[:, j])
                for j, joint in enumerate(robot.joints)]
    if home != [int(encoder.counts[0]) for encoder in encoders]:
        raise RuntimeError(f"the encoders start at counts {[int(e.counts[0]) for e in encoders]}; "
                           f"home_counts gives {home}")
    bus = top.host

    async def request(ctx, address, word):
        ctx.set(bus.address, address)
        ctx.set(bus.write_data, word & session.mask)
        ctx.set(bus.write, 1)
        await ctx.tick()
        ctx.set(bus.write, 0)
        while not ctx.get(bus.ack):
            await ctx.tick()
        status = ctx.get(bus.status)
        await ctx.tick()
        session.answered(address, word, status)

    async def bench(ctx):
        for address, word in session.first_requests(home):
            await request(ctx, address, word)
        while len(session.result.hdl) < session.updates:
            await ctx.tick().until(top.update_done)
            session.update(ctx.get)
            await ctx.tick()
            for address, word in session.requests.get(len(session.result.hdl) - 1, ()):
                await request(ctx, address, word)

    sim.add_clock(1 / top.frontend.clock_hz)
    sim.add_process(timebase.process)
    for device in adcs + encoders:
        sim.add_process(device.process)
    sim.add_testbench(bench)
    sim.run()


def _run_compiled(sim, devices: "_CompiledDevices", session, home, update_limit: int) -> None:
    """The same host protocol as :func:`_run_processes`' testbench, each wait one call into the
    compiled model with the devices in it; the update's ports read in one call."""
    top = session.top
    bus = top.host
    reads = sim.sequence()
    ports = session.read_ports()
    slots = {id(port): reads.get(port) for port in ports}
    write = sim.sequence()
    write.set(bus.address)
    write.set(bus.write_data)
    write.set(bus.write, 1)
    release = sim.sequence()
    release.set(bus.write, 0)
    ack = sim.sequence()
    ack.get(bus.ack)
    ack.get(bus.status)
    until_done = sim.object_of(top.update_done)[0]

    def request(address, word):
        write.run([address, word & session.mask])
        devices.run(1)
        release.run()
        for _ in range(_ACK_LIMIT_CYCLES):
            acked, status = ack.run()
            if acked:
                break
            devices.run(1)
        else:
            raise RuntimeError(f"the register bus did not acknowledge the write of {word} to {address:#x} "
                               f"within {_ACK_LIMIT_CYCLES} cycles")
        devices.run(1)
        session.answered(address, word, status)

    for address, word in session.first_requests(home):
        request(address, word)
    while len(session.result.hdl) < session.updates:
        _, done = devices.run(update_limit, until_done)
        if not done:
            raise RuntimeError(f"update_done did not come within {update_limit} cycles (cycle {sim.cycles})")
        values = reads.run()
        session.update(lambda port: values[slots[id(port)]])
        devices.run(1)
        for address, word in session.requests.get(len(session.result.hdl) - 1, ()):
            request(address, word)


# The top's sensors as C++ compiled into the CXXRTL model (``CxxrtlSimulator(harness=...)``),
# run at every clock edge inside the model's clock loop: no Python per cycle.  They do what the
# Python models do (``sim.ad7476.Ad7476Model`` sampled at every edge, ``sim.encoder_model.
# EncoderModel`` fed with replay_top's per-cycle angles), in the same floating-point operations
# where those compute in floating point (compiled with -ffp-contract=off).  Every change of CS or
# SCLK is logged with the SDATA word driven after it, and the Python AD7476 models replay the log
# (:class:`_CompiledDevices`): their timing checks, conversions and SDATA are the reference, so a
# difference is a DeviceMismatch, not a silent one.  The encoder angles are interpolated per
# cycle from the plant steps as replay_top's numpy expression does, element for element.
_DEVICES_CXX = r"""
#include <cmath>

extern "C" {

struct jgd_devices {
  /* AD7476s: shared CS and SCLK (the design's outputs, sampled before every edge), SDATA bit j = joint j */
  cxxrtl_object *cs_n, *sclk, *sdata;
  int64_t n;                    /* joints */
  int64_t bits_per_frame;       /* SCLK falling edges per frame */
  const int64_t *codes;         /* (code_rows, n) the conversion result of each recorded update period */
  int64_t code_rows;
  double clock_period_s;        /* 1 / clock */
  double update_period_s;
  double lead_s;                /* LEAD_PERIODS * update period */
  int64_t start;                /* the first replayed update */
  int64_t prev_cs, prev_sclk, active, falls, sdata_word;
  int64_t *frame_words;         /* (n) the frame being shifted out */
  int64_t *events;              /* 4 per change of (CS, SCLK): edge, cs, sclk, SDATA word after it */
  uint64_t event_capacity, events_used, events_dropped;
  /* encoders: A, B, Z of joint j = pins[3 j + 0, 1, 2] */
  cxxrtl_object **pins;
  const double *q_steps;        /* (steps, n) joint angles (rad) at the plant steps */
  int64_t steps;
  double step_s, clock_hz, start_s;   /* plant step; clock; start * update period */
  const double *gear_ratio, *counts_per_rad;   /* per joint: motor/joint; 4 lines / 2 pi */
  const int64_t *counts_per_rev;      /* per joint: 4 lines */
  int64_t total_cycles;         /* the angle of the last cycle holds after it */
  int64_t *count;               /* (n) the count on the pins */
  int64_t *changes;             /* 3 per pin change (cycle, pin, level), 0 capacity: not logged */
  uint64_t change_capacity, changes_used, changes_dropped;
};

/* replay_top's q_cycles[cycle, j] * gear -> counts_of_angles, in numpy's operation order */
static int64_t jgd_count(const struct jgd_devices *d, int64_t j, int64_t cycle) {
  if (cycle > d->total_cycles - 1) cycle = d->total_cycles - 1;
  double t = (double)cycle / d->clock_hz - d->lead_s + d->start_s;
  double index = t / d->step_s;
  double last = (double)(d->steps - 1);
  index = index < 0.0 ? 0.0 : index;
  index = index > last ? last : index;
  int64_t low = (int64_t)std::floor(index);
  int64_t high = low + 1 < d->steps - 1 ? low + 1 : d->steps - 1;
  double frac = index - (double)low;
  double q = d->q_steps[low * d->n + j] * (1.0 - frac) + d->q_steps[high * d->n + j] * frac;
  double scaled = (q * d->gear_ratio[j]) * d->counts_per_rad[j];
  return (int64_t)std::floor(scaled + 1e-9);
}

static void jgd_pin(struct jg_clock *c, struct jgd_devices *d, int64_t pin, int64_t level, uint64_t cycle) {
  jg_write(c, d->pins[pin], &level, 1);
  if (!d->change_capacity) return;
  if (d->changes_used + 3 > d->change_capacity) { d->changes_dropped++; return; }
  d->changes[d->changes_used++] = (int64_t)cycle;
  d->changes[d->changes_used++] = pin;
  d->changes[d->changes_used++] = level;
}

/* the encoders' pins during `cycle` (after `cycle` edges); `all`: drive every pin */
static void jgd_encoders(struct jg_clock *c, struct jgd_devices *d, uint64_t cycle, int all) {
  for (int64_t j = 0; j < d->n; j++) {
    int64_t count = jgd_count(d, j, (int64_t)cycle);
    if (!all && count == d->count[j]) continue;
    int64_t old = d->count[j];
    d->count[j] = count;
    int64_t state = ((count % 4) + 4) % 4, was = ((old % 4) + 4) % 4;
    int64_t rev = d->counts_per_rev[j];
    int64_t a = state == 1 || state == 2, b = state == 2 || state == 3, z = ((count % rev) + rev) % rev == 0;
    int64_t a0 = was == 1 || was == 2, b0 = was == 2 || was == 3, z0 = ((old % rev) + rev) % rev == 0;
    if (all || a != a0) jgd_pin(c, d, 3 * j, a, cycle);
    if (all || b != b0) jgd_pin(c, d, 3 * j + 1, b, cycle);
    if (all || z != z0) jgd_pin(c, d, 3 * j + 2, z, cycle);
  }
}

/* Ad7476Model.observe(t = (edge - 1) / clock, cs, sclk) for every joint: SDATA only */
static void jgd_adcs(struct jg_clock *c, struct jgd_devices *d, uint64_t edge, int64_t cs, int64_t sclk) {
  if (cs == d->prev_cs && sclk == d->prev_sclk) return;
  int64_t all = (INT64_C(1) << d->n) - 1, word = d->sdata_word;
  if (cs != d->prev_cs) {
    if (cs == 0) {
      double t = (double)((int64_t)edge - 1) * d->clock_period_s;
      int64_t k = (int64_t)std::floor((t - d->lead_s) / d->update_period_s + 1e-9) + 1 + d->start;
      k = k < 0 ? 0 : (k > d->code_rows - 1 ? d->code_rows - 1 : k);
      d->active = 1;
      d->falls = 0;
      word = 0;
      for (int64_t j = 0; j < d->n; j++) {
        d->frame_words[j] = d->codes[k * d->n + j];
        word |= ((d->frame_words[j] >> 15) & 1) << j;
      }
    } else {
      d->active = 0;
      word = all;
    }
  }
  if (cs == 0 && d->active && sclk != d->prev_sclk && sclk == 0) {
    d->falls++;
    if (d->falls < d->bits_per_frame) {
      word = 0;
      for (int64_t j = 0; j < d->n; j++) word |= ((d->frame_words[j] >> (15 - d->falls)) & 1) << j;
    } else if (d->falls == d->bits_per_frame) {
      word = all;
    }
  }
  d->prev_cs = cs;
  d->prev_sclk = sclk;
  if (word != d->sdata_word) {
    d->sdata_word = word;
    jg_write(c, d->sdata, &word, 1);
  }
  if (d->events_used + 4 > d->event_capacity) { d->events_dropped++; return; }
  d->events[d->events_used++] = (int64_t)edge;
  d->events[d->events_used++] = cs;
  d->events[d->events_used++] = sclk;
  d->events[d->events_used++] = word;
}

/* Before the first edge: SDATA released (the pull-up), the encoders at cycle 0's angles. */
void jgd_start(struct jg_clock *c, struct jgd_devices *d) {
  d->prev_cs = 1;
  d->prev_sclk = 1;
  d->active = 0;
  d->sdata_word = (INT64_C(1) << d->n) - 1;
  jg_write(c, d->sdata, &d->sdata_word, 1);
  jgd_encoders(c, d, c->cycle, 1);
}

/* One clock edge with the devices: CS and SCLK as they were before it (the values the design's
   registers hold during the cycle), then, once the edge is committed, the devices' answer to
   them and the encoders' pins of the next cycle, which the next edge samples. */
static int jgd_edge(struct jg_clock *c, struct jgd_devices *d, cxxrtl_object *until) {
  uint64_t edge = c->cycle;
  int hit;
  int64_t cs, sclk;
  if (c->fast && !jg_in_window(c)) {
    /* jg_edge_fast, with the pins read between the evaluation and the commit */
    cxxrtl_design::p_top &top = static_cast<cxxrtl_design::p_top &>(*c->handle->module);
    top.p_clk.set(true);
    top.eval();
    hit = until ? jg_nonzero(until) : 0;
    cs = jg_nonzero(d->cs_n);
    sclk = jg_nonzero(d->sclk);
    top.commit();
    top.p_clk.set(false);
    top.prev_p_clk.set(false);
    c->cycle++;
    c->dirty = 1;
  } else {
    jg_settle(c);
    cs = jg_nonzero(d->cs_n);
    sclk = jg_nonzero(d->sclk);
    hit = jg_edge(c, until, NULL);
  }
  jgd_adcs(c, d, edge, cs, sclk);
  jgd_encoders(c, d, c->cycle, 0);
  return hit;
}

/* Up to `count` edges; with `until`, stop after the first edge before which it was non-zero
   (as jg_run).  Returns the edges run; `*hit`: whether `until` was seen. */
uint64_t jgd_run(struct jg_clock *c, struct jgd_devices *d, uint64_t count, cxxrtl_object *until, int32_t *hit) {
  uint64_t n = 0;
  int found = 0;
  while (n < count) {
    found = jgd_edge(c, d, until);
    n++;
    if (found) break;
  }
  if (hit) *hit = found;
  return n;
}

}
"""

_P = ctypes.c_void_p
_I64P = ctypes.POINTER(ctypes.c_int64)
_F64P = ctypes.POINTER(ctypes.c_double)


class _DeviceState(ctypes.Structure):
    """``struct jgd_devices`` of :data:`_DEVICES_CXX`."""
    _fields_ = [("cs_n", _P), ("sclk", _P), ("sdata", _P), ("n", ctypes.c_int64), ("bits_per_frame", ctypes.c_int64),
                ("codes", _I64P), ("code_rows", ctypes.c_int64), ("clock_period_s", ctypes.c_double),
                ("update_period_s", ctypes.c_double), ("lead_s", ctypes.c_double), ("start", ctypes.c_int64),
                ("prev_cs", ctypes.c_int64), ("prev_sclk", ctypes.c_int64), ("active", ctypes.c_int64),
                ("falls", ctypes.c_int64), ("sdata_word", ctypes.c_int64), ("frame_words", _I64P),
                ("events", _I64P), ("event_capacity", ctypes.c_uint64), ("events_used", ctypes.c_uint64),
                ("events_dropped", ctypes.c_uint64),
                ("pins", ctypes.POINTER(_P)), ("q_steps", _F64P), ("steps", ctypes.c_int64),
                ("step_s", ctypes.c_double), ("clock_hz", ctypes.c_double), ("start_s", ctypes.c_double),
                ("gear_ratio", _F64P), ("counts_per_rad", _F64P), ("counts_per_rev", _I64P),
                ("total_cycles", ctypes.c_int64), ("count", _I64P),
                ("changes", _I64P), ("change_capacity", ctypes.c_uint64), ("changes_used", ctypes.c_uint64),
                ("changes_dropped", ctypes.c_uint64)]


class _SdataProbe:
    """The ``ctx`` an ``Ad7476Model`` gets when it replays the logged pin changes: keeps the
    level it drives on its SDATA line."""

    __slots__ = ("level",)

    def __init__(self):
        self.level = 1

    def set(self, _signal, value):
        self.level = int(value)


class _CompiledDevices:
    """The compiled devices of one replay (:data:`_DEVICES_CXX`) on ``sim``, checked against the
    Python AD7476 models ``adcs`` (fed the logged CS/SCLK changes).  ``log_cycles``: keep the
    encoder pin changes of the first cycles (:attr:`encoder_changes`; for tests)."""

    def __init__(self, sim: CxxrtlSimulator, top, robot, recording: AnalogRecording, adcs, *, start: int,
                 total_cycles: int, max_run: int, log_changes: int = 0):
        fe = top.frontend
        n = robot.n_dof
        lib = self._lib = sim.library
        lib.jgd_start.argtypes = [_P, _P]
        lib.jgd_run.restype = ctypes.c_uint64
        lib.jgd_run.argtypes = [_P, _P, ctypes.c_uint64, _P, ctypes.POINTER(ctypes.c_int32)]
        self._sim, self._adcs, self.n = sim, adcs, n
        self._clock_period_s = 1.0 / float(fe.clock_hz)      # as Ad7476Model's ``period``
        codes = np.array([[voltage_to_code(float(v), adc.vref_v, adc.limits.resolution_bits)
                           for v, adc in zip(row, adcs)] for row in recording.hall_v], dtype=np.int64)
        lines = [joint.encoder.lines_per_rev for joint in robot.joints]
        # numpy arrays the C side reads (kept alive here)
        self._arrays = arrays = {
            "codes": np.ascontiguousarray(codes), "frame_words": np.zeros(n, np.int64),
            "events": np.zeros(4 * max_run, np.int64),
            "q_steps": np.ascontiguousarray(recording.q_steps, dtype=np.float64),
            "gear_ratio": np.array([float(joint.gear_ratio) for joint in robot.joints]),
            "counts_per_rad": np.array([4 * lines_j / (2 * math.pi) for lines_j in lines]),  # counts_of_angles'
            "counts_per_rev": np.array([4 * lines_j for lines_j in lines], np.int64),
            "count": np.zeros(n, np.int64), "changes": np.zeros(max(1, 3 * log_changes), np.int64)}
        pins = [sim.object_of(pin)[0] for j in range(n)
                for pin in (top.encoder[j].a, top.encoder[j].b, top.encoder[j].z)]
        self._pins = (_P * len(pins))(*pins)

        def ptr(name, kind=_I64P):
            return arrays[name].ctypes.data_as(kind)

        period = recording.period_s
        self.state = _DeviceState(
            cs_n=sim.object_of(top.adc.cs_n)[0], sclk=sim.object_of(top.adc.sclk)[0],
            sdata=sim.object_of(top.adc.sdata)[0], n=n, bits_per_frame=adcs[0].limits.bits_per_frame,
            codes=ptr("codes"), code_rows=len(codes), clock_period_s=self._clock_period_s,
            update_period_s=period, lead_s=LEAD_PERIODS * period, start=start,
            frame_words=ptr("frame_words"), events=ptr("events"), event_capacity=len(arrays["events"]),
            pins=self._pins, q_steps=ptr("q_steps", _F64P), steps=len(arrays["q_steps"]),
            step_s=recording.step_s, clock_hz=fe.clock_hz, start_s=start * period,
            gear_ratio=ptr("gear_ratio", _F64P), counts_per_rad=ptr("counts_per_rad", _F64P),
            counts_per_rev=ptr("counts_per_rev"), total_cycles=total_cycles, count=ptr("count"),
            changes=ptr("changes"), change_capacity=3 * log_changes)
        self._state_ref = ctypes.byref(self.state)
        self._probes = [_SdataProbe() for _ in adcs]
        self._hit = ctypes.c_int32(0)
        self.events_checked = 0
        lib.jgd_start(sim.clock, self._state_ref)

    @property
    def counts(self) -> list[int]:
        """The count each encoder shows now."""
        return [int(c) for c in self._arrays["count"]]

    @property
    def encoder_changes(self) -> np.ndarray:
        """(m, 3) the logged encoder pin changes: cycle, pin (3 j + 0 A, 1 B, 2 Z), level; the
        first rows are the levels of cycle 0."""
        if self.state.changes_dropped:
            raise RuntimeError(f"the encoder change log overflowed ({self.state.changes_dropped} dropped)")
        return self._arrays["changes"][:self.state.changes_used].reshape(-1, 3).copy()

    def run(self, count: int, until=None) -> tuple[int, bool]:
        """Up to ``count`` edges (with ``until``, a CXXRTL object address: up to the first edge
        before which it was non-zero); the Python models then replay the logged pin changes.
        Returns (edges run, whether ``until`` was seen)."""
        if count > len(self._arrays["events"]) // 4:
            raise ValueError(f"{count} edges in one run; the event log holds {len(self._arrays['events']) // 4}")
        ran = self._lib.jgd_run(self._sim.clock, self._state_ref, count, until, ctypes.byref(self._hit))
        self._check_adcs()
        return ran, bool(self._hit.value)

    def _check_adcs(self) -> None:
        state = self.state
        used, state.events_used = state.events_used, 0
        if state.events_dropped:
            raise RuntimeError(f"the ADC pin log overflowed ({state.events_dropped} changes dropped)")
        if not used:
            return
        events = self._arrays["events"][:used].reshape(-1, 4).tolist()
        period = self._clock_period_s
        for edge, cs, sclk, word in events:
            t = (edge - 1) * period
            for j, (adc, probe) in enumerate(zip(self._adcs, self._probes)):
                adc.observe(probe, t, cs, sclk)
                if probe.level != (word >> j) & 1:
                    raise DeviceMismatch(f"{adc.name}: after clock edge {edge} (CS {cs}, SCLK {sclk}) the compiled "
                                         f"model drove SDATA {(word >> j) & 1}, the Python model {probe.level}")
        self.events_checked += len(events)
