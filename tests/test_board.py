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


def test_fpga_board_serial_can_port():
    """The whole FPGA's board (top + CAN node): the node's boot-up heartbeat leaves on the serial
    TX port, and an SDO upload of the device id shifted in gets its expedited answer."""
    from jointguard.hdl.board import FpgaBoard
    from jointguard.host_tools.protocol_export import robot_device
    from jointguard.protocol.messages import HEARTBEAT_BASE, SDO_RX_BASE, SDO_TX_BASE, SdoCommand
    from jointguard.protocol.registers import object_of

    device = robot_device("paper-2r", clock_hz=CLOCK_HZ)
    node_id = device.profile.node_id
    board = FpgaBoard(device.fpga())
    index, sub = object_of(device.register_map.lookup("device_id"))
    frame_bits = 11 + 4 + 64
    received = []

    def frame(cob_id, payload: bytes) -> int:
        return cob_id | 8 << 11 | int.from_bytes(payload.ljust(8, b"\0"), "little") << 15      # SDO: DLC 8

    async def bench(ctx):
        async def collect(cycles):
            word, left = 0, 0
            for _ in range(cycles):
                if ctx.get(board.can_tx_valid):
                    left, word = frame_bits, 0
                await ctx.tick()
                if left:
                    word |= ctx.get(board.can_sdo) << (frame_bits - left)
                    left -= 1
                    if not left:
                        received.append((word & 0x7FF, word >> 11 & 0xF, (word >> 15).to_bytes(8, "little")))
        await collect(400)
        request = frame(SDO_RX_BASE + node_id, bytes([SdoCommand.UPLOAD_REQUEST, index & 0xFF, index >> 8, sub]))
        for k in range(frame_bits):
            ctx.set(board.can_sdi, request >> k & 1)
            await ctx.tick()
        ctx.set(board.can_load, 1)
        await ctx.tick()
        ctx.set(board.can_load, 0)
        await collect(400)

    sim = Simulator(board)
    sim.add_clock(1 / CLOCK_HZ)
    sim.add_testbench(bench)
    sim.run()
    assert (HEARTBEAT_BASE + node_id, 1, bytes(8)) in received                 # boot-up
    answers = [data for cob, dlc, data in received if cob == SDO_TX_BASE + node_id]
    assert answers and answers[0][0] & 0xF3 == SdoCommand.UPLOAD_RESPONSE
    assert int.from_bytes(answers[0][4:8], "little") == DEVICE_ID
