"""Simulation speed: the Amaranth simulator against Icarus Verilog on the same design.

Run: ``python benchmarks/bench_icarus.py [--robot paper-2r] [--engine-updates N]
[--top-updates N] [--amaranth-engine-updates N] [--amaranth-top-updates N]``.

Two designs, both fed from the same recorded closed-loop run (``tests/cocotb_support.py``):

* the observer engine alone, update after update (the recorded engine inputs);
* the whole FPGA top (front end, engine, joint control, register bus) at the reduced clock of
  the cocotb tests, with the AD7476 and encoder device models (Amaranth: ``replay_top``, timed
  whole, its set-up included).

For each it prints simulated clock cycles per second of wall time in the Amaranth simulator
(``sim.run()`` only: elaboration and the simulator's set-up excluded) and in Icarus under cocotb
(the replay loop only: compilation and the simulator's start-up excluded), and the ratio.  For
the engine it also times Icarus alone (``vvp`` on a plain Verilog testbench with its own clock
and no Python, replaying the same inputs), which shows what cocotb's per-cycle clock and
per-update Python cost.
The outputs of every run are checked against the bit-exact model (mismatches are printed).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
from amaranth.sim import Simulator  # noqa: E402

from cocotb_support import (SIM_CLOCK_HZ, count_mismatches, engine_stimulus, homing_requests,  # noqa: E402
                            icarus_available, icarus_top, model_outputs, observer_program, record_run, run_cocotb,
                            write_engine)
from jointguard.hdl.observer_engine import ObserverEngine  # noqa: E402
from jointguard.hdl.qformat import CURRENT_A  # noqa: E402
from jointguard.host_tools.fpga import build_fpga  # noqa: E402
from jointguard.host_tools.top_sim import replay_top  # noqa: E402
from jointguard.sim.robot import load_robot  # noqa: E402

RUN_TICKS = 3000
ENGINE_START = 1900          # around the collision of the 3 s random-hit run (2.0 s)
TOP_START = 1770


def _amaranth_engine(program, recording, updates: int) -> tuple[float, int, dict]:
    """The engine in the Amaranth simulator on ``updates`` recorded updates: (run wall time in s,
    cycles, outputs as the cocotb module writes them)."""
    dut = ObserverEngine.from_program(program)
    n = program.n_dof
    window = slice(ENGINE_START, ENGINE_START + updates)
    current, position, velocity = (recording.current[window], recording.position[window],
                                   recording.velocity[window])
    out = {"residual": [], "contact": [], "collision": [], "torque_enable": []}
    cycles = {"count": 0}

    async def bench(ctx):
        for k in range(updates):
            for j in range(n):
                ctx.set(dut.current[j], int(current[k, j]))
                ctx.set(dut.position[j], int(position[k, j]))
                ctx.set(dut.velocity[j], int(velocity[k, j]))
            ctx.set(dut.update, 1)
            await ctx.tick()
            ctx.set(dut.update, 0)
            await ctx.tick().until(dut.done)
            cycles["count"] += ctx.get(dut.cycles)
            out["residual"].append([ctx.get(dut.residual[j]) for j in range(n)])
            out["contact"].append(ctx.get(dut.contact))
            out["collision"].append(ctx.get(dut.collision))
            out["torque_enable"].append(ctx.get(dut.torque_enable))

    sim = Simulator(dut)
    sim.add_clock(20e-9)
    sim.add_testbench(bench)
    start = time.perf_counter()
    sim.run()
    wall = time.perf_counter() - start
    return wall, cycles["count"], {key: np.array(value, dtype=np.int64) for key, value in out.items()}


def _plain_icarus_engine(verilog_path, top: str, program, recording, updates: int,
                         work: pathlib.Path) -> tuple[float, int]:
    """``vvp`` alone: a Verilog testbench with its own clock replays the same recorded inputs
    (``$readmemh``) for ``updates`` updates.  Returns (wall s, cycles); the wall time is that of
    the run minus that of a run with no update (start-up and loading)."""
    n = program.n_dof
    window = slice(ENGINE_START, ENGINE_START + updates)
    words = np.concatenate([recording.current[window], recording.position[window], recording.velocity[window]],
                           axis=1)                                   # (updates, 3 n)
    stimulus = work / "plain_stimulus.hex"
    stimulus.write_text("\n".join(f"{int(w) & 0xFFFFFFFF:08x}" for w in words.ravel()) + "\n")
    kinds = ("current", "position", "velocity")
    regs = "\n".join(f"  reg [31:0] {kind}{j} = 0;" for kind in kinds for j in range(n))
    widths = {"current": CURRENT_A.width, "position": 32, "velocity": 32}
    ports = ", ".join(f".{kind}__{j}({kind}{j}[{widths[kind] - 1}:0])" for kind in kinds for j in range(n))
    text = pathlib.Path(verilog_path).read_text()
    zero = {name: f"{_port_width(text, top, name)}'d0" for name in ("reg_address", "reg_data")}
    loads = "\n".join(f"        {kind}{j} = stimulus[{3 * n} * k + {i * n + j}];"
                       for i, kind in enumerate(kinds) for j in range(n))
    walls = []
    for count in (0, updates):
        bench = work / f"plain_{count}.v"
        bench.write_text(f"""`timescale 1ns/1ps
module plain_bench;
  reg clk = 0;
  reg update = 0;
  wire done;
  reg [31:0] stimulus [0:{max(1, 3 * n * updates) - 1}];
{regs}
  always #10 clk = ~clk;
  {top} dut(.clk(clk), .rst(1'b0), .update(update), .restart(1'b0), .clear(1'b0), .reg_write(1'b0),
    .reg_address({zero["reg_address"]}), .reg_data({zero["reg_data"]}), {ports}, .done(done));
  integer k;
  initial begin
    $readmemh("{stimulus.name}", stimulus);
    for (k = 0; k < {count}; k = k + 1) begin
      @(negedge clk) begin
{loads}
        update = 1;
      end
      @(negedge clk) update = 0;
      @(posedge done);
    end
    $finish;
  end
endmodule
""")
        binary = work / f"plain_{count}.vvp"
        subprocess.run(["iverilog", "-g2005", "-o", str(binary), str(bench), str(verilog_path)], check=True)
        start = time.perf_counter()
        subprocess.run(["vvp", "-n", str(binary)], check=True, stdout=subprocess.DEVNULL, cwd=work)
        walls.append(time.perf_counter() - start)
    return walls[1] - walls[0], updates * program.cycles_per_update()


def _port_width(verilog_text: str, module: str, port: str) -> int:
    body = verilog_text[verilog_text.index(f"module {module}("):]
    found = re.search(rf"^\s*input\s+(?:signed\s+)?(?:\[(\d+):0\]\s+)?{port};", body, re.M)
    return int(found.group(1)) + 1 if found.group(1) else 1


def _line(label: str, cycles: int, wall: float) -> float:
    rate = cycles / wall
    print(f"  {label:<34s} {cycles:>9d} cycles in {wall:7.2f} s: {rate:>9.0f} cycles/s")
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="paper-2r", choices=sorted(SIM_CLOCK_HZ))
    parser.add_argument("--engine-updates", type=int, default=300, help="Icarus engine updates")
    parser.add_argument("--amaranth-engine-updates", type=int, default=100)
    parser.add_argument("--top-updates", type=int, default=40, help="Icarus updates of the whole top")
    parser.add_argument("--amaranth-top-updates", type=int, default=8)
    args = parser.parse_args()
    if not icarus_available():
        sys.exit("Icarus Verilog (iverilog, vvp) not found: apt-get install iverilog")
    robot = load_robot(args.robot)
    program = observer_program(robot)
    recording = record_run(robot, RUN_TICKS)
    print(f"{robot.name}: {len(program.instructions)} instructions, {program.cycles_per_update()} cycles per update")

    with tempfile.TemporaryDirectory(prefix="bench-icarus-") as scratch:
        work = pathlib.Path(scratch)
        print("engine alone")
        wall, cycles, got = _amaranth_engine(program, recording, args.amaranth_engine_updates)
        window = slice(ENGINE_START, ENGINE_START + args.amaranth_engine_updates)
        mismatches = count_mismatches(got, model_outputs(program, recording.current[window],
                                                         recording.position[window], recording.velocity[window]))
        amaranth = _line(f"Amaranth ({mismatches} mismatches)", cycles, wall)
        path, top = write_engine(program, work / "engine")
        results, _ = run_cocotb(path, top, "cocotb_engine",
                                engine_stimulus(recording, args.engine_updates, start=ENGINE_START), work / "engine")
        window = slice(ENGINE_START, ENGINE_START + args.engine_updates)
        mismatches = count_mismatches(results, model_outputs(program, recording.current[window],
                                                             recording.position[window], recording.velocity[window]))
        icarus = _line(f"Icarus + cocotb ({mismatches} mismatches)", int(results["sim_cycles"]),
                       float(results["wall_s"]))
        wall, cycles = _plain_icarus_engine(path, top, program, recording, args.engine_updates, work / "engine")
        plain = _line("Icarus alone (vvp, no Python)", cycles, wall)
        print(f"  ratio Icarus/Amaranth: {icarus / amaranth:.2f} under cocotb, {plain / amaranth:.2f} alone")

        clock = SIM_CLOCK_HZ[robot.name]
        print(f"whole top at {clock / 1e6:g} MHz")
        design = build_fpga(robot, clock_hz=clock, program=program)
        top = design.top()
        requests = {-1: homing_requests(top, robot, recording, TOP_START)}
        began = time.perf_counter()
        twin = replay_top(design.top(), robot, recording, start=TOP_START, updates=args.amaranth_top_updates)
        amaranth = _line(f"Amaranth ({twin.mismatches} mismatches)", twin.cycles, time.perf_counter() - began)
        got = icarus_top(top, robot, recording, start=TOP_START, updates=args.top_updates, requests=requests,
                         work_dir=work / "top")
        mismatches = got["mismatches"]
        same = all(tuple(got["current_command"][k]) == twin.hdl[k][0] and tuple(got["residual"][k]) == twin.residuals[k][0]
                   for k in range(len(twin.hdl)))
        icarus = _line(f"Icarus + cocotb ({mismatches} mismatches)", int(got["sim_cycles"]), float(got["wall_s"]))
        print(f"  Amaranth and Icarus agree on the first {args.amaranth_top_updates} updates: {same}")
        print(f"  ratio Icarus/Amaranth: {icarus / amaranth:.2f}")


if __name__ == "__main__":
    main()
