"""Tests of host_tools/control_kernel.py: the compiled joint-control update against the Python
update of ``BitExactJointControl`` (the reference), word for word over long random runs —
random gains, reactions, limits, segments (refused ones included), flags, faults, resets,
aborts and extreme codes — and the Python path where the C does not take an update (floats,
values beyond int64, wrong lengths, JOINTGUARD_NO_JIT, no compiler)."""

import dataclasses

import numpy as np
import pytest

from jointguard.hdl.joint_control import (INV_KT_FORMAT, KD_FORMAT, KP_FORMAT, KR_FORMAT, REACTION_CUT_TORQUE,
                                          REACTION_NAMES, REACTION_REFLEX, REACTION_STOP, REACTION_ZERO_G,
                                          ControlConfig)
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS
from jointguard.hdl.trajectory import JointLimits
from jointguard.host_tools import control_kernel, observer_kernel
from jointguard.host_tools.bitexact_control import BitExactJointControl
from jointguard.host_tools.cxxrtl import CompilerNotFound, find_compiler
from jointguard.host_tools.observer_kernel import KernelUnavailable
from jointguard.host_tools.compiler import compile_observer
from jointguard.sim.robot import load_robot
from configs import config_for

try:
    find_compiler()
except CompilerNotFound as error:
    pytest.skip(f"no C++ compiler: {error}", allow_module_level=True)

INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1


@pytest.fixture(scope="module")
def paper_config():
    robot = load_robot("paper-2r")
    program = compile_observer(robot, config_for(robot, 1e-3))
    return ControlConfig.from_robot(robot, program, 1000, kp_nm_rad=[150.0, 60.0], kd_nm_s_rad=[8.0, 3.0],
                                    reflex_gain=1.5, contact_reaction="none", collision_reaction="zero-g")


def random_config(rng, n: int) -> ControlConfig:
    """A configuration with random constants within their formats (and shifts either side of
    the loop's Q.20: a left-aligned gravity, a residual shift Python refuses)."""
    limits = []
    for _ in range(n):
        low = int(rng.integers(-(1 << 31), 0))
        fast = rng.random() < 0.7                            # limits that let most segments through
        limits.append(JointLimits(low, int(rng.integers(0, 1 << 31)),
                                  int(rng.integers(1 << 30 if fast else 1, 1 << 31)),
                                  int(rng.integers(1 << 30 if fast else 1, 1 << 31))))
    return ControlConfig(
        n=n, update_hz=int(rng.choice([100, 1000, 4000, 20000])), limits=tuple(limits),
        inv_kt=tuple(int(x) for x in rng.integers(0, INV_KT_FORMAT.max_int + 1, n)),
        current_limit=tuple(int(x) for x in rng.integers(0, CURRENT_A.max_int + 1, n)),
        gravity_frac=int(rng.choice([10, 20, 24, 40, 60])), residual_frac=int(rng.choice([2, 4, 16, 30])),
        word_width=48, kp_init=tuple(int(x) for x in rng.integers(0, KP_FORMAT.max_int + 1, n)),
        kd_init=tuple(int(x) for x in rng.integers(0, KD_FORMAT.max_int + 1, n)),
        kr_init=tuple(int(x) for x in rng.integers(0, KR_FORMAT.max_int + 1, n)),
        reaction_init=(int(rng.integers(0, 5)), int(rng.integers(0, 5))), fault_reaction_init=int(rng.integers(0, 5)))


def state(model: BitExactJointControl):
    """Everything the model holds, through its public attributes (and the reaction's inputs)."""
    traj = model.trajectory
    joints = tuple(tuple(getattr(st, name) for name in control_kernel.JOINT_FIELDS) for st in traj.joints)
    return (tuple(model.kp), tuple(model.kd), tuple(model.kr), model.contact_reaction, model.collision_reaction,
            model.fault_reaction, model.reaction, model.reaction_level, tuple(model.current_command), model.updates,
            model._prev, model._resume, model.reg_error, model.reg_status, joints, traj.status, tuple(traj.position),
            tuple(traj.velocity), tuple(traj.moving), tuple(traj.pending), tuple(traj.limits), traj.update_hz)


def outcome(call, *args):
    """A call's result, or the type and text of what it raised."""
    try:
        return call(*args)
    except (ValueError, OverflowError, ZeroDivisionError, TypeError) as error:
        return type(error).__name__, str(error)


def extreme(rng, fmt, low=None, high=None) -> int:
    """A code of ``fmt`` (or of [low, high]), a fifth of the time one of its limits."""
    low = fmt.min_int if low is None else low
    high = fmt.max_int if high is None else high
    if rng.random() < 0.2:
        return int(rng.choice([low, high, 0, -1 if low < 0 else 1]))
    return int(rng.integers(low, high, endpoint=True))


def register_code(rng, config, address: int) -> int:
    """A code to write at ``address``: a fifth of the time any 32-bit word (often refused), else
    one within the register's range (limits that let most segments through)."""
    if rng.random() < 0.2 or address >= config.register_count:
        return int(rng.integers(0, 1 << 32))
    name, _ = config.register_kind(address)
    if name == "position_min":
        return int(rng.integers(-(1 << 31), -(1 << 20)))
    if name == "position_max":
        return int(rng.integers(1 << 20, 1 << 31))
    if name in ("velocity_max", "acceleration_limit"):
        return int(rng.integers(1, 1 << 31)) if rng.random() < 0.3 else int(rng.integers(1 << 30, 1 << 31))
    low, high = config.register_range(name)
    return extreme(rng, None, low, high)


def run_pair(config, count: int, seed: int):
    """Drive a compiled and a Python model with the same random operations; compare the
    outputs and the whole state after every update.  Returns (compiled model, updates in which
    the C ran, reactions seen)."""
    rng = np.random.default_rng(seed)
    fast, slow = BitExactJointControl(config, compiled=True), BitExactJointControl(config, compiled=False)
    assert fast.kernel is not None and slow.kernel is None
    n = config.n
    q = [int(x) for x in rng.integers(-5000, 5000, n)]
    contact = collision = 0
    fault = False
    reactions = set()
    for k in range(count):
        ops = []
        if rng.random() < 0.25:
            joint = int(rng.integers(0, n + 1))             # n: no such joint
            lim = config.limits[min(joint, n - 1)]
            target = int(rng.integers(lim.position_min - 1000, lim.position_max + 1000)) if rng.random() < 0.2 \
                else int(np.clip(q[min(joint, n - 1)] + rng.integers(-4000, 4000), -(1 << 31), (1 << 31) - 1))
            duration = int(rng.choice([0, 1, 2, 3, int(rng.integers(1, 1 << 16)), 1 << 16]
                                      + [int(rng.integers(20, 400))] * 6))
            ops.append(("push_segment", joint, target, duration))
        if rng.random() < 0.05:
            address = int(rng.integers(0, config.register_count + 1))
            ops.append(("write_register", address, register_code(rng, config, address)))
        if rng.random() < 0.04:
            ops.append(("reaction_reset",))
            contact = collision = 0
            fault = False
        if rng.random() < 0.01:
            ops.append(("abort", [int(x) for x in rng.integers(-(1 << 20), 1 << 20, n)]))
        if rng.random() < 0.01:
            contact |= 1 << int(rng.integers(0, n))
        if rng.random() < 0.005:
            collision |= 1 << int(rng.integers(0, n))
        if rng.random() < 0.005:
            fault = not fault
        for op in ops:
            results = []
            for model in (fast, slow):
                if op[0] == "abort":
                    results.append(outcome(model.trajectory.abort, op[1]))
                else:
                    results.append(outcome(getattr(model, op[0]), *op[1:]))
            assert results[0] == results[1], (k, op, results)
        q = [int(np.clip(x + rng.integers(-300, 300), POSITION_COUNTS.min_int, POSITION_COUNTS.max_int)) for x in q]
        position = list(q)
        if rng.random() < 0.02:                             # one update at a limit of the format
            position[int(rng.integers(0, n))] = int(rng.choice([POSITION_COUNTS.min_int, POSITION_COUNTS.max_int]))
        velocity = [extreme(rng, VELOCITY_CPS) if rng.random() < 0.9 else int(rng.choice([INT64_MIN, INT64_MAX]))
                    for _ in range(n)]
        gravity = [extreme(rng, None, -(1 << 47), (1 << 47) - 1) if rng.random() < 0.95
                   else int(rng.choice([INT64_MIN, INT64_MAX])) for _ in range(n)]
        residual = [extreme(rng, None, -(1 << 47), (1 << 47) - 1) if rng.random() < 0.95
                    else int(rng.choice([INT64_MIN, INT64_MAX])) for _ in range(n)]
        inputs = (position, velocity, gravity, residual, contact, collision, fault)
        for flags in ((contact, collision, fault), tuple(fast._prev)):
            entering = slow.entering(*flags)
            expected = slow.reaction != REACTION_CUT_TORQUE and (entering is None or entering[0] != REACTION_CUT_TORQUE)
            assert fast.drive_enable(*flags) == slow.drive_enable(*flags) == expected, (k, flags)
        a, b = outcome(fast.update, *inputs), outcome(slow.update, *inputs)
        assert a == b, (k, inputs)
        assert state(fast) == state(slow), k
        reactions.add(fast.reaction)
    return fast, count - fast.kernel.refused, reactions


def test_compiled_update_is_the_python_update(paper_config):
    """paper-2r's configuration: 6000 updates with every reaction, moving most of the time."""
    config = dataclasses.replace(paper_config, reaction_init=(REACTION_STOP, REACTION_ZERO_G),
                                 fault_reaction_init=REACTION_CUT_TORQUE)
    model, compiled, reactions = run_pair(config, 6000, seed=1)
    assert compiled >= 5900                      # the C ran (gains and limits random, inputs int64)
    assert model.updates == 6000
    assert {REACTION_STOP, REACTION_ZERO_G, REACTION_CUT_TORQUE, 0} <= reactions


@pytest.mark.parametrize("seed,n", [(2, 2), (3, 6), (4, 6), (5, 1), (6, 7)])
def test_compiled_update_random_configurations(seed, n):
    """Random constants (shifts either side of Q.20 included), gains, reactions and inputs."""
    rng = np.random.default_rng(100 + seed)
    config = random_config(rng, n)
    model, compiled, reactions = run_pair(config, 2500, seed=seed)
    assert compiled > 1500                       # most updates in the C
    assert len(reactions) >= 2


def test_every_reaction_kind_through_the_c(paper_config):
    """Each reaction entered by each cause (contact, collision, fault) runs in the C."""
    for reaction in range(len(REACTION_NAMES)):
        config = dataclasses.replace(paper_config, reaction_init=(reaction, reaction), fault_reaction_init=reaction)
        fast, slow = BitExactJointControl(config, compiled=True), BitExactJointControl(config, compiled=False)
        for model in (fast, slow):
            model.push_segment(0, 2000, 50)
        codes = ([10, -20], [300, -400], [1 << 30, -(1 << 30)], [1 << 28, 1 << 29])
        for k, (contact, collision, fault) in enumerate([(0, 0, 0)] * 5 + [(1, 0, 0)] * 3 + [(1, 2, 0)] * 3
                                                        + [(1, 2, 1)] * 3 + [(0, 0, 0)] * 3):
            if k == 15:
                fast.reaction_reset()
                slow.reaction_reset()
            assert fast.update(*codes, contact, collision, fault) == slow.update(*codes, contact, collision, fault)
            assert state(fast) == state(slow)
        assert fast.kernel.refused == 0
    # the reflex moves the command by K_R·r: the reflex term is formed
    config = dataclasses.replace(paper_config, reaction_init=(REACTION_REFLEX, REACTION_REFLEX))
    model = BitExactJointControl(config, compiled=True)
    model.update([0, 0], [0, 0], [0, 0], [0, 0], 0, 0)
    quiet = model.update([0, 0], [0, 0], [0, 0], [0, 0], 1, 0)
    assert model.reaction == REACTION_REFLEX
    assert model.update([0, 0], [0, 0], [0, 0], [1 << 40, -(1 << 40)], 1, 0) != quiet


def test_python_path_for_inputs_the_c_does_not_take(paper_config):
    """Floats, integers beyond int64, sequences of the wrong length: the Python update runs
    (counted as refused) and gives its result; a segment of length 0 raises as in Python."""
    fast, slow = BitExactJointControl(paper_config, compiled=True), BitExactJointControl(paper_config, compiled=False)
    for model in (fast, slow):
        model.push_segment(1, -3000, 20)
    big = 1 << 70
    cases = [([10.7, -3.2], [1.0, 2.0], [5.5, 6.5], [0.0, 1.0], 0, 0, False),
             ([10, 20], [big, -big], [big, -big], [big, -big], 0, 0, False),
             ([big, -big], [0, 0], [0, 0], [0, 0], 0, 0, False),
             ([10, 20, 30], [0, 0, 0], [0, 0, 0], [0, 0, 0], 0, 0, False),
             (np.array([10, 20]), np.array([3, 4]), np.array([5, 6]), np.array([7, 8]), np.int64(0), 0, 0),
             ([10, 20], [0, 0], [0, 0], [0, 0], 0, 0, np.bool_(True))]
    refused = [1, 1, 1, 1, 0, 0]
    for inputs, extra in zip(cases, refused):
        before = fast.kernel.refused
        assert outcome(fast.update, *inputs) == outcome(slow.update, *inputs)
        assert state(fast) == state(slow)
        assert fast.kernel.refused - before == extra
    # a state the C refuses (a queued segment of length 0): Python's error, nothing else changed
    for model in (fast, slow):
        model.trajectory.joints[0].q_length, model.trajectory.joints[0].queued = 0, True
    assert fast.trajectory.joints[0].active is False
    a, b = outcome(fast.update, [0, 0], [0, 0], [0, 0], [0, 0], 0, 0), outcome(slow.update, [0, 0], [0, 0], [0, 0],
                                                                                  [0, 0], 0, 0)
    assert a == b and a[0] == "ZeroDivisionError"
    assert state(fast) == state(slow)


def test_state_words_refuse_values_beyond_int64(paper_config):
    model = BitExactJointControl(paper_config)
    with pytest.raises(OverflowError, match="does not fit int64"):
        model.kp[0] = 1 << 63
    with pytest.raises(OverflowError, match="does not fit int64"):
        model.trajectory.joints[1].hold = -(1 << 63) - 1
    model.kp = [5, 6]
    model.trajectory.joints[1].active = 7
    assert list(model.kp) == [5, 6] and model.trajectory.joints[1].active is True


def test_no_jit_and_no_compiler_give_the_python_update(paper_config, monkeypatch):
    monkeypatch.setenv("JOINTGUARD_NO_JIT", "1")
    assert BitExactJointControl(paper_config).kernel is None
    assert BitExactJointControl(paper_config, compiled=True).kernel is not None
    monkeypatch.delenv("JOINTGUARD_NO_JIT")
    assert BitExactJointControl(paper_config).kernel is not None
    monkeypatch.setenv("CXX", "no-such-compiler-jg")
    observer_kernel._libraries.clear()
    model, reference = BitExactJointControl(paper_config), BitExactJointControl(paper_config, compiled=False)
    assert model.kernel is None
    codes = ([10, -10], [100, 200], [0, 5], [7, 8], 0, 0)
    assert model.update(*codes) == reference.update(*codes)
    with pytest.raises(KernelUnavailable, match="no-such-compiler-jg"):
        BitExactJointControl(paper_config, compiled=True)
    observer_kernel._libraries.clear()


def test_one_library_for_every_configuration(paper_config):
    """The C does not depend on the configuration: one source, so one library."""
    rng = np.random.default_rng(9)
    models = [BitExactJointControl(paper_config, compiled=True),
              BitExactJointControl(random_config(rng, 6), compiled=True)]
    assert models[0].kernel.source == models[1].kernel.source == control_kernel.c_source()
    assert models[0].kernel.library is models[1].kernel.library
