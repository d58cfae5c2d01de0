"""The ``jointguard`` command line.

Owns argument parsing, output formatting and exit codes only: 0 on success, 2 on bad input
(one line on stderr naming the item), 1 on an internal failure.  The work is done by the
subpackages.
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main"]


class UsageError(Exception):
    """Bad input from the user; printed as one line, exit code 2."""


def _load_robot(text: str):
    from jointguard.sim.robot import load_robot
    return load_robot(text)


def _cmd_robots(args) -> int:
    from jointguard.sim.robot import builtin_robot_names
    for name in builtin_robot_names():
        robot = _load_robot(name)
        print(f"{name:12s} {robot.n_dof} DOF  {robot.source}")
    return 0


def _cmd_robot_show(args) -> int:
    robot = _load_robot(args.robot)
    print(json.dumps(robot.summary(), indent=2))
    return 0


def _cmd_scenarios(args) -> int:
    from jointguard.sim.scenarios import SCENARIOS
    for name, text in SCENARIOS.items():
        print(f"{name:14s} {text}")
    return 0


def _cmd_simulate(args) -> int:
    from jointguard.sim.closed_loop import SimulationSettings, simulate
    robot = _load_robot(args.robot)
    settings = SimulationSettings.for_robot(
        robot, scenario=args.scenario, observer=args.observer, reaction=args.reaction, gain_per_s=args.gain,
        threshold_nm=args.threshold, duration_s=args.duration, seed=args.seed,
        discretization=args.discretization, control_law=args.controller)
    result = simulate(settings)
    if args.out:
        from jointguard.host_tools.plots import write_run
        files = write_run(result, args.out)
        if not args.json:
            for path in files:
                print(f"wrote {path}")
    if args.json:
        print(json.dumps(result.summary))
    else:
        for key, value in result.summary.items():
            print(f"{key:34s} {value}")
    return 0


def _cmd_calibrate(args) -> int:
    from jointguard.sim.closed_loop import calibrate_thresholds
    robot = _load_robot(args.robot)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration {args.duration}; expected > 0 s")
    kw = {"duration_s": args.duration} if args.duration else {}
    if args.seed is not None:
        kw["seeds"] = (args.seed,)
    result = calibrate_thresholds(robot, args.gain, **kw)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"# paste into the robot file; largest collision-free |r| = {result['max_abs_residual_nm']} N·m")
    print("[observer]")
    print(f"gain_per_s = {result['gain_per_s']}")
    print(f"contact_threshold_nm = {result['contact_threshold_nm']}")
    print(f"collision_threshold_nm = {result['collision_threshold_nm']}")
    return 0


def _cmd_verify(args) -> int:
    from jointguard.host_tools.verify import verify
    robot = _load_robot(args.robot)
    report = verify(robot, updates=args.updates, seed=args.seed)
    if args.json:
        print(json.dumps(report))
    else:
        for key, value in report.items():
            print(f"{key:28s} {value}")
    return 0 if report["hdl_vs_model_mismatches"] == 0 and report["within_bound"] else 1


def _cmd_hdl_report(args) -> int:
    from jointguard.host_tools.report import ReportError, hdl_report
    robot = _load_robot(args.robot)
    try:
        # options not given keep hdl_report's defaults (one definition, in host_tools.report)
        given = {key: value for key, value in (("device", args.device), ("seed", args.seed), ("router", args.router),
                                               ("pnr_timeout_s", args.pnr_timeout)) if value is not None}
        report = hdl_report(robot, work_dir=args.work_dir, **given)
    except ReportError as exc:                  # a tool failed: not the user's input (exit 1)
        print(f"jointguard: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report))
    else:
        for key, value in report.items():
            print(f"{key:20s} {value}")
    return 0


def _cmd_hdl_export(args) -> int:
    from jointguard.hdl.export import export_verilog
    robot = _load_robot(args.robot)
    for path in export_verilog(robot, args.out):
        print(f"wrote {path}")
    return 0


def _parser() -> argparse.ArgumentParser:
    from jointguard.sim.controller import CONTROL_LAWS, REACTIONS
    parser = argparse.ArgumentParser(prog="jointguard", description=(
        "Sensorless collision detection for robot arms: simulate, verify and export the "
        "momentum observer."))
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("robots", help="list the built-in robots").set_defaults(func=_cmd_robots)
    robot = sub.add_parser("robot", help="inspect a robot description")
    robot_sub = robot.add_subparsers(dest="robot_command", required=True)
    show = robot_sub.add_parser("show", help="print the parsed model as JSON")
    show.add_argument("robot", help="built-in name or .toml/.urdf file")
    show.set_defaults(func=_cmd_robot_show)

    sub.add_parser("scenarios", help="list the simulation scenarios").set_defaults(func=_cmd_scenarios)

    sim = sub.add_parser("simulate", help="run the closed-loop plant with the observer")
    sim.add_argument("--robot", required=True, help="built-in name or .toml/.urdf file")
    sim.add_argument("--scenario", required=True, help="see 'jointguard scenarios'")
    sim.add_argument("--observer", default="float", choices=("float", "fixed", "hdl"))
    sim.add_argument("--reaction", default="zero-g", choices=REACTIONS)
    sim.add_argument("--controller", default="pd", choices=CONTROL_LAWS)
    sim.add_argument("--gain", type=float, default=None, help="observer gain K (1/s), all joints")
    sim.add_argument("--threshold", type=float, default=None,
                     help="collision threshold (N·m), all joints; the contact level is set to half of it")
    sim.add_argument("--discretization", default="exact", choices=("exact", "euler"))
    sim.add_argument("--duration", type=float, default=None, help="simulated seconds")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", default=None, help="directory for the time series (CSV) and plots (PNG)")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.set_defaults(func=_cmd_simulate)

    cal = sub.add_parser("calibrate", help="thresholds from a collision-free run of random excitation")
    cal.add_argument("--robot", required=True)
    cal.add_argument("--gain", type=float, default=None, help="observer gain K (1/s)")
    cal.add_argument("--duration", type=float, default=None, help="simulated seconds (default 30)")
    cal.add_argument("--seed", type=int, default=None, help="one seed instead of the default three")
    cal.add_argument("--json", action="store_true")
    cal.set_defaults(func=_cmd_calibrate)

    ver = sub.add_parser("verify", help="one sensor stream through the HDL pipeline, the bit-exact model and the float reference")
    ver.add_argument("--robot", required=True)
    ver.add_argument("--updates", type=int, default=300, help="observer updates (1 kHz)")
    ver.add_argument("--seed", type=int, default=0)
    ver.add_argument("--json", action="store_true")
    ver.set_defaults(func=_cmd_verify)

    hdl = sub.add_parser("hdl", help="gateware: export Verilog, implementation report")
    hdl_sub = hdl.add_subparsers(dest="hdl_command", required=True)
    export = hdl_sub.add_parser("export", help="write Verilog of the pipeline for a robot")
    export.add_argument("--robot", required=True)
    export.add_argument("--out", required=True)
    export.set_defaults(func=_cmd_hdl_export)
    report = hdl_sub.add_parser("report", help="synthesize, place and route for ECP5; print utilization and Fmax")
    report.add_argument("--robot", required=True)
    report.add_argument("--device", help="ECP5 device: 25k (default, LFE5U-25F), 45k or 85k")
    report.add_argument("--seed", type=int, help="nextpnr placement seed (default 1)")
    report.add_argument("--router", help="nextpnr router: router2 (default, fast) or router1 (slower, often a "
                                         "little faster result)")
    report.add_argument("--pnr-timeout", type=float,
                        help="stop nextpnr after this many seconds (default 1800; router2 can fail to converge)")
    report.add_argument("--work-dir", default=None,
                        help="keep the RTLIL, Verilog, netlist, logs and nextpnr's report here (default: a temporary directory)")
    report.add_argument("--json", action="store_true")
    report.set_defaults(func=_cmd_hdl_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    from jointguard.sim.robot import RobotDescriptionError
    from jointguard.hdl.qformat import FixedPointRangeError
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, RobotDescriptionError, FixedPointRangeError, ValueError, FileNotFoundError) as exc:
        print(f"jointguard: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
