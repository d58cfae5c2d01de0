"""Tests of host_tools/cxxrtl.py: the CXXRTL simulator against the Amaranth simulator and the bit-exact models.

The same testbench coroutines run on both simulators: a small probe design (signed and wide
ports, arrays, a struct port, every wait the interface offers, device-model-like processes)
gives the same trace cycle for cycle; the observer engine (paper-2r with register writes and
strobes, UR5, a recorded run around a collision), engine + joint control (the recorded
paper-sheet run with its reaction) give the Amaranth simulator's outputs and the bit-exact
models', with 0 mismatches.  (The whole FPGA top with the AD7476 and encoder device models on
CXXRTL against Amaranth and the bit-exact top: ``tests/test_verify.py``.)  Port sequences (one call into the model per sequence) give what the same operations give as a
testbench, on the probe and as the closed loop's update path (engine; engine + control), with
the one-evaluation clock edge and with the settled two-step edge alike.
Also: the fallback to Amaranth without a compiler, the model cache, the VCD window.
Compiled models go to one temporary cache per session (each design compiles once, 5-30 s).
"""

import re
import shutil

import numpy as np
import pytest
from amaranth.hdl import Cat, Module, Signal, signed
from amaranth.lib import data, wiring
from amaranth.lib.wiring import In, Out
from amaranth.sim import Simulator

from cocotb_support import (count_mismatches, engine_steps, engine_stimulus, flag_plan, model_outputs,
                            observer_program, outputs_as_results, record_run)
from configs import config_for
from jointguard.host_tools import cxxrtl
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.control_sim import model_engine_and_control, simulate_engine_and_control
from jointguard.host_tools.control_sim import EngineWithControl
from jointguard.host_tools.engine_sim import simulate_engine
from jointguard.host_tools.hdl_loop import SequencedUpdatePath
from jointguard.hdl.observer_engine import ObserverEngine
from jointguard.sim.robot import load_robot
from test_control_sim import collision_window, record
from test_observer_engine import model_outputs as engine_model_outputs
from test_observer_engine import random_steps

PERIOD = 1e-3


def _compiler_present() -> bool:
    try:
        cxxrtl.find_compiler()
    except cxxrtl.CompilerNotFound:
        return False
    return True


pytestmark = pytest.mark.skipif(not _compiler_present(), reason="no C++ compiler (g++, c++ or $CXX)")


# ------------------------------------------------------------------------------------ a probe design
class Probe(wiring.Component):
    """Signed and wide values, an array, a struct, registers and combinational outputs."""

    wide_in: In(signed(70))
    small: In(signed(5)).array(3)
    word: In(data.StructLayout({"x": 4, "y": signed(6)}))
    enable: In(1)
    count: Out(16)
    wide_out: Out(signed(71))
    total: Out(signed(8))
    mixed: Out(signed(7))
    count_bit3: Out(1)
    wide_reg: Out(signed(70))
    count_mix: Out(signed(20))

    def elaborate(self, platform):
        m = Module()
        with m.If(self.enable):
            m.d.sync += self.count.eq(self.count + 1)
        m.d.sync += self.wide_reg.eq(self.wide_in + self.count)
        m.d.comb += [self.wide_out.eq(self.wide_in * 2 + self.small[0]),
                     self.total.eq(self.small[0] + self.small[1] + self.small[2]),
                     self.mixed.eq(self.word.x + self.word.y),
                     self.count_bit3.eq(self.count[3]),
                     # combinational on a register and an input: stale values after an edge show here
                     self.count_mix.eq(self.count * 3 - self.small[1] + (self.count > 10))]
        return m


def probe_trace(simulator: str, dut=None) -> list:
    """The same testbench and process on ``simulator``: what they saw, in order."""
    dut = dut if dut is not None else Probe()
    trace = []

    def look(ctx, label):
        trace.append((label, ctx.get(dut.count), ctx.get(dut.wide_out), ctx.get(dut.total), ctx.get(dut.mixed),
                      ctx.get(dut.wide_reg), ctx.get(dut.count_bit3), ctx.get(dut.word)["y"], ctx.get(dut.count_mix)))

    async def toggler(ctx):
        # a process: sets at every edge, seen by the registers at the next one
        value = 0
        async for _clk, _rst, count in ctx.tick().sample(dut.count):
            value = (value + count) % 16 - 8
            ctx.set(dut.small[2], value)

    # (one signal per wait: Amaranth wakes a wait on several signals once per delta cycle in
    # which one of them changes, CXXRTL once per settled change; see the module docstring)
    async def count_watcher(ctx):
        while True:
            count, = await ctx.changed(dut.count)
            trace.append(("count changed", count))

    async def edge_watcher(ctx):
        while True:
            rose, count = await ctx.posedge(dut.count_bit3).sample(dut.count)
            trace.append(("bit 3 rose", bool(rose), count))

    async def bench(ctx):
        ctx.set(dut.wide_in, -(1 << 68) + 12345)
        ctx.set(dut.small[0], -16)
        ctx.set(dut.small[1], 15)
        ctx.set(dut.word, {"x": 15, "y": -32})
        look(ctx, "comb before any edge")
        ctx.set(dut.enable, 1)
        await ctx.tick()
        look(ctx, "tick")
        _clk, _rst, before = await ctx.tick().sample(dut.count)
        trace.append(("sampled", before))
        look(ctx, "after sample")
        values = await ctx.tick().sample(dut.count, dut.wide_reg).until(dut.count_bit3)
        trace.append(("until", *values))
        look(ctx, "after until")
        await ctx.tick().repeat(5)
        look(ctx, "after repeat")
        ctx.set(dut.enable, 0)
        ctx.set(dut.wide_in, (1 << 69) - 1)
        look(ctx, "set then get")
        for _ in range(3):
            await ctx.tick()
            look(ctx, "held")
        ctx.set(dut.enable, 1)
        await ctx.tick().until(dut.count == 20)
        look(ctx, "until expression")
        await ctx.tick().until(dut.count_bit3)
        look(ctx, "until port")

    sim = cxxrtl.make_simulator(dut, simulator)
    sim.add_clock(1e-6)
    sim.add_process(toggler)
    sim.add_process(count_watcher)
    sim.add_process(edge_watcher)
    sim.add_testbench(bench)
    sim.run()
    return trace


def test_probe_same_trace_cycle_for_cycle():
    """Every kind of wait, signed and wide values, array members and a struct port: the
    CXXRTL simulator sees what the Amaranth simulator sees, in the same order."""
    amaranth = probe_trace("amaranth")
    compiled = probe_trace("cxxrtl")
    assert compiled == amaranth
    labels = [entry[0] for entry in amaranth]
    assert "count changed" in labels and labels.count("bit 3 rose") == 2 and labels[-1] == "until port"
    first = amaranth[0]
    assert first[2] == 2 * (-(1 << 68) + 12345) - 16 and first[3] == -1 and first[4] == 15 - 32


def test_expressions_and_non_ports():
    """``ctx.get`` of an expression of ports is evaluated as Amaranth would; a signal that is not
    a port is refused with a message that says so."""
    dut = Probe()
    seen = {}

    async def bench(ctx):
        ctx.set(dut.small[0], -3)
        ctx.set(dut.small[1], 7)
        seen["expression"] = ctx.get(dut.small[0] * dut.small[1] - 1)
        seen["compare"] = ctx.get(dut.small[0] < dut.small[1])
        seen["concat"] = ctx.get(Cat(dut.small[0], dut.small[1]))
        ctx.get(Signal(4, name="internal"))

    sim = cxxrtl.CxxrtlSimulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    with pytest.raises(ValueError, match=r"\(sig internal\) is not a port of Probe"):
        sim.run()
    assert seen == {"expression": -22, "compare": 1, "concat": (7 << 5) | (-3 & 31)}


# ------------------------------------------------------------------------------------ the model cache
def test_cache_hit_does_not_compile(tmp_path, monkeypatch):
    """A second build of the same design comes from the cache: no Yosys, no compiler; a changed
    design is a new entry."""
    first = cxxrtl.build_model(Probe(), cache_dir=tmp_path)
    assert not first.cached and first.library.exists() and first.build_s > 0

    def refuse(*args, **kwargs):
        raise AssertionError("the compiler was invoked on a cache hit")

    monkeypatch.setattr(cxxrtl, "_compile", refuse)
    second = cxxrtl.build_model(Probe(), cache_dir=tmp_path)
    assert second.cached and second.key == first.key and second.library == first.library
    assert second.build_s == 0.0

    class Other(Probe):
        def elaborate(self, platform):
            m = super().elaborate(platform)
            m.d.sync += self.wide_reg.eq(self.wide_in - 1)
            return m
    with pytest.raises(AssertionError, match="compiler was invoked"):
        cxxrtl.build_model(Other(), cache_dir=tmp_path)


def test_cache_directory_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(cxxrtl.CACHE_ENV, str(tmp_path / "mine"))
    assert cxxrtl.default_cache_dir() == tmp_path / "mine"
    monkeypatch.delenv(cxxrtl.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cxxrtl.default_cache_dir() == tmp_path / "xdg" / "jointguard" / "cxxrtl"


def test_no_compiler_falls_back_to_amaranth(monkeypatch):
    """CXX names a compiler that does not exist: one warning naming it, then the Amaranth
    simulator, whose results are the bit-exact model's."""
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    program = compile_observer(load_robot("paper-2r"), config_for(load_robot("paper-2r"), PERIOD))
    steps = random_steps(program, 3, seed=4, writes=False)
    with pytest.warns(RuntimeWarning, match=r"cxxrtl: C\+\+ compiler CXX='/nonexistent/c\+\+' not found; using "
                                            r"the Amaranth simulator") as caught:
        got, _ = simulate_engine(program, steps, simulator="cxxrtl")
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    want = engine_model_outputs(program, steps)
    assert [g.residual_codes for g in got] == [w.residual_codes for w, _, _ in want]


def test_unknown_simulator_is_refused():
    with pytest.raises(ValueError, match="simulator 'verilator'; expected one of amaranth, cxxrtl"):
        cxxrtl.make_simulator(None, "verilator")


# ------------------------------------------------------------------------------------ port sequences
def _probe_script():
    """Operations as (kind, port or value): the same on a sequence and as a testbench."""
    dut = Probe()
    return dut, [("set", dut.wide_in, -(1 << 40) + 7), ("set", dut.small[0], -16), ("set", dut.small[1], 15),
                 ("get", dut.count_mix), ("set", dut.enable, 1), ("tick", 1), ("get", dut.count),
                 ("get", dut.mixed), ("get", dut.count_mix), ("until", dut.count_bit3), ("get", dut.count),
                 ("get", dut.total), ("tick", 5), ("get", dut.count_mix), ("set", dut.enable, 0),
                 ("set", dut.small[1], -3), ("get", dut.count_mix), ("tick", 2), ("get", dut.count),
                 ("set", dut.enable, 1), ("until", dut.count_bit3), ("get", dut.count), ("get", dut.total)]


def _probe_by_testbench(simulator):
    dut, script = _probe_script()
    seen = []

    async def bench(ctx):
        for kind, target, *value in script:
            if kind == "set":
                ctx.set(target, value[0])
            elif kind == "get":
                seen.append(ctx.get(target))
            elif kind == "tick":
                await ctx.tick().repeat(target)
            else:
                await ctx.tick().until(target)

    sim = cxxrtl.make_simulator(dut, simulator)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    return seen


def _probe_by_sequence(fast: bool):
    dut, script = _probe_script()
    sim = cxxrtl.CxxrtlSimulator(dut)
    sim._glue.fast = int(fast)
    seq = sim.sequence()
    inputs = []
    for kind, target, *value in script:
        if kind == "set":
            seq.set(target)                 # from the run's inputs
            inputs.append(value[0])
        elif kind == "get":
            seq.get(target)
        elif kind == "tick":
            seq.tick(target)
        else:
            seq.until(target, 100)
    return seq.run(inputs), sim


def test_port_sequence_is_the_testbench():
    """The probe's operations as one sequence (one evaluation per edge, and two) read what the
    same operations read as a testbench on the Amaranth simulator; an ``until`` that does not
    come is an error naming the port and the cycle budget."""
    want = _probe_by_testbench("amaranth")
    fast, sim = _probe_by_sequence(True)
    slow, _ = _probe_by_sequence(False)
    assert fast == want and slow == want
    assert sim._glue.fast == 1 and cxxrtl.CxxrtlSimulator(Probe())._glue.fast == 1    # the design converges
    seq = sim.sequence()
    seq.set(sim.component.enable, 0)
    seq.until(sim.component.enable, 50)
    with pytest.raises(RuntimeError, match=r"'enable' did not become non-zero within 50 cycles"):
        seq.run()
    with pytest.raises(ValueError, match="'wide_out' is 71 bits wide"):
        sim.sequence().get(sim.component.wide_out)


def test_port_sequence_sink_captures_a_stream():
    """A sink keeps the payload (any width) of every edge where ``valid`` was high before it."""
    dut = Probe()
    sim = cxxrtl.CxxrtlSimulator(dut)
    seq = sim.sequence()
    seq.set(dut.enable, 1)
    seq.set(dut.wide_in, -5)
    seq.capture(dut.count_bit3, dut.wide_reg)
    seq.tick(20, capture=True)
    seq.run()
    # count_bit3 is high for counts 8..15 (before edges 8..15); wide_reg then holds -5 + count - 1
    assert [c for c, _ in seq.captured] == list(range(8, 16))
    assert [v for _, v in seq.captured] == [-5 + c - 1 for c in range(8, 16)]        # (positive: raw bits)


def test_sequenced_update_path_is_the_testbench(paper_sheet):
    """The closed loop's update path as port sequences gives the testbenches' outputs, update by
    update: engine + control on the paper-sheet collision window (restart, clear, reaction reset,
    segments; cycle counts too) and the engine alone with register writes, clears and restarts."""
    rec = paper_sheet
    steps, hold, _offered = collision_window(rec)
    want, want_info = simulate_engine_and_control(rec.program, rec.config, steps, hold_counts=hold,
                                                  simulator="cxxrtl")
    for fast in (1, 0):
        sim = cxxrtl.CxxrtlSimulator(EngineWithControl(rec.program, rec.config))
        sim._glue.fast = fast
        path = SequencedUpdatePath(sim, rec.program, hold_counts=hold)
        got = [path.step(step) for step in steps]
        assert got == want
        assert path.info["cycles"] == want_info["cycles"] and path.info["control_cycles"] == want_info["control_cycles"]
    robot = load_robot("paper-2r")
    program = compile_observer(robot, config_for(robot, PERIOD, friction_kind="stribeck", rest_friction="stiction",
                                                 contact_threshold_nm=5.0, collision_threshold_nm=40.0))
    engine_steps_ = random_steps(program, 120, seed=3)
    want, want_info = simulate_engine(program, engine_steps_, simulator="cxxrtl")
    path = SequencedUpdatePath(cxxrtl.CxxrtlSimulator(ObserverEngine.from_program(program)), program)
    assert [path.step(step) for step in engine_steps_] == want
    written = [status for step, status in zip(engine_steps_, want_info["reg_status"]) if step.writes]
    assert path.info["reg_status"] == written and path.info["cycles"] == want_info["cycles"]


def _loop_columns(observer: str, scenario: str, duration_s: float):
    from jointguard.host_tools.runs import simulate_run
    from jointguard.sim.closed_loop import SimulationSettings
    settings = SimulationSettings.for_robot(load_robot("paper-2r"), scenario=scenario, observer=observer,
                                            reaction="zero-g", duration_s=duration_s)
    result = simulate_run(settings, simulator="cxxrtl")
    return result.summary, result.series


#: Recorded differently by the two observers' loop adapters (not by the gateware): the HDL loop
#: records the update at which a flag rose, the bit-exact loop the latched flag; compared by
#: their first rise.
_FLAG_COLUMNS = ("contact_flag", "collision_flag")


def _assert_same_run(a, b) -> None:
    (summary_a, columns_a), (summary_b, columns_b) = a, b
    assert columns_a.keys() == columns_b.keys()
    for key in columns_a:
        if key in _FLAG_COLUMNS:
            rise_a, rise_b = np.asarray(columns_a[key]).any(axis=1), np.asarray(columns_b[key]).any(axis=1)
            assert rise_a.any() == rise_b.any() and np.argmax(rise_a) == np.argmax(rise_b), key
            continue
        floats = np.asarray(columns_a[key]).dtype.kind == "f"
        assert np.array_equal(columns_a[key], columns_b[key], equal_nan=floats), key
    assert {k: v for k, v in summary_a.items() if k != "observer"} == \
        {k: v for k, v in summary_b.items() if k != "observer"}


def test_hdl_loop_on_cxxrtl_is_the_bit_exact_loop():
    """``simulate --observer hdl`` on CXXRTL (engine + FPGA controller as port sequences) runs
    the paper-sheet scenario through its collision and reaction exactly as ``--observer fixed``
    (the bit-exact models): the same time series, column by column (the flags by their first
    rise: see ``_FLAG_COLUMNS``), and the same summary."""
    hdl, fixed = _loop_columns("hdl", "paper-sheet", 2.3), _loop_columns("fixed", "paper-sheet", 2.3)
    assert hdl[0]["detected"] and hdl[0]["controller"] == "fpga"
    _assert_same_run(hdl, fixed)


@pytest.mark.slow
def test_hdl_loop_engine_alone_on_cxxrtl_is_the_bit_exact_loop():
    """The engine alone in the loop (random excitation keeps the float controller): the same
    time series as the bit-exact observer's loop.  Slow: one more design to compile."""
    _assert_same_run(_loop_columns("hdl", "random-hit", 1.0), _loop_columns("fixed", "random-hit", 1.0))


# ------------------------------------------------------------------------------------ the engine
def _engine_mismatches(program, steps, got) -> int:
    want = engine_model_outputs(program, steps)
    return sum((g.residual_codes, g.contact, g.collision, g.torque_enable) !=
               (w.residual_codes, w.contact, w.collision, w.torque_enable) for g, (w, _, _) in zip(got, want)) \
        + abs(len(got) - len(want))


@pytest.mark.parametrize("robot_name,count,amaranth_count", [("paper-2r", 300, 30), ("ur5", 60, 3)])
def test_engine_matches_amaranth_and_bit_exact(robot_name, count, amaranth_count):
    """Random inputs with register writes (accepted and refused), clears and restarts: CXXRTL's
    outputs and register statuses equal the Amaranth simulator's and the bit-exact model's."""
    robot = load_robot(robot_name)
    program = compile_observer(robot, config_for(robot, PERIOD, friction_kind="stribeck", rest_friction="stiction",
                                                 contact_threshold_nm=5.0, collision_threshold_nm=40.0))
    steps = random_steps(program, count, seed=11)
    got, info = simulate_engine(program, steps, simulator="cxxrtl")
    assert _engine_mismatches(program, steps, got) == 0
    assert all(c == program.cycles_per_update() for c in info["cycles"])
    want = engine_model_outputs(program, steps)
    assert any(s != (0, 0) for s in info["reg_status"])          # refused writes were seen
    assert info["reg_status"][-1] == (want[-1][1], want[-1][2])
    reference, ref_info = simulate_engine(program, steps[:amaranth_count])
    assert got[:amaranth_count] == reference and info["reg_status"][:amaranth_count] == ref_info["reg_status"]


@pytest.fixture(scope="module")
def paper_2r_run():
    robot = load_robot("paper-2r")
    return robot, observer_program(robot), record_run(robot, 3000)     # the cocotb tests' run


def replay_engine(program, recording, *, start: int, updates: int, clear_at: int, simulator: str = "cxxrtl"):
    """The recorded engine inputs of ticks ``start .. start + updates`` with the cocotb tests'
    strobes (flags cleared at ``clear_at``, thresholds between the residual there and the peak
    after): (results, the bit-exact model's, simulate_engine's info)."""
    window = slice(start, start + updates)
    strobes = flag_plan(program, recording.current[window], recording.position[window],
                        recording.velocity[window], clear_at)
    stimulus = engine_stimulus(recording, updates, start=start, strobes=strobes)
    got, info = simulate_engine(program, engine_steps(stimulus), simulator=simulator)
    want = model_outputs(program, recording.current[window], recording.position[window],
                         recording.velocity[window], strobes)
    return outputs_as_results(got), want, info


def test_engine_recorded_run_around_the_collision(paper_2r_run):
    """The recorded paper-2r run around its collision (the cocotb test's window and strobes):
    0 mismatches against the bit-exact model; the flags are released, then latch."""
    _robot, program, recording = paper_2r_run
    results, want, info = replay_engine(program, recording, start=1900, updates=200, clear_at=60)
    assert count_mismatches(results, want) == 0 and len(results["residual"]) == 200
    assert results["torque_enable"][60] == 1 and (results["contact"][60:] != 0).any()
    assert results["torque_enable"][-1] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name, updates", [("paper-2r", 100_000), ("ur5", 10_000)])
def test_engine_long(name, updates):
    """The long recorded runs of the Icarus tests on CXXRTL: 100,000 updates of the 2R arm (100 s,
    collision at 60 s), 10,000 of the UR5: 0 mismatches against the bit-exact model."""
    robot = load_robot(name)
    program = observer_program(robot)
    results, want, info = replay_engine(program, record_run(robot, updates), start=0, updates=updates, clear_at=200)
    assert len(results["residual"]) == updates
    assert count_mismatches(results, want) == 0
    assert all(c == program.cycles_per_update() for c in info["cycles"])


# ------------------------------------------------------------------------------------ engine + control
@pytest.fixture(scope="module")
def paper_sheet():
    return record("paper-2r")


def test_engine_and_control_around_the_collision(paper_sheet):
    """Engine + joint control on 300 updates around the paper-sheet collision (restart, release,
    segments re-offered, contact, collision, zero-g): the bit-exact models' commands; the
    first updates of the run equal the Amaranth simulation's outputs, cycle counts included."""
    rec = paper_sheet
    steps, hold, offered = collision_window(rec)
    expected = model_engine_and_control(rec.program, rec.config, steps, hold_counts=hold)
    outputs, info = simulate_engine_and_control(rec.program, rec.config, steps, hold_counts=hold,
                                                simulator="cxxrtl")
    got = [o.current_codes for o in outputs]
    assert sum(g != tuple(w) for g, w in zip(got, expected)) == 0 and len(got) == len(expected)
    assert [o.segment_statuses for o in outputs][61] == (0, 0) and len(offered) == 2
    assert outputs[-1].reaction != 0 and not outputs[-1].engine.torque_enable

    start = list(rec.steps(0, 8))
    mine = simulate_engine_and_control(rec.program, rec.config, start, hold_counts=rec.hold_counts,
                                       simulator="cxxrtl")
    theirs = simulate_engine_and_control(rec.program, rec.config, start, hold_counts=rec.hold_counts)
    assert mine == theirs
    assert np.array_equal(np.array([o.current_codes for o in mine[0]]), rec.command[:8])


# ------------------------------------------------------------------------------------ VCD
def test_vcd_window(tmp_path, paper_2r_run):
    """A VCD of cycles 700-800 of an engine run: GTKWave's format, the ports in it, every time
    stamp inside the window (1 µs clock: 10^6 ps per cycle)."""
    _robot, program, _recording = paper_2r_run
    steps = random_steps(program, 3, seed=5, writes=False)
    path = tmp_path / "window.vcd"
    got, _ = simulate_engine(program, steps, simulator="cxxrtl", vcd_path=path, vcd_window=(700, 800))
    assert _engine_mismatches(program, steps, got) == 0
    text = path.read_text()
    assert "$timescale 1 ps $end" in text and "$enddefinitions" in text
    for name in ("done", "residual__0", "update", "clk", "current__1"):
        assert re.search(rf"^\$var (wire|reg) \d+ \S+ {re.escape(name)} \$end$", text, re.M), name
    times = [int(t) for t in re.findall(r"^#(\d+)$", text, re.M)]
    assert times and min(times) == 700 * 10 ** 6 and max(times) == 799 * 10 ** 6 + 5 * 10 ** 5
    assert len(times) == 200
