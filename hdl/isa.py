"""The observer engine's instruction set: operation codes and operand spaces, defined once.

Owns the encoding of an instruction's operation and its operand address spaces, as Amaranth
enums: the model compiler (``host_tools.compiler``) emits them, the engine
(``hdl.observer_engine``) decodes them from its program ROM, and the bit-exact model
(``host_tools.bitexact``) executes them.  The semantics of each operation are documented with
the compiler, which is where they are chosen; this module holds no arithmetic.
"""

from __future__ import annotations

from amaranth.lib import enum

__all__ = ["Opcode", "Space", "NO_WRITE"]


class Opcode(enum.IntEnum, shape=4):
    """Operation codes (the ``op`` field of a ROM word)."""

    MUL = 0
    ADD = 1
    SUB = 2
    CLAMP = 3
    SGNSEL = 5
    CMP = 6
    SINCOS = 7
    TEST = 8
    CSEL = 9

    @property
    def mnemonic(self) -> str:
        return self.name.lower()


#: Instructions that write no register (CMP sets a flag, TEST the condition bit).
NO_WRITE = (Opcode.CMP, Opcode.TEST)


class Space(enum.IntEnum, shape=2):
    """Operand address spaces: the register file (constants, state, temporaries), the run-time
    parameters (host-writable) and the inputs latched at ``update``."""

    REG = 0
    PARAM = 1
    INPUT = 2
