# amaranth: UnusedElaboratable=no
"""Tests of hdl/top.py: the whole FPGA's register bus and update path against host_tools/bitexact_top.py.

The register-bus tests are generated from the register map: every register is read, written
with a code inside its range and read back, written just outside its range (OUT_OF_RANGE, value
unchanged), ``ro`` registers refuse writes (READ_ONLY), unknown addresses are refused
(BAD_ADDRESS) — in one Amaranth simulation of the top, each answer compared with the bit-exact
model's, which is fed the sample of every update the gateware ran (requests are issued between
updates, as the model applies them).  The update path is compared on a recorded closed-loop run
through the whole top (device models drive the front end), and the reactions' drive-enable
semantics and the fault input are checked on both.  Reduced clocks keep the runs short.
"""

from __future__ import annotations


import numpy as np
import pytest
from amaranth.hdl import ClockDomain, Module
from amaranth.sim import Simulator

from top_support import build_top

from jointguard.hdl.joint_control import REACTION_CUT_TORQUE, REACTION_NONE, REACTION_STOP, REACTION_ZERO_G
from jointguard.hdl.qformat import POSITION_COUNTS
from jointguard.host_tools.bitexact_top import BitExactTop
from jointguard.protocol.registers import DATA_BITS, Status

from cocotb_support import icarus_available

needs_icarus = pytest.mark.skipif(not icarus_available(),
                                  reason="Icarus Verilog not found (iverilog, vvp): apt-get install iverilog")

#: 2 MHz at 1 kHz: 2000 clocks per update, the paper-2r update path takes about 1020.
CLOCK_HZ = 2_000_000
MASK = (1 << DATA_BITS) - 1


class HostBench:
    """Bus transactions on ``top.host`` from an async testbench, between updates, with the
    bit-exact model fed every update's sample (``update_done``).  ``log`` collects
    ``(what, register, hdl answer, model answer)``."""

    def __init__(self, top, model: BitExactTop, period_cycles: int, path_cycles: int):
        self.top, self.model = top, model
        self.quiet = period_cycles - path_cycles - 40    # clocks after update_done free of updates
        self.since_update = None
        self.updates = 0
        self.log = []
        self.outputs = []

    async def tick(self, ctx):
        await ctx.tick()
        top = self.top
        if self.since_update is not None:
            self.since_update += 1
        if ctx.get(top.update_done):
            self.since_update = 0
            self.updates += 1
            self._model_update(ctx)

    def _model_update(self, ctx):
        top, model, n = self.top, self.model, self.model.n
        homed = [ctx.get(top.engine_position[j]) for j in range(n)]
        raw = [POSITION_COUNTS.wrap(q - model.held["home_offset", j]) for j, q in enumerate(homed)]
        want = model.update([ctx.get(top.engine_current[j]) for j in range(n)], raw,
                            [ctx.get(top.engine_velocity[j]) for j in range(n)],
                            [ctx.get(top.sample_flags[j]) for j in range(n)])
        got = (tuple(ctx.get(top.current_command[j]) for j in range(n)), ctx.get(top.contact),
               ctx.get(top.collision), ctx.get(top.reaction), ctx.get(top.reaction_level),
               bool(ctx.get(top.drive_enable)))
        self.outputs.append((got, (want.current_command, want.contact, want.collision, want.reaction,
                                   want.reaction_level, want.drive_enable)))

    async def between_updates(self, ctx):
        while self.since_update is None or self.since_update > self.quiet:
            await self.tick(ctx)

    async def request(self, ctx, address, word=None):
        """One read (``word`` None) or write; returns ``(status, read word)``."""
        await self.between_updates(ctx)
        bus = self.top.host
        ctx.set(bus.address, address)
        if word is None:
            ctx.set(bus.read, 1)
        else:
            ctx.set(bus.write_data, word & MASK)
            ctx.set(bus.write, 1)
        await self.tick(ctx)
        ctx.set(bus.read, 0)
        ctx.set(bus.write, 0)
        while not ctx.get(bus.ack):
            await self.tick(ctx)
        answer = (Status(ctx.get(bus.status)), ctx.get(bus.read_data))
        await self.tick(ctx)
        return answer

    async def read(self, ctx, reg):
        got = await self.request(ctx, reg.address)
        want = self.model.read(reg.address)
        if reg.volatile:
            got, want = (got[0], 0), (want[0], 0)
        self.log.append(("read", reg, got, want))
        return got

    async def write(self, ctx, reg, code):
        got = await self.request(ctx, reg.address, code)
        want = self.model.write(reg.address, code & MASK)
        self.log.append((f"write {code}", reg, got[0], want))
        return got[0]


def _inside(reg) -> int:
    """A writable code inside the range and, where the range allows, not the reset code."""
    for code in (reg.max_code, reg.min_code, (reg.min_code + reg.max_code) // 2):
        if code != reg.reset_code:
            return code
    return reg.reset_code


@pytest.fixture(scope="module")
def paper_2r():
    return build_top("paper-2r", CLOCK_HZ, kp_nm_rad=20.0, kd_nm_s_rad=1.0)


def test_register_bus_from_the_map(paper_2r):
    """Every register: read (= model), written inside its range and read back, refused just
    outside it with the value unchanged, ``ro`` refused; unknown addresses refused."""
    robot, program, control, frontend, rmap, top = paper_2r
    model = BitExactTop(program, control, rmap)
    bench = HostBench(top, model, frontend.update_period_cycles, program.cycles_per_update() + control.cycles_bound)
    full = {True: (-(1 << 31), (1 << 31) - 1), False: (0, MASK)}
    # addresses with no register: an unused block, a joint beyond n, a global with a joint field
    unknown = [0x07 << 4, rmap["adc_offset", 0].address + robot.n_dof, rmap["stuck_limit"].address + 1, 0xFFFF]
    assert all(rmap.at(a) is None for a in unknown)
    checks = []

    async def bench_process(ctx):
        for reg in rmap:
            before = await bench.read(ctx, reg)
            if not reg.writable:
                updates = bench.updates
                checks.append((reg, "ro", await bench.write(ctx, reg, reg.reset_code), Status.READ_ONLY))
                after = await bench.read(ctx, reg)
                if bench.updates == updates:         # telemetry changes at updates by itself
                    checks.append((reg, "ro unchanged", after, before, reg.volatile))
                continue
            low, high = full[reg.signed]
            for bad in (reg.max_code + 1, reg.min_code - 1):
                if low <= bad <= high:
                    checks.append((reg, f"refuse {bad}", await bench.write(ctx, reg, bad), Status.OUT_OF_RANGE))
                    checks.append((reg, "unchanged", await bench.read(ctx, reg), before, False))
            if reg.name == "segment_duration":
                await bench.write(ctx, reg, 0)        # refused by the trajectory (zero duration)
                await bench.write(ctx, reg, 500)      # offered: the model decides
                continue
            code = _inside(reg)
            checks.append((reg, f"write {code}", await bench.write(ctx, reg, code), Status.OK))
            if reg.readable:
                checks.append((reg, "read back", await bench.read(ctx, reg), (Status.OK, code & MASK), False))
            else:
                checks.append((reg, "wo reads 0", await bench.read(ctx, reg), (Status.OK, 0), False))
        for address in unknown:
            got = await bench.request(ctx, address)
            checks.append((address, "unknown read", got[0], Status.BAD_ADDRESS))
            got = await bench.request(ctx, address, 1)
            checks.append((address, "unknown write", got[0], Status.BAD_ADDRESS))
            assert model.read(address)[0] == model.write(address, 1) == Status.BAD_ADDRESS
        # a few updates after all the writes (new gains, limits, reactions)
        target = bench.updates + 3
        while bench.updates < target:
            await bench.tick(ctx)
        for reg in rmap:
            await bench.read(ctx, reg)

    sim = Simulator(top)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench_process)
    sim.run()

    mismatches = [(what, reg.name, reg.joint, got, want) for what, reg, got, want in bench.log if got != want]
    assert mismatches == []
    failed = []
    for check in checks:
        if len(check) == 4:
            where, what, got, want = check
        else:
            where, what, got, want, volatile = check
            if volatile:
                got, want = got[0], want[0]
        if got != want:
            failed.append((getattr(where, "name", where), getattr(where, "joint", None), what, got, want))
    assert failed == []
    assert bench.updates >= 4
    update_mismatches = [k for k, (got, want) in enumerate(bench.outputs) if got != want]
    assert update_mismatches == []
    writable = [r for r in rmap if r.writable]
    assert sum(1 for c in checks if c[1].startswith("refuse")) >= len(writable) // 2


def test_reset_keeps_the_read_back_registers_and_their_copy(paper_2r):
    """The registers read from the top's block-RAM copy (control gains and limits, homing
    offsets, segment targets) are reset-less like it: after a reset of the sync domain they
    read back what was written and the control holds it, while the rest restarts (timestamp)."""
    robot, program, control, frontend, rmap, top = paper_2r
    bench = HostBench(top, BitExactTop(program, control, rmap), frontend.update_period_cycles,
                      program.cycles_per_update() + control.cycles_bound)
    written = {(name, j): _inside(rmap[name, j]) for name, j in (("kp", 1), ("position_max", 0), ("home_offset", 0),
                                                                   ("segment_target", 1))}
    m = Module()
    m.domains.sync = sync = ClockDomain("sync")
    m.submodules.top = top
    seen = {}

    async def bench_process(ctx):
        for key, code in written.items():
            assert (await bench.request(ctx, rmap[key].address, code))[0] == Status.OK
        seen["timestamp before"] = (await bench.request(ctx, rmap["timestamp"].address))[1]
        ctx.set(sync.rst, 1)
        await bench.tick(ctx)
        await bench.tick(ctx)
        ctx.set(sync.rst, 0)
        await bench.tick(ctx)
        ctx.set(top.control.reg_read_address, control.register_address("kp", 1))   # the control's own port
        await bench.tick(ctx)                                                     # (its RAM: the next clock)
        seen["control kp"] = ctx.get(top.control.reg_read_data)
        seen["timestamp after"] = (await bench.request(ctx, rmap["timestamp"].address))[1]
        for key in written:
            seen[key] = await bench.request(ctx, rmap[key].address)

    sim = Simulator(m)
    sim.add_clock(1 / CLOCK_HZ, domain="sync")
    sim.add_testbench(bench_process)
    sim.run()
    assert {key: seen[key] for key in written} == {key: (Status.OK, code & MASK) for key, code in written.items()}
    assert seen["control kp"] == written["kp", 1]
    assert seen["timestamp after"] < seen["timestamp before"]


def test_refused_segment_statuses_map_the_reasons(paper_2r):
    """Segment refusals on the model: zero duration and an out-of-limits target are
    OUT_OF_RANGE, a full queue and an active reaction BUSY; segment_status names the reason."""
    robot, program, control, frontend, rmap, top = paper_2r
    model = BitExactTop(program, control, rmap)
    target, duration, status = rmap["segment_target", 0], rmap["segment_duration", 0], rmap["segment_status"]
    assert model.write(duration.address, 0) == Status.OUT_OF_RANGE
    assert model.read(status.address) == (Status.OK, 4)                      # REFUSE_DURATION
    assert model.write(target.address, rmap["position_max", 0].reset_code + 1) == Status.OK
    assert model.write(duration.address, 10_000) == Status.OUT_OF_RANGE
    assert model.read(status.address) == (Status.OK, 5)                      # REFUSE_POSITION
    assert model.write(target.address, 100) == Status.OK
    assert model.write(duration.address, 10_000) == Status.OK
    assert model.write(duration.address, 10_000) == Status.BUSY              # queue full
    assert model.read(status.address) == (Status.OK, 3)


def _reaction_run(reaction: int, *, fault_at: int | None = None, updates: int = 6):
    """The model and the HDL top with the collision (or fault) reaction ``reaction``: a few
    updates at rest, homed a quarter turn from 0 on joint 1 (where g(q) is large) with no motor
    current, so that the residual rises, the thresholds at their lowest codes; or the fault
    input raised before update ``fault_at``."""
    robot, program, control, frontend, rmap, top = build_top("paper-2r", CLOCK_HZ)
    model = BitExactTop(program, control, rmap)
    bench = HostBench(top, model, frontend.update_period_cycles, program.cycles_per_update() + control.cycles_bound)
    name = "collision_reaction" if fault_at is None else "fault_reaction"
    trace = []

    async def process(ctx):
        await bench.tick(ctx)
        while bench.updates < 1:
            await bench.tick(ctx)
        await bench.write(ctx, rmap[name], reaction)
        await bench.write(ctx, rmap["home_offset", 0], robot.joints[0].counts_per_joint_rev // 4)
        if fault_at is None:
            for j in range(robot.n_dof):
                reg = rmap["collision_threshold_nm", j]
                await bench.write(ctx, rmap["contact_threshold_nm", j], reg.min_code)
                await bench.write(ctx, reg, reg.min_code)
        while bench.updates < updates:
            if fault_at is not None and bench.updates == fault_at and not ctx.get(top.fault):
                await bench.between_updates(ctx)
                ctx.set(top.fault, 1)
                model.fault = True
                await bench.tick(ctx)
            trace.append((bench.updates, ctx.get(top.drive_enable), ctx.get(top.reaction)))
            await bench.tick(ctx)

    sim = Simulator(top)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(process)
    sim.run()
    assert [got for got, want in bench.outputs] == [want for got, want in bench.outputs]
    assert [got for what, reg, got, want in bench.log] == [want for what, reg, got, want in bench.log]
    return bench.outputs, trace


@pytest.mark.parametrize("reaction", [REACTION_CUT_TORQUE, REACTION_ZERO_G])
def test_drive_enable_follows_the_reaction(reaction):
    """A collision under cut-torque drops drive_enable (commands 0); under zero-g the drives
    stay enabled: HDL = model, update by update."""
    outputs, trace = _reaction_run(reaction)
    final = outputs[-1][0]
    commands, contact, collision, active, level, enable = final
    assert collision and active == reaction and level == 2
    if reaction == REACTION_CUT_TORQUE:
        assert not enable and commands == (0, 0)
        assert any(e for _, e, _ in trace) and not trace[-1][1]
    else:
        assert enable and all(e for _, e, _ in trace)


def test_fault_input_enters_the_fault_reaction():
    """The fault input's rise enters fault_reaction ("stop") at the next update; the drives
    stay enabled; HDL = model."""
    outputs, trace = _reaction_run(REACTION_STOP, fault_at=3)
    reactions = [got[3] for got, want in outputs]
    levels = [got[4] for got, want in outputs]
    assert reactions[:3] == [REACTION_NONE] * 3 or reactions[0] == REACTION_NONE
    assert reactions[-1] == REACTION_STOP and levels[-1] == 3
    assert all(e for _, e, _ in trace)


def test_parameters_checked_at_construction(paper_2r):
    """A period too short for the update path, and a map of another robot, are refused."""
    from jointguard.hdl.frontend import SensorFrontEnd
    from jointguard.hdl.top import JointGuardTop

    robot, program, control, frontend, rmap, top = paper_2r
    short = SensorFrontEnd.from_robot(robot, clock_hz=1_000_000, update_hz=1000.0)
    with pytest.raises(ValueError, match="update path needs"):
        JointGuardTop(short, program, control, rmap)
    ur5 = build_top("ur5", 8_000_000, make_top=False)
    with pytest.raises(ValueError, match="joints"):
        JointGuardTop(frontend, program, control, ur5[4])


@pytest.fixture(scope="module")
def paper_sheet_run():
    """paper-sheet with zero-g, the bit-exact observer and FPGA controller in the loop,
    recorded as analog signals; the update where the controller reacted."""
    from jointguard.host_tools.runs import fixed_point_observer, fpga_controller
    from jointguard.host_tools.top_sim import AnalogRecording
    from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings, run_loop
    from jointguard.sim.robot import load_robot

    settings = SimulationSettings.for_robot(load_robot("paper-2r"), scenario="paper-sheet", observer="fixed",
                                            reaction="zero-g")
    loop = ClosedLoop(settings, record_analog=True)
    observer = fixed_point_observer(loop)
    chosen = fpga_controller(loop, observer)
    loop.set_controller(*chosen)
    run_loop(loop, observer)
    controller = chosen[0]
    assert controller.reacting
    return (settings.robot, observer.program, controller, AnalogRecording.of_loop(loop),
            round(controller.reacted_at_s / loop.period))


def _window_requests(rmap, controller, start: int, settle: int) -> dict:
    """{update: [(address, word)]}: after update ``settle`` clear the flags and reset the
    reaction; after the next, re-offer the recording's running segments for their remaining
    updates (staged target, then the duration that pushes it)."""
    requests = {settle: [(rmap["clear_flags"].address, 1), (rmap["reaction_reset"].address, 1)]}
    offered = []
    for k, segments in controller.segments.items():
        for joint, target, duration in segments:
            if k <= start < k + duration:
                offered += [(rmap["segment_target", joint].address, target),
                            (rmap["segment_duration", joint].address, k + duration - (start + settle + 2))]
    requests[settle + 1] = offered
    return requests


def _replay_window(paper_sheet_run, before: int, after: int, settle: int):
    """Updates ``reacted − before`` .. ``reacted + after`` of the recorded run through the
    whole top at 1.25 MHz and through the bit-exact top.  The observer starts afresh in motion
    (a start-up residual that decays with 1/K); after ``settle`` updates the host clears the
    flags and resets the reaction, and in the next update re-offers the running segments for
    their remaining updates (bus writes)."""
    from jointguard.host_tools.top_sim import replay_top

    robot, program, controller, recording, reacted = paper_sheet_run
    start = reacted - before
    _, _, control, _, rmap, top = build_top("paper-2r", REPLAY_CLOCK_HZ, program=program, control=controller.config)
    requests = _window_requests(rmap, controller, start, settle)
    replay = replay_top(top, robot, recording, start=start, updates=before + after, requests=requests)
    assert replay.adc_violations == 0
    assert len(replay.hdl) == before + after
    assert replay.mismatches == 0
    assert [r[2] for r in replay.requests] == [r[3] for r in replay.requests]
    return replay


#: The replay's clock: the paper-2r update path (observer 904 + control bound 521 clocks) fits 2000
#: per update (and the clock period is a whole, even number of picoseconds, as cocotb's clock needs).
REPLAY_CLOCK_HZ = 2_000_000


def test_whole_top_matches_the_bit_exact_model_on_a_closed_loop_run(paper_sheet_run):
    """A recorded paper-sheet run (the bit-exact observer and controller in the loop, zero-g)
    replayed through the whole top — device models → front end → engine → control — for 16
    updates around the reaction: commands, flags, reaction and drive enable of every update
    equal the bit-exact top's on the front end's samples (0 mismatches).  The start-up
    residual latches the flags at once and zero-g is entered; the reset leaves it, and the
    still-high residual relatches the cleared flags before the controller's next look (no new
    rise: tracking goes on); the drives stay enabled."""
    replay = _replay_window(paper_sheet_run, before=8, after=8, settle=3)
    reactions = [out[3] for out in replay.hdl]
    assert reactions[:4] == [REACTION_ZERO_G] * 4 and reactions[5:] == [REACTION_NONE] * 11
    assert all(out[2] == 3 for out in replay.hdl)              # collision latched on both joints
    assert all(out[5] for out in replay.hdl)


@pytest.mark.slow
def test_whole_top_detects_the_recorded_collision(paper_sheet_run):
    """As above over 110 updates: the start-up residual has decayed when the host clears the
    flags (60 updates in), and the top detects the sheet itself and enters zero-g within 3
    updates of the loop's reaction; 0 mismatches with the bit-exact top throughout."""
    before = 90
    replay = _replay_window(paper_sheet_run, before=before, after=20, settle=60)
    reactions = [out[3] for out in replay.hdl]
    assert all(r == REACTION_NONE for r in reactions[62:before - 3])
    assert all(r == REACTION_ZERO_G for r in reactions[before + 3:])
    assert all(out[5] for out in replay.hdl)


def _icarus_window(paper_sheet_run, tmp_path, *, before: int, after: int, settle: int, twin_updates: int):
    """The window of :func:`_replay_window` on the top's Verilog on Icarus (cocotb,
    ``tests/cocotb_top.py``): the same device models' stimulus, the same host requests (homing
    and the reaction reset before the first update, as ``replay_top`` issues them).  Every
    update equals the bit-exact top fed with the samples the Verilog's front end produced, every
    request's status the model's; the first ``twin_updates`` updates (samples and outputs) equal
    the Amaranth simulation's (``replay_top``)."""
    from cocotb_support import homing_requests, icarus_top

    from jointguard.host_tools.top_sim import replay_top

    robot, program, controller, recording, reacted = paper_sheet_run
    start, updates = reacted - before, before + after
    *_, top = build_top("paper-2r", REPLAY_CLOCK_HZ, program=program, control=controller.config)
    window = _window_requests(top.register_map, controller, start, settle)
    requests = {-1: homing_requests(top, robot, recording, start), **window}
    got = icarus_top(top, robot, recording, start=start, updates=updates, requests=requests, work_dir=tmp_path)
    assert len(got["current_command"]) == updates
    print(f"paper-2r top on Icarus: {updates} updates, {got['mismatches']} mismatches, {int(got['sim_cycles'])} "
          f"cycles in {float(got['wall_s']):.1f} s ({got['run_s']:.1f} s with start-up)")
    assert got["mismatches"] == 0
    assert got["req_status"].tolist() == got["model_status"] and set(got["model_status"]) == {int(Status.OK)}
    # R conversions per update, none lost (the next period's may have started by the end)
    assert int(got["frames"]) // updates == top.frontend.schedule.oversampling
    *_, twin_top = build_top("paper-2r", REPLAY_CLOCK_HZ, program=program, control=controller.config)
    twin = replay_top(twin_top, robot, recording, start=start, updates=twin_updates,
                      requests={k: v for k, v in window.items() if k < twin_updates})
    for k in range(twin_updates):
        current, position, velocity, flags = twin.samples[k]
        assert (tuple(got["engine_current"][k]), tuple(got["engine_position"][k]), tuple(got["engine_velocity"][k]),
                tuple(got["sample_flags"][k])) == (current, position, velocity, flags), k
        assert tuple(got["residual"][k]) == twin.residuals[k][0], k
        assert (tuple(got["current_command"][k]), got["contact"][k], got["collision"][k], got["reaction"][k],
                got["reaction_level"][k], bool(got["drive_enable"][k])) == twin.hdl[k], k
    return got


@needs_icarus
def test_whole_top_on_icarus(paper_sheet_run, tmp_path):
    """The 16-update window of the Amaranth test above on Icarus: 0 mismatches with the
    bit-exact top, and the Amaranth simulation's samples and outputs on its first 4 updates;
    zero-g entered at once (the start-up residual), left at the host's reset, drives enabled."""
    got = _icarus_window(paper_sheet_run, tmp_path, before=8, after=8, settle=3, twin_updates=4)
    assert got["reaction"][:4].tolist() == [REACTION_ZERO_G] * 4 and set(got["reaction"][5:]) == {REACTION_NONE}
    assert all(got["drive_enable"])


@pytest.mark.slow
@needs_icarus
def test_whole_top_on_icarus_detects_the_recorded_collision(paper_sheet_run, tmp_path):
    """The 110-update window of the slow Amaranth test on Icarus: 0 mismatches with the
    bit-exact top; the sheet is detected (zero-g) after the host's clear."""
    before = 90
    got = _icarus_window(paper_sheet_run, tmp_path, before=before, after=20, settle=60, twin_updates=2)
    assert got["reaction"][-1] == REACTION_ZERO_G and all(got["reaction"][62:before - 3] == REACTION_NONE)
