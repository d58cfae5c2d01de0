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


def _observer_config(args, robot):
    """The ``ObserverConfig`` of the robot file with the command line's observer options."""
    from jointguard.sim.observer_config import ObserverConfig
    return ObserverConfig.for_robot(robot, gain_per_s=args.gain, threshold_nm=args.threshold,
                                    friction_kind=args.friction, rest_friction=args.rest_friction,
                                    integration=args.integration)


def _print_report(report: dict, as_json: bool, width: int = 34) -> None:
    if as_json:
        print(json.dumps(report))
    else:
        for key, value in report.items():
            print(f"{key:{width}s} {value}")


def _cmd_simulate(args) -> int:
    from jointguard.host_tools.runs import simulate_run
    from jointguard.sim.closed_loop import SimulationSettings
    robot = _load_robot(args.robot)
    settings = SimulationSettings.for_robot(
        robot, scenario=args.scenario, observer_config=_observer_config(args, robot), observer=args.observer,
        reaction=args.reaction, duration_s=args.duration, seed=args.seed, control_law=args.controller)
    result = simulate_run(settings, simulator=args.simulator)
    if args.out:
        from jointguard.host_tools.plots import write_run
        files = write_run(result, args.out)
        if not args.json:
            for path in files:
                print(f"wrote {path}")
    _print_report(result.summary, args.json)
    return 0


def _cmd_calibrate(args) -> int:
    from jointguard.sim.closed_loop import calibrate_thresholds
    robot = _load_robot(args.robot)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration {args.duration}; expected > 0 s")
    kw = {"duration_s": args.duration} if args.duration else {}
    if args.seed is not None:
        kw["seeds"] = (args.seed,)
    result = calibrate_thresholds(robot, gain_per_s=args.gain, friction_kind=args.friction,
                                  rest_friction=args.rest_friction, integration=args.integration, **kw)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"# paste into the robot file; largest collision-free |r| = {result['max_abs_residual_nm']} N·m")
    print("[observer]")
    for key in ("gain_per_s", "friction_kind", "rest_friction", "integration", "contact_threshold_nm",
                "collision_threshold_nm"):
        print(f"{key} = {json.dumps(result[key])}")
    return 0


def _cmd_verify(args) -> int:
    from jointguard.host_tools.verify import verify
    robot = _load_robot(args.robot)
    report = verify(robot, updates=args.updates, seed=args.seed, observer_config=_observer_config(args, robot),
                    simulator=args.simulator)
    _print_report(report, args.json, 28)
    return 0 if report["hdl_vs_model_mismatches"] == 0 and report["within_bound"] else 1


def _cmd_hdl_report(args) -> int:
    from jointguard.host_tools.report import ReportError, hdl_report
    robot = _load_robot(args.robot)
    try:
        # options not given keep hdl_report's defaults (one definition, in host_tools.report)
        given = {key: value for key, value in (("device", args.device), ("seed", args.seed), ("router", args.router),
                                               ("pnr_timeout_s", args.pnr_timeout)) if value is not None}
        report = hdl_report(robot, work_dir=args.work_dir, config=_observer_config(args, robot),
                            with_node=not args.no_node, **given)
    except ReportError as exc:                  # a tool failed: not the user's input (exit 1)
        print(f"jointguard: error: {exc}", file=sys.stderr)
        return 1
    _print_report(report, args.json, 20)
    return 0


def _cmd_hdl_export(args) -> int:
    from jointguard.host_tools.export import export_verilog
    robot = _load_robot(args.robot)
    paths = export_verilog(robot, args.out, config=_observer_config(args, robot))
    design = json.loads(paths[-1].read_text())
    for path in paths:
        print(f"wrote {path}")
    print(f"program_sha256 {design['program_sha256']}")
    print(f"cycles_per_update {design['cycles_per_update']}")
    return 0


def _add_simulator_option(parser) -> None:
    """``--simulator``: what simulates the gateware (``host_tools.cxxrtl``: compiled CXXRTL by
    default where a C++ compiler is present, else the Amaranth simulator)."""
    from jointguard.host_tools.cxxrtl import SIMULATORS, default_simulator
    parser.add_argument("--simulator", choices=SIMULATORS, default=default_simulator(),
                        help="gateware simulator for the HDL: cxxrtl (compiled, default where g++ exists) or amaranth")


def _add_observer_options(parser, *, thresholds: bool = True) -> None:
    """The observer options every command that builds an observer takes (one list of choices,
    ``sim.observer_config``; unset options keep the robot file's ``[observer]`` value, else the
    defaults)."""
    from jointguard.sim.observer_config import FRICTION_KINDS, INTEGRATIONS, REST_FRICTIONS
    parser.add_argument("--gain", type=float, default=None, help="observer gain K (1/s), all joints")
    if thresholds:
        parser.add_argument("--threshold", type=float, default=None,
                            help="collision threshold (N·m), all joints; the contact level is set to half of it")
    parser.add_argument("--friction", choices=FRICTION_KINDS, default=None, help="the observer's friction model")
    parser.add_argument("--rest-friction", choices=REST_FRICTIONS, default=None,
                        help="friction of a joint at rest: the model's, or the paper's eq. 16 stick branch")
    parser.add_argument("--integration", "--discretization", dest="integration", choices=INTEGRATIONS, default=None,
                        help="the residual's integration over one sample")


def _parser() -> argparse.ArgumentParser:
    from jointguard.log_cli import cmd_calibrate, cmd_identify, cmd_replay
    from jointguard.sim.closed_loop import OBSERVER_KINDS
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
    sim.add_argument("--observer", default="float", choices=OBSERVER_KINDS)
    _add_simulator_option(sim)
    sim.add_argument("--reaction", default="zero-g", choices=REACTIONS)
    sim.add_argument("--controller", default="pd", choices=CONTROL_LAWS)
    _add_observer_options(sim)
    sim.add_argument("--duration", type=float, default=None, help="simulated seconds")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", default=None, help="directory for the time series (CSV) and plots (PNG)")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.set_defaults(func=_cmd_simulate)

    cal = sub.add_parser("calibrate", help="thresholds from a collision-free run of random excitation")
    cal.add_argument("--robot", required=True)
    _add_observer_options(cal, thresholds=False)
    cal.add_argument("--duration", type=float, default=None, help="simulated seconds (default 30)")
    cal.add_argument("--seed", type=int, default=None, help="one seed instead of the default three")
    cal.add_argument("--log", nargs="+", default=None, help="calibrate from these collision-free logs instead (CSV)")
    cal.add_argument("--columns", default=None, help="column map of the logs: 'ur10-ext-observer' or a TOML file")
    cal.add_argument("--motion", default=None, metavar="FILE",
                     help="with --log: also fit r_th = c0 + c1|q̇| + c2|τ_m| per joint, written to FILE (TOML)")
    cal.add_argument("--json", action="store_true")
    cal.set_defaults(func=cmd_calibrate)

    rep = sub.add_parser("replay", help="run the observer over a recorded log (CSV)")
    rep.add_argument("--robot", required=True)
    rep.add_argument("--log", required=True, help="time, positions, [velocities], motor currents or joint torques")
    rep.add_argument("--columns", default=None, help="column map: 'ur10-ext-observer' or a TOML file (default: "
                                                     "the header names, as timeseries.csv)")
    rep.add_argument("--observer", default="float", choices=("float", "fixed"),
                     help="fixed: the bit-exact engine, on the log resampled to its update rate")
    _add_observer_options(rep)
    rep.add_argument("--inject", default=None, help="test torque, e.g. 'joint=2,step=10,at=5.0' (N·m, s from the "
                                                    "log's start); ramp=/pulse= take duration=")
    rep.add_argument("--onset", type=float, default=None, help="known contact onset (s from the log's start)")
    rep.add_argument("--motion-thresholds", default=None, help="motion-dependent thresholds (calibrate --motion)")
    rep.add_argument("--out", default=None, help="directory for the time series (CSV), summary and figure")
    rep.add_argument("--json", action="store_true")
    rep.set_defaults(func=cmd_replay)

    ident = sub.add_parser("identify", help="friction from collision-free logs, cross-validated")
    ident.add_argument("--robot", required=True)
    ident.add_argument("--log", nargs="+", required=True)
    ident.add_argument("--columns", default=None, help="column map: 'ur10-ext-observer' or a TOML file")
    _add_observer_options(ident, thresholds=False)
    ident.add_argument("--armature", action="store_true", help="also fit each joint's reflected rotor inertia")
    ident.add_argument("--payload", action="store_true", help="also fit a point payload's mass on the last link")
    ident.add_argument("--payload-com", default="0,0,0", metavar="X,Y,Z",
                       help="the payload's point in the last link's frame (m; default its origin)")
    ident.add_argument("--holdout", type=float, default=0.3, help="share of each log (its end) held back")
    ident.add_argument("--out", default=None, help="write the identified robot file (TOML)")
    ident.add_argument("--json", action="store_true")
    ident.set_defaults(func=cmd_identify)

    ver = sub.add_parser("verify", help="one sensor stream through the whole FPGA top, its bit-exact model and the float reference")
    ver.add_argument("--robot", required=True)
    ver.add_argument("--updates", type=int, default=300, help="observer updates (1 kHz)")
    ver.add_argument("--seed", type=int, default=0)
    _add_simulator_option(ver)
    _add_observer_options(ver)
    ver.add_argument("--json", action="store_true")
    ver.set_defaults(func=_cmd_verify)

    hdl = sub.add_parser("hdl", help="gateware: export Verilog, implementation report")
    hdl_sub = hdl.add_subparsers(dest="hdl_command", required=True)
    export = hdl_sub.add_parser("export", help="write Verilog of the pipeline for a robot")
    export.add_argument("--robot", required=True)
    export.add_argument("--out", required=True)
    _add_observer_options(export)
    export.set_defaults(func=_cmd_hdl_export)
    report = hdl_sub.add_parser("report", help="synthesize, place and route for ECP5; print utilization and Fmax")
    report.add_argument("--robot", required=True)
    _add_observer_options(report)
    report.add_argument("--device", help="ECP5 device: 25k (default, LFE5U-25F), 45k or 85k")
    report.add_argument("--seed", type=int, help="nextpnr placement seed (default 1)")
    report.add_argument("--router", help="nextpnr router: router1 (default) or router2 (faster where it "
                                         "converges, often a slower result)")
    report.add_argument("--pnr-timeout", type=float,
                        help="stop nextpnr after this many seconds (default 5400; router1 took 53 min on the UR5 with seed 1)")
    report.add_argument("--work-dir", default=None,
                        help="keep the RTLIL, Verilog, netlist, logs and nextpnr's report here (default: a temporary directory)")
    report.add_argument("--no-node", action="store_true", help="the top alone, without the CAN node")
    report.add_argument("--json", action="store_true")
    report.set_defaults(func=_cmd_hdl_report)

    from jointguard.emulate_cli import add_bus_serve_parser, add_emulate_parser
    from jointguard.protocol_cli import add_bus_load_parser, add_protocol_parser
    bus = sub.add_parser("bus", help="the CAN bus: a loopback bus server for several processes; its load")
    bus_sub = bus.add_subparsers(dest="bus_command", required=True)
    add_bus_serve_parser(bus_sub)
    add_bus_load_parser(bus_sub)
    add_emulate_parser(sub)
    add_protocol_parser(sub)
    from jointguard.campaign_cli import add_campaign_parser
    add_campaign_parser(sub)
    from jointguard.daemon.cli import add_ctl_parser, add_daemon_parser
    add_daemon_parser(sub)
    add_ctl_parser(sub)
    from jointguard.demo_cli import add_demo_parser
    add_demo_parser(sub)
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
