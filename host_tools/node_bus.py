"""The node's bit-exact model on a python-can bus: frames pumped between the bus and the model.

Owns :class:`NodeOnBus`, a context manager that attaches a
:class:`~jointguard.host_tools.bitexact_node.BitExactNode` to any python-can ``BusABC`` (the
``virtual`` interface in the tests, ``remote`` or ``socketcan`` by configuration): a
``can.Notifier`` listener hands every received frame to the node and sends what it answers;
:meth:`NodeOnBus.advance` moves the node's clock (its heartbeat timers) and
:meth:`NodeOnBus.update` runs a top update, both from the caller's thread, serialized with the
listener.  It must not interpret a frame (the node's model does).
"""

from __future__ import annotations

import threading

import can

from .bitexact_node import BitExactNode

__all__ = ["NodeOnBus"]


class _Listener(can.Listener):
    def __init__(self, owner: "NodeOnBus"):
        self.owner = owner

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        self.owner._receive(msg.arbitration_id, bytes(msg.data))

    def on_error(self, exc: Exception) -> None:
        self.owner.errors.append(exc)


class NodeOnBus:
    """``with NodeOnBus(node, bus): ...``: the node answers on ``bus`` until the block ends.

    ``bus`` is a python-can bus the caller owns (not shut down here).  ``errors`` collects
    exceptions raised by the node while handling a frame (a test asserts it stays empty).
    """

    def __init__(self, node: BitExactNode, bus: can.BusABC):
        self.node, self.bus = node, bus
        self.lock = threading.Lock()
        self.errors: list = []
        self._notifier = None

    def __enter__(self) -> "NodeOnBus":
        self._notifier = can.Notifier(self.bus, [_Listener(self)], timeout=0.01)
        with self.lock:
            self._flush()                        # the boot-up heartbeat
        return self

    def __exit__(self, *exc) -> None:
        self._notifier.stop()

    def _flush(self) -> None:
        for can_id, data in self.node.take():
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _receive(self, can_id: int, data: bytes) -> None:
        with self.lock:
            try:
                self.node.receive(can_id, data)
            except Exception as exc:            # recorded for the caller; the listener keeps running
                self.errors.append(exc)
            self._flush()

    def advance(self, cycles: int) -> None:
        """The node's clock moves ``cycles`` clocks (heartbeats, consumer timeout)."""
        with self.lock:
            self.node.advance(cycles)
            self._flush()

    def update(self, *sample):
        """One top update (``BitExactNode.update``); returns its outputs."""
        with self.lock:
            out = self.node.update(*sample)
            self._flush()
            return out
