# amaranth: UnusedElaboratable=no
"""Tests of hdl/board.py: the serial host port reaches the top's register bus (a read of a
constant, a write read back, a refusal's status), and the command port shifts out the
current commands of an update; the board converts to Verilog."""

from __future__ import annotations

from amaranth.back import verilog
from amaranth.sim import Simulator

from top_support import build_top

from jointguard.hdl.board import BoardTop
from jointguard.protocol.registers import ADDRESS_BITS, DATA_BITS, DEVICE_ID, STATUS_BITS, Status

CLOCK_HZ = 2_000_000


def _board():
    robot, program, control, frontend, rmap, top = build_top("paper-2r", CLOCK_HZ, kp_nm_rad=20.0)
    return rmap, BoardTop(top)


async def _transaction(ctx, board, address: int, word: int | None):
    """Shift a request in (LSB first), load it, and shift the answer out: (status, data)."""
    request = (0 if word is None else 1) | address << 1 | (word or 0) << (1 + ADDRESS_BITS)
    for k in range(1 + ADDRESS_BITS + DATA_BITS):
        ctx.set(board.host_sdi, (request >> k) & 1)
        await ctx.tick()
    ctx.set(board.host_load, 1)
    await ctx.tick()
    ctx.set(board.host_load, 0)
    while not ctx.get(board.host_ack):
        await ctx.tick()
    await ctx.tick()
    answer = 0
    for k in range(STATUS_BITS + DATA_BITS):
        answer |= ctx.get(board.host_sdo) << k
        await ctx.tick()
    return Status(answer & 0b111), answer >> STATUS_BITS


def test_serial_host_port_reaches_the_register_bus():
    rmap, board = _board()
    kp = rmap["kp", 1]
    answers = []

    async def bench(ctx):
        answers.append(await _transaction(ctx, board, rmap["device_id"].address, None))
        answers.append(await _transaction(ctx, board, kp.address, 123_456))
        answers.append(await _transaction(ctx, board, kp.address, None))
        answers.append(await _transaction(ctx, board, rmap["contact_reaction"].address, 7))
        answers.append(await _transaction(ctx, board, rmap["n_joints"].address, 3))
        answers.append(await _transaction(ctx, board, 0x0070, None))

    sim = Simulator(board)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench)
    sim.run()
    assert answers == [(Status.OK, DEVICE_ID), (Status.OK, 0), (Status.OK, 123_456), (Status.OUT_OF_RANGE, 0),
                       (Status.READ_ONLY, 0), (Status.BAD_ADDRESS, 0)]


def test_command_port_shifts_out_the_commands():
    """After an update the command frame on ``command_sdo`` is the top's current commands."""
    rmap, board = _board()
    top = board.top
    n = top.program.n_dof
    width = len(top.current_command[0])
    got = {}

    async def bench(ctx):
        # a quarter turn on joint 1 so that the gravity feed-forward makes the commands nonzero
        await _transaction(ctx, board, rmap["home_offset", 0].address, 40_000)
        await ctx.tick().until(board.update_done)
        await ctx.tick().until(board.update_done)
        expected = [ctx.get(top.current_command[j]) for j in range(n)]
        # ``until`` returns after the edge that ended the update_done clock: the frame is loaded
        frame = 0
        for k in range(n * width):
            frame |= ctx.get(board.command_sdo) << k
            await ctx.tick()
        codes = [(frame >> (j * width)) & ((1 << width) - 1) for j in range(n)]
        got["frame"] = [c - (1 << width) if c >> (width - 1) else c for c in codes]
        got["expected"] = expected

    sim = Simulator(board)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench)
    sim.run()
    assert got["frame"] == got["expected"] and any(got["expected"])


def test_board_converts_to_verilog():
    rmap, board = _board()
    text = verilog.convert(board, name="jointguard_board")
    assert "module jointguard_board" in text and "host_sdi" in text and "command_sdo" in text
