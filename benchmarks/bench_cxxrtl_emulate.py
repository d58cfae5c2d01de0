"""``emulate --fpga hdl``: the whole FPGA (top + CAN node) on CXXRTL behind the bus, against ``--fpga model``.

Run: ``python benchmarks/bench_cxxrtl_emulate.py [--robot paper-2r] [--syncs N] [--fpga hdl model] [--move]
[--no-log] [--repeat N]``.

In one process, lockstep, frames handed to the emulator directly (the master script of
``tests/test_emulator.py``: SDO bring-up, NMT, CiA 402, one segment per joint, then SYNCs): for
``--fpga hdl`` and ``--fpga model``, the start-up (building the device; for hdl elaborating,
the CXXRTL cache look-up or compilation and the measured clock rate the emulator logs), the
simulated seconds per wall second and per CPU second of the timed SYNCs (their updates and
frames), the simulated clocks per second of the gateware, and whether the two runs' frames.log and time series are identical (with both kinds: ``--fpga`` chooses, e.g. ``--fpga model``
alone for the bit-exact models' own speed without the CXXRTL build).  The timed SYNCs follow a short
move (the arm then rests), or with ``--move`` one segment of 0.4 rad per joint that lasts all of
them (the arm moving: no repeated positions or velocities).  ``--no-log``: no ``frames.log``
(``emulate`` without ``--out``; the two kinds are then compared on their time series only).
``--repeat N``: each kind N times, alternating, every run's figures printed (the machine's noise).
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_emulator import _Direct  # noqa: E402


def run(fpga: str, robot: str, syncs: int, log_path, moving: bool = False) -> dict:
    start = time.perf_counter()
    direct = _Direct("free", robot=robot, fpga=fpga, frames_log=log_path)    # None: no frames.log
    start_up = time.perf_counter() - start
    direct.bring_up()
    direct.syncs(2)
    home = np.asarray(direct.dev.robot.home_rad, dtype=float)
    emu = direct.emu
    if moving:
        direct.move(home + 0.4, syncs * emu.sync_period_updates)
    else:
        direct.move(home + 0.05, 40)
    cycles_before = emu.node.sim.cycles if fpga == "hdl" else 0
    begun, begun_cpu = time.perf_counter(), time.process_time()
    direct.syncs(syncs)
    wall, cpu = time.perf_counter() - begun, time.process_time() - begun_cpu
    cycles = emu.node.sim.cycles - cycles_before if fpga == "hdl" else None
    simulated_s = syncs * emu.sync_period_updates / emu.update_hz
    summary = direct.close().summary
    columns = {key: np.array(values[:emu.loop.k]) for key, values in emu.loop.columns.items()}
    return {"start_up": start_up, "summary": summary, "columns": columns, "cycles": cycles, "wall": wall, "cpu": cpu,
            "simulated_s": simulated_s,
            "log": None if log_path is None else pathlib.Path(log_path).read_bytes()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="paper-2r")
    parser.add_argument("--syncs", type=int, default=40, help="timed SYNCs after the bring-up (default 40)")
    parser.add_argument("--fpga", nargs="+", choices=("hdl", "model"), default=["hdl", "model"],
                        help="which FPGA kinds to run (default both, then compared)")
    parser.add_argument("--move", action="store_true", help="time the SYNCs while the arm moves")
    parser.add_argument("--no-log", action="store_true", help="no frames.log (emulate without --out)")
    parser.add_argument("--repeat", type=int, default=1, metavar="N", help="runs per kind, alternating (default 1)")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat {args.repeat}: expected at least 1")
    logging.basicConfig(format="  log: %(message)s", level=logging.INFO)
    kinds = list(dict.fromkeys(args.fpga))
    runs = {fpga: [] for fpga in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeat):
            for fpga in kinds:
                log_path = None if args.no_log else pathlib.Path(tmp) / f"{fpga}{k}.log"
                runs[fpga].append(run(fpga, args.robot, args.syncs, log_path, args.move))
    print(f"emulate --lockstep, {args.robot}, free, bring-up + {args.syncs} SYNCs"
          + (", the arm moving" if args.move else ", the arm at rest after its move")
          + (", no frames.log" if args.no_log else ", frames.log written"))
    for fpga, results in runs.items():
        for r in results:
            s = r["summary"]
            line = (f"  --fpga {fpga:5s} start-up {r['start_up']:6.1f} s; {s['updates']} updates; the SYNCs' "
                    f"{r['simulated_s']:g} s: {r['simulated_s'] / r['wall']:.4g}x real time "
                    f"({r['simulated_s'] / r['cpu']:.4g}x per CPU s, {r['cpu'] / (r['simulated_s'] * 1e3) * 1e6:.1f} "
                    "µs CPU per ms simulated)")
            if r["cycles"]:
                line += f"; {r['cycles']:,} clocks, {r['cycles'] / r['wall']:,.0f} clocks/s"
            print(line)
    if len(runs) < 2:
        return
    hdl, model = runs["hdl"][0], runs["model"][0]
    same_columns = all(np.array_equal(model["columns"][k], hdl["columns"][k],
                                      equal_nan=model["columns"][k].dtype.kind == "f") for k in model["columns"])
    if model["log"] is not None:
        frames = model["log"].count(b"\n")
        print(f"  frames.log identical: {hdl['log'] == model['log']} ({frames} frames); "
              f"time series identical: {same_columns}")
    else:
        print(f"  time series identical: {same_columns}")


if __name__ == "__main__":
    main()
