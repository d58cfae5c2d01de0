"""The daemon's lockstep gate: the SYNC side waits for the daemon's work of a period; parked
waiters wake (and hold) exactly when their period comes; an abort returns at once."""

from __future__ import annotations

import threading
import time

import pytest

from jointguard.daemon.lockstep import REALTIME_GATE, LockstepGate


def test_a_parked_waiter_holds_again_when_its_period_comes():
    gate, stop = LockstepGate(), threading.Event()
    woke = []
    gate.hold()

    def worker():
        woke.append(gate.wait_periods(2))
        gate.release()

    t = threading.Thread(target=worker)
    t.start()
    assert gate.wait_idle(stop, 2.0)                   # parked: not busy
    gate.advance()
    assert gate.wait_idle(stop, 0.2) and not woke       # period 1: still parked
    gate.advance()                                      # period 2: woken and counted busy at once
    t.join(2.0)
    assert woke == [True] and gate.busy == 0 and gate.period == 2


def test_the_sync_side_waits_while_the_daemon_works():
    gate, stop = LockstepGate(), threading.Event()
    gate.hold()
    assert not gate.wait_idle(stop, 0.05)
    gate.release()
    assert gate.wait_idle(stop, 0.05)
    with pytest.raises(RuntimeError):
        gate.release()


def test_an_abort_returns_at_once_with_the_hold_taken_back():
    gate, abort = LockstepGate(), threading.Event()
    gate.hold()
    result = []
    t = threading.Thread(target=lambda: result.append(gate.wait_periods(5, abort)))
    t.start()
    time.sleep(0.05)
    abort.set()
    t.join(2.0)
    assert result == [False] and gate.busy == 1
    gate.close()
    gate.release()


def test_close_wakes_everything_and_the_realtime_gate_is_inert():
    gate = LockstepGate()
    gate.hold()
    result = []
    t = threading.Thread(target=lambda: result.append(gate.wait_periods(1)))
    t.start()
    time.sleep(0.05)
    gate.close()
    t.join(2.0)
    assert result == [False]
    assert not REALTIME_GATE.active
    REALTIME_GATE.hold()
    REALTIME_GATE.release()
