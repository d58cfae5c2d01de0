"""The daemon in lockstep with an emulated node: SYNC periods as the daemon's unit of time.

An emulator run with ``--lockstep`` advances its simulated time one SYNC period per SYNC frame
and stands still in between.  A master that sends SYNC on the wall clock would then make the
result depend on the machine's load: a reaction frame sent "soon" after an event lands in
whichever period the wall clock gives.  In lockstep (``[telemetry] lockstep = true``) the
daemon instead

1. sends SYNC k, then one SDO upload (the node's error register, 0x1001) as a **barrier**:
   the node answers it after the updates of period k (an emulator handles frames in order,
   and the bus delivers them in order), so when the answer is in, every frame of period k —
   its TPDOs, a collision event — has been received and handled by the callbacks;
2. **waits until the daemon is idle** in that period (:class:`LockstepGate`): every event
   handed to the reaction worker has been dealt with, and every thread that waits for
   simulated time (a move's segment, a back-off, the wait for the FPGA to leave its reaction)
   has either finished or parked until a later period;
3. sends its own heartbeat every ``ceil(heartbeat period / SYNC period)`` SYNCs (the node's
   consumer counts simulated time) and then SYNC k + 1.

So what the daemon sends in reply to the frames of period k acts in period k + 1, whatever
the wall clock did: the same configuration and the same start give the same run.  Outside
lockstep the gate is inert (:data:`REALTIME_GATE`) and waits follow the telemetry as before.

Owns :class:`LockstepGate`.  Used by ``daemon.master.CyclicProducer`` (the SYNC side) and
``daemon.service`` (the workers).
"""

from __future__ import annotations

import threading

__all__ = ["LockstepGate", "REALTIME_GATE"]


class _Parked:
    __slots__ = ("period", "woken")

    def __init__(self, period: int):
        self.period, self.woken = period, False


class LockstepGate:
    """Counts the daemon's active work within the current SYNC period (module docstring).

    ``hold()`` / ``release()``: a piece of work that must finish (or park) before the next SYNC
    (an event given to the reaction worker, a move being started).  ``wait_periods(n, abort)``,
    called by a holder: park until ``n`` more periods have run (the hold is given back while
    parked and taken again — by the SYNC side, before it looks at the count — when the period
    comes); False if ``abort`` was set meanwhile (the hold is taken back then too).
    ``advance()`` and ``wait_idle()`` are the SYNC side's.
    """

    active = True

    def __init__(self):
        self._cond = threading.Condition()
        self._busy = 0
        self._period = 0
        self._parked: list[_Parked] = []
        self._closed = False

    @property
    def period(self) -> int:
        """SYNC periods completed (barriers answered)."""
        return self._period

    @property
    def busy(self) -> int:
        return self._busy

    def hold(self) -> None:
        with self._cond:
            self._busy += 1

    def release(self) -> None:
        with self._cond:
            if self._busy <= 0:
                raise RuntimeError("lockstep gate released more often than held")
            self._busy -= 1
            self._cond.notify_all()

    def wait_periods(self, periods: int, abort: threading.Event | None = None) -> bool:
        with self._cond:
            me = _Parked(self._period + max(1, int(periods)))
            self._parked.append(me)
            self._busy -= 1
            self._cond.notify_all()
            while not me.woken:
                if self._closed or (abort is not None and abort.is_set()):
                    self._parked.remove(me)
                    self._busy += 1
                    return False
                self._cond.wait(0.005)
            return True

    def advance(self) -> None:
        """Period k is complete: wake (and count as busy) every parked waiter whose period came."""
        with self._cond:
            self._period += 1
            for waiter in [w for w in self._parked if w.period <= self._period]:
                self._parked.remove(waiter)
                waiter.woken = True
                self._busy += 1
            self._cond.notify_all()

    def wait_idle(self, stop: threading.Event, timeout_s: float) -> bool:
        """Until nothing holds the gate (True), or ``stop`` is set, the gate closed or
        ``timeout_s`` passed (False)."""
        with self._cond:
            remaining = timeout_s
            while self._busy and not stop.is_set() and not self._closed and remaining > 0:
                self._cond.wait(min(0.02, remaining))
                remaining -= 0.02
            return self._busy == 0

    def close(self) -> None:
        """Everything parked returns (False); the SYNC side stops waiting."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _RealtimeGate:
    """The gate outside lockstep: holds cost nothing, nothing waits on it."""

    active = False
    period = 0
    busy = 0

    def hold(self) -> None:
        pass

    def release(self) -> None:
        pass

    def close(self) -> None:
        pass


#: The inert gate of a daemon whose SYNC follows the wall clock.
REALTIME_GATE = _RealtimeGate()
