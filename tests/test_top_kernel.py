"""The model FPGA's update as one compiled call (``host_tools.top_kernel``) against the Python
path: ``BitExactTop.update_sample`` on compiled models vs the front end's conversions and
``update`` on Python-only models, output for output and state for state."""

from __future__ import annotations

import random

import numpy as np
import pytest
from protocol_support import device

from jointguard.hdl.qformat import FixedPointRangeError
from jointguard.host_tools import control_kernel, cxxrtl
from jointguard.host_tools.bitexact_top import BitExactTop
from jointguard.host_tools.loop_observers import FrontEndCodes
from jointguard.host_tools.top_kernel import ALL_DONE, ENGINE_DONE, NOTHING_DONE


try:
    cxxrtl.find_compiler()
except cxxrtl.CompilerNotFound as error:
    pytest.skip(f"no C++ compiler: {error}", allow_module_level=True)


def _pair(robot: str):
    dev = device(robot)
    fused = BitExactTop(dev.program, dev.control, dev.register_map, compiled=True)
    python = BitExactTop(dev.program, dev.control, dev.register_map, compiled=False)
    assert fused.observer.kernel is not None and fused.control.kernel is not None
    assert python.observer.kernel is None and python.control.kernel is None
    return dev, fused, python, FrontEndCodes(dev.robot)


def _write(tops, dev, name: str, joint, code: int) -> None:
    rmap = dev.register_map
    try:
        reg = rmap[name, joint]
    except (KeyError, TypeError, ValueError):
        reg = rmap[name]
    for top in tops:
        top.write(reg.address, reg.word_of(code))


def _control_state(ctl) -> list:
    """The joint control's state words (its buffer's header from ``contact_reaction`` on and the
    regions from the gains to the setpoints; the configuration words only the compiled model
    writes are left out)."""
    lay, words = control_kernel.layout(ctl.n), ctl._buffer
    return (words[control_kernel.SCALARS.index("contact_reaction"):len(control_kernel.SCALARS)].tolist()
            + words[lay.at["kp"]:lay.state_words].tolist())


def _state(top) -> tuple:
    obs, ctl = top.observer, top.control
    return (list(obs.registers), list(obs.params), obs.flags, obs.fresh, obs.updates,
            _control_state(ctl), list(ctl.current_command),
            {key: list(value) for key, value in top.sample.items()}, top.cycles)


def _same(fused, python, a, b) -> None:
    assert a == b
    assert _state(fused) == _state(python)


def _sample(rng: random.Random, n: int, counts: list) -> tuple:
    """ADC codes (mostly near mid-scale, sometimes at the ends), counts (a random walk with
    jumps across the POSITION_COUNTS wrap), velocities (rad/s, with zeros of both signs and
    values that saturate VELOCITY_CPS)."""
    adc = np.array([rng.choice((0, 4095)) if rng.random() < 0.02 else int(rng.gauss(2048, 300)) % 4096
                    for _ in range(n)], dtype=np.int64)
    for j in range(n):
        counts[j] += int(rng.gauss(0, 50))
        if rng.random() < 0.01:
            counts[j] = rng.choice((1, -1)) * ((1 << 31) - rng.randrange(100))
    velocity = []
    for _ in range(n):
        u = rng.random()
        velocity.append(0.0 if u < 0.05 else -0.0 if u < 0.1 else rng.choice((1e12, -1e12)) if u < 0.13
                        else rng.gauss(0, 2.0))
    return adc, np.array(counts, dtype=np.int64), np.array(velocity)


@pytest.mark.parametrize("robot, updates", [("paper-2r", 4000), ("ur5", 1500)])
def test_update_sample_is_the_python_path(robot, updates):
    """Random samples, with register writes between updates (home offsets, segments, gains,
    reactions, thresholds, flag clears, reaction resets, restarts) and the fault input: the
    compiled update and the Python path give the same outputs and leave the same state."""
    dev, fused, python, front_end = _pair(robot)
    n, rng = fused.n, random.Random(7)
    counts = [rng.randrange(-1000, 1000) for _ in range(n)]
    limits = dev.control.limits
    reacted = flagged = 0
    for k in range(updates):
        u = rng.random()
        j = rng.randrange(n)
        if u < 0.01:
            _write((fused, python), dev, "home_offset", j, rng.randrange(-(1 << 31), 1 << 31))
        elif u < 0.04:
            _write((fused, python), dev, "segment_target", j, rng.randrange(limits[j].position_min,
                                                                              limits[j].position_max))
            _write((fused, python), dev, "segment_duration", j, rng.randrange(1, 3000))
        elif u < 0.05:
            for name in ("contact_reaction", "collision_reaction", "fault_reaction"):
                _write((fused, python), dev, name, j, rng.randrange(0, 5))
        elif u < 0.06:
            _write((fused, python), dev, rng.choice(("kp", "kd")), j, rng.randrange(0, 1 << 32))
        elif u < 0.07:
            _write((fused, python), dev, "kr", j, rng.randrange(0, 1 << 20))
        elif u < 0.08:
            reg = dev.register_map["contact_threshold_nm", j]
            _write((fused, python), dev, "contact_threshold_nm", j, rng.randrange(reg.min_code, reg.max_code + 1))
        elif u < 0.09:
            _write((fused, python), dev, rng.choice(("clear_flags", "reaction_reset", "observer_restart")), None, 1)
        elif u < 0.10:
            fused.fault = python.fault = not fused.fault
        adc, position, velocity = _sample(rng, n, counts)
        a = fused.update_sample(adc, position, velocity, front_end)
        currents, velocities = front_end(adc, velocity)
        b = python.update(currents, position, velocities)
        _same(fused, python, a, b)
        reacted += a.reaction != 0
        flagged += a.contact != 0
    assert fused._fused is not None and fused._fused.refused == 0          # every update done in the one call
    assert fused.observer.kernel.refused == 0 and fused.control.kernel.refused == 0
    assert reacted > updates // 20 and flagged > updates // 20       # the reactions ran, not only the loop


def test_refused_samples_take_the_python_path():
    """A velocity that is not finite raises what the front end raises, and changes nothing; an
    ADC code or a count beyond the glue's bounds is done by the Python path, to the same result."""
    dev, fused, python, front_end = _pair("paper-2r")
    rng = random.Random(3)
    counts = [0, 0]
    for _ in range(20):
        adc, position, velocity = _sample(rng, 2, counts)
        _same(fused, python, fused.update_sample(adc, position, velocity, front_end),
              python.update(*_converted(front_end, adc, position, velocity)))
    before = _state(fused)
    for bad in (np.array([np.nan, 0.0]), np.array([0.0, np.inf])):
        with pytest.raises(FixedPointRangeError, match="not finite"):
            fused.update_sample(np.array([2000, 2000]), np.array([0, 0]), bad, front_end)
        assert _state(fused) == before
    assert fused._fused.run([2000, 2000], [0, 0], [np.nan, 0.0], [0, 0], False, False, 0) == NOTHING_DONE
    for adc, position in (([1 << 25, 2000], [5, 6]), ([2000, 2000], [1 << 61, -3])):
        adc, position, velocity = np.array(adc), np.array(position), np.array([0.5, -0.5])
        assert fused._fused.run(adc, position, velocity, [0, 0], fused.observer.fresh, False,
                                fused.observer.flags) == NOTHING_DONE
        _same(fused, python, fused.update_sample(adc, position, velocity, front_end),
              python.update(*_converted(front_end, adc, position, velocity)))
    assert fused._fused.run([2000, 2000], [0, 0], [0.1, 0.2], [0, 0], False, False, 0) == ALL_DONE


def _converted(front_end, adc, position, velocity):
    currents, velocities = front_end(adc, velocity)
    return currents, position, velocities


def test_a_control_update_the_kernel_refuses_runs_in_python():
    """The engine done in C and the control refused by its kernel (a gravity shift its C does
    not take, written into its buffer only): the Python control runs, the results stay the
    Python path's."""
    dev, fused, python, front_end = _pair("paper-2r")
    fused.control._buffer[control_kernel.SCALARS.index("gravity_shift")] = 200
    rng = random.Random(11)
    counts = [0, 0]
    for _ in range(50):
        adc, position, velocity = _sample(rng, 2, counts)
        a = fused.update_sample(adc, position, velocity, front_end)
        b = python.update(*_converted(front_end, adc, position, velocity))
        assert a == b
    assert fused.control.kernel.refused == 50
    assert fused._fused.run([2000, 2000], [0, 0], [0.1, 0.2], [0, 0], False, False, 0) == ENGINE_DONE
