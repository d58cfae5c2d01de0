"""The ``jointguard`` commands of the CAN bus and the emulator: ``bus serve`` and ``emulate``.

Owns their argument handling, log lines and output only (``jointguard.cli`` owns the parser and
the exit codes); the work is done by ``host_tools.bus_server``, ``host_tools.emulator`` and
``jointguard.can_bus``.
"""

from __future__ import annotations

import logging
import pathlib
import signal
import sys
import time

__all__ = ["cmd_bus_serve", "cmd_emulate", "add_bus_serve_parser", "add_emulate_parser"]


def cmd_bus_serve(args) -> int:
    """``jointguard bus serve``: the loopback bus server until SIGINT/SIGTERM."""
    from jointguard.can_bus import describe
    from jointguard.host_tools.bus_server import BusServer
    server = BusServer(args.port, protocol=args.protocol, rt_priority=args.rt_priority)
    stopping = []
    server.start()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    config = server.config
    print(f"bus server ({server.protocol}) on 127.0.0.1:{server.port} (pid {server.pid}); python-can configuration: "
          f"{describe(config)}")
    if server.protocol == "socketcand":
        print(f"  e.g. can_logger -i socketcand -c {config['channel']} --bus-kwargs host=127.0.0.1 port={server.port} "
              "tcp_tune=True -f run.blf")
        print(f"       jointguard emulate --robot paper-2r --interface socketcand --channel {config['channel']} "
              f"--port {server.port}")
    else:
        print(f"  e.g. can_logger -i remote -c {config['channel']} -f run.blf")
        print(f"       jointguard emulate --robot paper-2r --interface remote --channel {config['channel']}")
    sys.stdout.flush()
    while not stopping and server.running:
        time.sleep(0.1)
    code = server.exit_code
    server.stop()
    if stopping:
        print("bus server stopped")
        return 0
    print(f"jointguard: error: the bus server exited with code {code}", file=sys.stderr)
    return 1


def cmd_emulate(args) -> int:
    """``jointguard emulate``: the robot's plant, sensors and FPGA on a CAN bus until the
    duration or SIGINT/SIGTERM; the summary printed, the run file written with ``--out``."""
    from jointguard.can_bus import bus_config
    from jointguard.cli import _load_robot, _print_report
    from jointguard.host_tools.emulator import Emulator, EmulatorSettings
    logging.basicConfig(format="jointguard emulate: %(message)s", level=logging.INFO, stream=sys.stderr)
    from jointguard.can_bus import respond_quickly, set_realtime_priority
    respond_quickly()                               # frames act when received, not 5 ms later
    priority = set_realtime_priority(args.rt_priority)      # before the bus's notifier thread starts
    if args.rt_priority is not None:
        logging.getLogger("jointguard.emulator").info("%s", priority)
    robot = _load_robot(args.robot)
    config = bus_config(args.interface, args.channel, args.bus_config, port=args.port)
    settings = EmulatorSettings(robot, scenario=args.scenario, fpga=args.fpga,
                                timing="lockstep" if args.lockstep else "realtime", duration_s=args.duration,
                                seed=args.seed, node_id=args.node_id)
    out = pathlib.Path(args.out) if args.out else None
    frames = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        frames = out / "frames.log"
    emulator = Emulator(settings, config, frames_log=frames)
    with emulator:
        emulator.install_signal_handlers()
        try:
            emulator.run()
        finally:
            emulator.restore_signal_handlers()
    result = emulator.result()
    if out is not None:
        from jointguard.host_tools.plots import write_run
        paths = write_run(result, out)
        if not args.json:
            for path in [*paths, frames]:
                print(f"wrote {path}")
    _print_report(result.summary, args.json)
    if result.summary.get("bus_errors"):
        print(f"jointguard: error: the CAN bus failed: {result.summary['bus_errors'][0]}", file=sys.stderr)
        return 1
    return 0


def _add_bus_options(parser) -> None:
    from jointguard.can_bus import BUS_CHANNEL, DEFAULT_PORT
    parser.add_argument("--interface", default=None,
                        help="python-can interface (socketcand, remote, socketcan, virtual, ...); default: the bus "
                             f"server, socketcand channel {BUS_CHANNEL} on 127.0.0.1:{DEFAULT_PORT}")
    parser.add_argument("--channel", default=None,
                        help=f"python-can channel ({BUS_CHANNEL} for socketcand, ws://127.0.0.1:P/ for remote, vcan0, ...)")
    parser.add_argument("--port", type=int, default=None,
                        help=f"socketcand: the bus server's TCP port on 127.0.0.1 (default {DEFAULT_PORT})")
    parser.add_argument("--bus-config", default=None, metavar="FILE",
                        help="python-can configuration file ([default] interface = ..., channel = ...)")


def add_bus_serve_parser(bus_sub) -> None:
    """``bus serve`` under the ``bus`` command's subparsers."""
    from jointguard.can_bus import DEFAULT_PORT
    from jointguard.host_tools.bus_server import PROTOCOLS
    serve = bus_sub.add_parser("serve", help="a CAN bus shared by processes on 127.0.0.1 (socketcand protocol, "
                                             "or python-can-remote)")
    serve.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port on 127.0.0.1 (default {DEFAULT_PORT})")
    serve.add_argument("--protocol", default=PROTOCOLS[0], choices=PROTOCOLS,
                       help="socketcand: our relay, clients use python-can's socketcand interface (default); "
                            "remote: python-can-remote's server (interface remote, ws://127.0.0.1:P/)")
    serve.add_argument("--rt-priority", type=int, default=None, metavar="N",
                       help="socketcand: the server with SCHED_FIFO priority N (1 .. 99; needs CAP_SYS_NICE)")
    serve.set_defaults(func=cmd_bus_serve)


def add_emulate_parser(sub) -> None:
    """``emulate`` under the top-level subparsers."""
    from jointguard.host_tools.emulator import FPGA_KINDS
    from jointguard.sim.scenarios import SCENARIOS
    emulate = sub.add_parser("emulate", help="the robot's plant, sensors and FPGA as a node on a CAN bus")
    emulate.add_argument("--robot", required=True, help="built-in name or .toml/.urdf file")
    emulate.add_argument("--fpga", default="model", choices=FPGA_KINDS,
                         help="model: the bit-exact top and CAN node; hdl: the whole FPGA's gateware on CXXRTL "
                              "(compiled on first use; far slower than real time)")
    emulate.add_argument("--scenario", default="free", choices=sorted(SCENARIOS),
                         help="what is in the workspace (see 'jointguard scenarios'; default free)")
    timing = emulate.add_mutually_exclusive_group()
    timing.add_argument("--realtime", action="store_true", help="simulated time follows the wall clock (default)")
    timing.add_argument("--lockstep", action="store_true", help="one SYNC period of simulated time per SYNC frame")
    _add_bus_options(emulate)
    emulate.add_argument("--node-id", type=int, default=1, help="the node's CANopen node-ID (default 1)")
    emulate.add_argument("--rt-priority", type=int, default=None, metavar="N",
                         help="run with SCHED_FIFO priority N (1 .. 99; needs CAP_SYS_NICE): --realtime keeps up "
                              "on a loaded machine (default: normal priority)")
    emulate.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    emulate.add_argument("--seed", type=int, default=0)
    emulate.add_argument("--out", default=None, help="directory for summary.json, timeseries.csv, plots, frames.log")
    emulate.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    emulate.set_defaults(func=cmd_emulate)
