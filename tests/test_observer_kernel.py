"""Tests of host_tools/observer_kernel.py: the compiled observer step equals the generated Python
step bit for bit (outputs, flags, state, parameters) over thousands of updates of both robots,
with extreme input codes, restarts, parameter writes and state pokes; its sin/cos unit equals
``hdl.sincos.cordic_sincos`` (every phase of small parameter sets, random and edge phases of the
programs' and of a set that needs __int128); the buffer reads and writes as lists; refusals
fall back to the Python step; the cache and the switches."""

import dataclasses

import numpy as np
import pytest

from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, FixedPointRangeError
from jointguard.host_tools import bitexact, observer_kernel
from jointguard.host_tools.bitexact import BitExactObserver, ObserverOutputs
from jointguard.host_tools.compiler import compile_observer
from jointguard.host_tools.cxxrtl import CompilerNotFound, find_compiler
from jointguard.hdl.sincos import CordicParameters, cordic_sincos
from jointguard.host_tools.observer_kernel import (Int64Registers, KernelUnavailable, ObserverKernel, c_source,
                                                   cordic_c_source, cordic_codes)
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import load_robot
from configs import config_for

try:
    find_compiler()
except CompilerNotFound as error:
    pytest.skip(f"no C++ compiler: {error}", allow_module_level=True)

PERIOD = 1e-3
FORMATS = (CURRENT_A, POSITION_COUNTS, VELOCITY_CPS)
#: (robot, integration, friction kind, rest rule, friction compensation, motion thresholds)
VARIANTS = [("paper-2r", "exact", "paper", "model", "integrand", False),
            ("paper-2r", "euler", "stribeck", "stiction", "integrand", False),
            ("paper-2r", "exact", "sigmoid", "model", "comparison", True),
            ("ur5", "exact", "stribeck", "stiction", "integrand", False),
            ("ur5", "euler", "sigmoid", "model", "integrand", True)]

_programs: dict = {}


def program_for(name, integration="exact", kind="paper", rest="model", compensation="integrand", motion=False):
    key = (name, integration, kind, rest, compensation, motion)
    if key not in _programs:
        robot = load_robot(name)
        config = config_for(robot, PERIOD, integration=integration, friction_kind=kind, rest_friction=rest,
                            friction_compensation=compensation)
        if motion:
            n = robot.n_dof
            config = config.with_motion_thresholds(
                np.column_stack([config.contact_threshold_nm, [0.5] * n, [0.05] * n]),
                np.column_stack([config.collision_threshold_nm, [1.0] * n, [0.1] * n]))
        _programs[key] = compile_observer(robot, config, dynamics=Dynamics(robot))
    return _programs[key]


def random_codes(rng, n):
    """Input codes over each format's whole range, a fifth of them at its ends or zero."""
    codes = []
    for fmt in FORMATS:
        values = rng.integers(fmt.min_int, fmt.max_int + 1, n)
        pick = rng.random(n)
        values[pick < 0.2] = rng.choice([fmt.min_int, fmt.max_int, 0, -1, 1], n)[pick < 0.2]
        codes.append([int(v) for v in values])
    return codes


def state_addresses(program):
    return program.state_registers["residual"] + program.state_registers["momentum_prev"]


def edge_phases(params):
    """Phase codes at and next to every quadrant and octant boundary, and codes beyond one turn
    (negative ones too: both sides take them modulo 2^P)."""
    p = params.phase_bits
    quarter, eighth = 1 << (p - 2), 1 << (p - 3)
    phases = {q * quarter + offset for q in range(4) for base in (0, eighth, quarter)
              for offset in (base - 2, base - 1, base, base + 1, base + 2)}
    return sorted(phases | {(1 << p) - 1, 1 << p, (1 << p) + 1, -1, -quarter, (1 << 62) + 12345, -(1 << 62)})


def assert_sincos_equal(params, phases, got):
    expected = [cordic_sincos(int(phase), params) for phase in phases]
    bad = [(int(phase), tuple(g), e) for phase, g, e in zip(phases, got.tolist(), expected) if tuple(g) != e]
    assert not bad, f"{len(bad)} of {len(phases)} phases differ, first {bad[:3]}"


def test_program_sincos_unit_equals_cordic_sincos():
    """The kernel's own sin/cos unit, for the parameters of every program the tests compile
    (P = 32 > 20: random phases over the turn, and the edges)."""
    rng = np.random.default_rng(21)
    seen = set()
    for variant in VARIANTS:
        program = program_for(*variant)
        if program.cordic in seen:
            continue
        seen.add(program.cordic)
        assert "int64_t x = " in c_source(program)        # the programs' bounds fit int64
        phases = np.concatenate([rng.integers(0, 1 << program.cordic.phase_bits, 40_000),
                                 np.array(edge_phases(program.cordic), dtype=np.int64)])
        assert_sincos_equal(program.cordic, phases, ObserverKernel(program).sincos_codes(phases))
    assert seen


@pytest.mark.parametrize("params", [CordicParameters.for_word(16),
                                    pytest.param(CordicParameters.for_word(24), marks=pytest.mark.slow),
                                    CordicParameters(phase_bits=14, out_frac_bits=9, iterations=7,
                                                     angle_frac_bits=15, guard_bits=1)],
                         ids=["word16", "word24", "guard1"])
def test_cordic_every_phase(params):
    """Every phase code of parameter sets with P <= 20 (the engine's defaults for 16- and 24-bit
    words, one with a single guard bit and few rotations).  Slow: P = 20, 2^20 phases through
    the Python model (8 s)."""
    phases = np.arange(1 << params.phase_bits, dtype=np.int64)
    assert_sincos_equal(params, phases, cordic_codes(params, phases))


def test_wide_cordic_uses_int128_and_too_wide_is_refused():
    """x, y and z beyond int64 are held in __int128, still equal to cordic_sincos; beyond
    __int128 the generator refuses."""
    wide = CordicParameters(phase_bits=60, out_frac_bits=61, iterations=60, angle_frac_bits=64)
    source = cordic_c_source(wide)
    assert "jg_wide x = " in source and "jg_wide z = " in source
    rng = np.random.default_rng(4)
    phases = np.concatenate([rng.integers(0, 1 << 60, 3000), np.array(edge_phases(wide), dtype=np.int64)])
    assert_sincos_equal(wide, phases, cordic_codes(wide, phases))
    with pytest.raises(KernelUnavailable, match="CORDIC x, y"):
        cordic_c_source(CordicParameters(phase_bits=60, out_frac_bits=122, iterations=60, angle_frac_bits=64))
    with pytest.raises(KernelUnavailable, match="angle_frac_bits = 65"):
        cordic_c_source(CordicParameters(phase_bits=60, out_frac_bits=61, iterations=60, angle_frac_bits=65))


@pytest.mark.parametrize("variant", VARIANTS, ids=["-".join(map(str, v)) for v in VARIANTS])
def test_compiled_step_equals_python_step(variant):
    program = program_for(*variant)
    fast, reference = BitExactObserver(program, compiled=True), BitExactObserver(program, compiled=False)
    assert fast.kernel is not None and reference.kernel is None
    rng = np.random.default_rng(11)
    n = program.n_dof
    updates = 3000 if n <= 2 else 1500
    flags_seen = 0
    for k in range(updates):
        roll = rng.random()
        if roll < 0.01:
            fast.restart()
            reference.restart()
        elif roll < 0.05:                      # a run-time register anywhere in (or just out of) its range
            spec = program.params[int(rng.integers(len(program.params)))]
            code = int(rng.choice([spec.min_code, spec.max_code, spec.max_code + 1, spec.min_code - 1,
                                   rng.integers(spec.min_code, spec.max_code + 1)]))
            assert fast.write_register(spec.address, code) == reference.write_register(spec.address, code)
        elif roll < 0.06:
            fast.clear()
            reference.clear()
        codes = random_codes(rng, n)
        got, expected = fast.update(*codes), reference.update(*codes)
        assert got == expected, (k, codes)
        assert fast.flags == reference.flags and fast.params == reference.params
        flags_seen |= fast.flags
    assert fast.registers == reference.registers and fast.updates == reference.updates == updates
    assert fast.kernel.refused == 0          # every update ran in C
    assert flags_seen                        # some comparisons fired (most did not)


@pytest.mark.parametrize("name", ["paper-2r", "ur5"])
def test_state_pokes_and_checked_updates(name):
    """The state registers written directly between updates (at the ends of their words), and
    update_checked mixed with update on one model: the two steps agree."""
    program = program_for(name, kind="stribeck", rest="stiction")
    fast, reference = BitExactObserver(program, compiled=True), BitExactObserver(program, compiled=False)
    rng = np.random.default_rng(5)
    n = program.n_dof
    state = state_addresses(program)
    limit = 1 << (program.word_width - 1)
    for k in range(400):
        if k % 7 == 3:
            address = int(rng.choice(state))
            code = int(rng.choice([limit - 1, -limit, 0, int(rng.integers(-limit, limit))]))
            fast.registers[address] = reference.registers[address] = code
        codes = random_codes(rng, n)
        if k % 11 == 5:
            # in-format state: the checked interpreter must not raise; both fill the whole file
            fast.restart()
            reference.restart()
            got, expected = fast.update_checked(*codes), reference.update_checked(*codes)
        else:
            got, expected = fast.update(*codes), reference.update(*codes)
        assert got == expected, k
        assert fast.registers == reference.registers
    assert fast.kernel.refused < 400


def test_refused_update_runs_the_python_step():
    """A value beyond int64 (a state code no format allows) makes the kernel change nothing and
    the Python step run that update: the same results as unbounded integers."""
    program = program_for("paper-2r")
    fast, reference = BitExactObserver(program, compiled=True), BitExactObserver(program, compiled=False)
    codes = [[100, -100], [5000, -5000], [2000, -3000]]
    fast.update(*codes)
    reference.update(*codes)
    address = program.state_registers["residual"][0]
    for extreme in (-(1 << 63), (1 << 63) - 1):         # d − r leaves int64 one way or the other
        fast.registers[address] = reference.registers[address] = extreme
        assert fast.update(*codes) == reference.update(*codes)   # a refused update ran in Python from the same state
        assert fast.registers == reference.registers
    assert fast.kernel.refused == 1


def test_bad_inputs_are_refused_like_the_python_step():
    program = program_for("ur5")
    fast, reference = BitExactObserver(program, compiled=True), BitExactObserver(program, compiled=False)
    n = program.n_dof
    good = [[0] * n, [0] * n, [0] * n]
    for which, fmt in enumerate(FORMATS):
        for code in (fmt.max_int + 1, fmt.min_int - 1, 1 << 64, -(1 << 70)):
            bad = [list(c) for c in good]
            bad[which][n - 1] = code
            for model in (fast, reference):
                with pytest.raises(FixedPointRangeError, match=str(code)):
                    model.update(*bad)
    with pytest.raises(ValueError, match="expected 6"):
        fast.update([0] * (n - 1), [0] * n, [0] * n)
    assert fast.updates == 0 and fast.registers == reference.registers
    # numpy integers and floats are taken as int() takes them
    rng = np.random.default_rng(2)
    for _ in range(50):
        codes = random_codes(rng, n)
        as_array = [np.array(c, dtype=np.int64) for c in codes]
        as_float = [[c + 0.75 if c >= 0 else c - 0.25 for c in codes[0]], codes[1], codes[2]]
        truncated = [[int(c) for c in as_float[0]], codes[1], codes[2]]
        assert fast.update(*as_array) == reference.update(*codes)
        assert fast.update(*as_float) == reference.update(*truncated)
    assert fast.kernel.refused == 3 * 4 + 1       # the bad codes and the short list only
    codes = random_codes(rng, n)
    assert fast.update(*(iter(c) for c in codes)) == reference.update(*(iter(c) for c in codes))
    assert fast.kernel.refused == 3 * 4 + 2 and fast.registers == reference.registers


def test_outputs_are_the_dataclass_its_constructor_gives():
    """The outputs both steps build without ObserverOutputs' __init__ are what it builds: equal,
    the same fields and repr, frozen; N·m as Python's int * float."""
    program = program_for("ur5")
    rng = np.random.default_rng(9)
    for compiled in (True, False):
        model = BitExactObserver(program, compiled=compiled)
        for _ in range(20):
            out = model.update(*random_codes(rng, program.n_dof))
            built = ObserverOutputs(**{f.name: getattr(out, f.name) for f in dataclasses.fields(ObserverOutputs)})
            assert out == built and repr(out) == repr(built) and dataclasses.asdict(out) == dataclasses.asdict(built)
            assert out.residual_nm == tuple(c * program.residual_format.lsb for c in out.residual_codes)
            assert out.gravity_nm == tuple(c * program.gravity_format.lsb for c in out.gravity_codes)
        with pytest.raises(dataclasses.FrozenInstanceError):
            out.residual_codes = ()


def test_registers_behave_as_lists():
    program = program_for("paper-2r")
    model = BitExactObserver(program, compiled=True)
    assert isinstance(model.params, Int64Registers)
    assert model.params == program.initial_params() and list(model.registers) == list(program.register_init)
    assert program.initial_params() == model.params and tuple(model.params) == tuple(program.initial_params())
    assert len(model.params) == len(program.params) and model.params[:2] == program.initial_params()[:2]
    model.params[3] = -7
    assert model.params[3] == -7 and model.kernel.buffer[model.kernel.layout.params + 3] == -7
    with pytest.raises(OverflowError, match="int64"):
        model.registers[0] = 1 << 63
    with pytest.raises(ValueError, match="resize"):
        model.params[0:2] = [1]
    model.params = program.initial_params()
    assert model.params == program.initial_params() and model.params != [0] * len(program.params)
    with pytest.raises(ValueError, match="resize"):
        model.params = [0]


def test_switches_and_unavailable_programs(monkeypatch, tmp_path):
    program = program_for("paper-2r")
    assert BitExactObserver(program).kernel is not None
    monkeypatch.setenv("JOINTGUARD_NO_JIT", "1")
    assert BitExactObserver(program).kernel is None
    assert BitExactObserver(program, compiled=True).kernel is not None
    monkeypatch.delenv("JOINTGUARD_NO_JIT")
    wide = dataclasses.replace(program, alu_width=127)
    with pytest.raises(KernelUnavailable, match="ALU 127 bits"):
        c_source(wide)
    assert BitExactObserver(wide).kernel is None
    with pytest.raises(KernelUnavailable):
        BitExactObserver(wide, compiled=True)
    monkeypatch.setenv("CXX", "no-such-compiler-jg")
    observer_kernel._libraries.clear()
    assert BitExactObserver(program).kernel is None
    with pytest.raises(KernelUnavailable, match="no-such-compiler-jg"):
        ObserverKernel(program)
    # a compiler that fails: a warning, and the Python step goes on
    monkeypatch.setenv("CXX", "false")
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path))
    model, reference = BitExactObserver(program), BitExactObserver(program, compiled=False)
    with pytest.warns(RuntimeWarning, match="running the Python step"):
        assert not model.compile()
    codes = [[10, -10], [100, 200], [0, 5]]
    assert model.kernel is None and model.update(*codes) == reference.update(*codes)
    with pytest.raises(RuntimeError, match="failed on the observer kernel"):
        BitExactObserver(program, compiled=True)
    observer_kernel._libraries.clear()


def test_kernel_cache(tmp_path, monkeypatch):
    """Compiled once: a new process (an empty in-memory table) loads the file; another program
    has another file."""
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path))
    observer_kernel._libraries.clear()
    program = program_for("paper-2r")
    first = ObserverKernel(program)
    assert first.build_s > 0 and first.library_path.parent == tmp_path
    observer_kernel._libraries.clear()
    second = ObserverKernel(program)
    assert second.build_s == 0 and second.library_path == first.library_path
    other = ObserverKernel(program_for("paper-2r", integration="euler", kind="stribeck", rest="stiction"))
    assert other.library_path != first.library_path
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".cc", ".cc", ".so", ".so"]
    observer_kernel._libraries.clear()


def test_default_builds_after_a_while_and_carries_the_state_over(tmp_path, monkeypatch):
    """``compiled=None`` with an empty cache: the Python step first, a build in a thread from
    update COMPILE_AFTER_UPDATES on, and the compiled step once it is done, with the parameters
    written before and the state; the next observer finds the kernel in the cache at once, and
    ``compile()`` builds one now."""
    monkeypatch.setenv("JOINTGUARD_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(bitexact, "COMPILE_AFTER_UPDATES", 40)
    observer_kernel._libraries.clear()
    program = program_for("paper-2r", integration="euler", kind="stribeck", rest="stiction")
    auto, reference = BitExactObserver(program), BitExactObserver(program, compiled=False)
    assert auto.kernel is None and not list(tmp_path.iterdir())
    spec = program.param("collision_threshold_nm", 1)
    rng = np.random.default_rng(8)
    for k in range(100):
        if k == 20:
            assert auto.write_register(spec.address, spec.min_code) and reference.write_register(spec.address,
                                                                                                  spec.min_code)
        if k == 41:
            assert auto._builder is not None     # started by update 40, in a thread
            auto._builder[0].join()
        codes = random_codes(rng, program.n_dof)
        assert auto.update(*codes) == reference.update(*codes), k
        assert (auto.kernel is not None) == (k >= 41), k
    assert auto.params == reference.params and auto.registers == reference.registers and auto.flags
    assert auto.kernel.refused == 0 and auto.kernel.build_s > 0
    assert BitExactObserver(program).kernel is not None
    other = BitExactObserver(program_for("paper-2r", kind="sigmoid"))
    assert other.kernel is None and other.compile() and other.kernel.build_s > 0
    observer_kernel._libraries.clear()
