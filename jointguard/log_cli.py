"""The ``jointguard`` commands that work on recorded logs: ``replay``, ``identify`` and
``calibrate --log``.

Owns their argument handling and output formatting only (``jointguard.cli`` owns the parser,
the exit codes and the shared observer options); the work is done by ``host_tools.logs``,
``host_tools.replay``, ``host_tools.identify`` and ``host_tools.thresholds``.
"""

from __future__ import annotations

import json

__all__ = ["cmd_replay", "cmd_identify", "cmd_calibrate"]


def _config(args, robot):
    from jointguard.cli import _observer_config
    if not hasattr(args, "threshold"):            # calibrate has no --threshold
        args.threshold = None
    return _observer_config(args, robot)


def _read_logs(paths, robot, columns):
    from jointguard.host_tools.logs import read_log
    return [read_log(path, robot, columns) for path in paths]


def cmd_replay(args) -> int:
    """``jointguard replay``: the observer over one log (``host_tools.replay``)."""
    from jointguard.cli import _load_robot, _print_report
    from jointguard.host_tools.replay import parse_injection, replay
    robot = _load_robot(args.robot)
    (log,) = _read_logs([args.log], robot, args.columns)
    config = _config(args, robot)
    if log.torque_nm is not None and args.friction is None:
        # a joint-torque sensor sits after the gear: the drive's friction is already out of τ
        config = config.with_options(friction_compensation="none")
    injection = parse_injection(args.inject, robot.n_dof) if args.inject else None
    motion = None
    if args.motion_thresholds:
        from jointguard.host_tools.thresholds import read_motion_thresholds
        motion = read_motion_thresholds(args.motion_thresholds, robot.n_dof)
    if args.onset is not None and not args.onset >= 0:
        raise ValueError(f"--onset {args.onset}; expected >= 0 s after the log's start")
    result = replay(robot, log, config, observer=args.observer, injection=injection, onset_s=args.onset,
                    motion_thresholds=motion)
    if args.out:
        from jointguard.host_tools.plots import write_replay
        files = write_replay(result, args.out)
        if not args.json:
            for path in files:
                print(f"wrote {path}")
    _print_report(result.summary, args.json, 34)
    return 0


def _table(validation: dict, n: int) -> list[str]:
    lines = ["joint  nominal max  nominal rms  identified max  identified rms   (N·m, held-back rows)"]
    nominal, identified = validation["nominal"], validation["identified"]
    for j in range(n):
        lines.append(f"{j + 1:5d}  {nominal['max_nm'][j]:11.3f}  {nominal['rms_nm'][j]:11.3f}  "
                     f"{identified['max_nm'][j]:14.3f}  {identified['rms_nm'][j]:14.3f}")
    return lines


def cmd_identify(args) -> int:
    """``jointguard identify``: friction from collision-free logs (``host_tools.identify``)."""
    from jointguard.cli import _load_robot
    from jointguard.host_tools.identify import identify, write_robot_file
    try:
        com = [float(x) for x in args.payload_com.split(",")]
    except ValueError:
        com = None
    if com is None or len(com) != 3:
        raise ValueError(f"--payload-com {args.payload_com!r}; expected X,Y,Z in m (the last link's frame)")
    robot = _load_robot(args.robot)
    logs = _read_logs(args.log, robot, args.columns)
    config = _config(args, robot)
    result = identify(robot, logs, config, friction_kind=args.friction, armature=args.armature,
                      holdout=args.holdout, payload=args.payload, payload_com_m=com)
    written = None
    if args.out:
        source = _robot_file(args.robot)
        note = (f"Identified by `jointguard identify` ({result.friction_kind} friction"
                f"{', armature' if args.armature else ''}"
                f"{f', payload {result.payload_kg:.4g} kg' if result.payload_kg is not None else ''}, "
                f"λ = {result.gain_per_s:g} 1/s) from "
                f"{', '.join(log.path for log in logs)}, the last {args.holdout:.0%} of each held back.\n"
                "Held-back max |r| per joint (N·m): nominal "
                f"{result.validation['nominal']['max_nm']}, identified {result.validation['identified']['max_nm']}.\n"
                f"Source robot file: {source}")
        written = write_robot_file(source, result, args.out, note)
    if args.json:
        summary = result.summary()
        summary["written"] = str(written) if written else None
        print(json.dumps(summary))
        return 0
    for j, friction in enumerate(result.friction):
        values = {k: round(v, 4) for k, v in vars(friction).items()}
        arm = "" if result.armature_kgm2 is None else f" armature_kgm2={result.armature_kgm2[j]:.4f}"
        print(f"joint {j + 1}: {values}{arm}")
    if result.payload_kg is not None:
        print(f"payload: {result.payload_kg:.4f} kg at {list(result.payload_com_m)} m (last link's frame)")
    print("\n".join(_table(result.validation, robot.n_dof)))
    if written:
        print(f"wrote {written}")
    return 0


def _robot_file(text: str):
    """The TOML file behind a robot argument (a built-in name or a .toml path)."""
    from importlib import resources
    from pathlib import Path
    from jointguard.sim.robot import builtin_robot_names
    if text in builtin_robot_names():
        return Path(str(resources.files("jointguard.sim.robots") / f"{text}.toml"))
    path = Path(text)
    if path.suffix.lower() != ".toml":
        raise ValueError(f"--out needs the robot as a TOML robot file or a built-in name, got {text!r} "
                         "(write a TOML file with kind = \"urdf\" that references the URDF; README 'Robot files')")
    return path


def cmd_calibrate(args) -> int:
    """``jointguard calibrate``: from logs with ``--log`` (``host_tools.thresholds``), else the
    simulated calibration of ``jointguard.cli``."""
    from jointguard.cli import _cmd_calibrate, _load_robot
    if not args.log:
        if args.motion:
            raise ValueError("--motion needs --log (motion-dependent thresholds are calibrated from logs)")
        return _cmd_calibrate(args)
    from jointguard.host_tools.thresholds import calibrate_from_logs, write_motion_thresholds
    robot = _load_robot(args.robot)
    logs = _read_logs(args.log, robot, args.columns)
    result = calibrate_from_logs(robot, logs, _config(args, robot), motion=bool(args.motion))
    if args.motion:
        result["motion_file"] = str(write_motion_thresholds(args.motion, result))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"# paste into the robot file; largest collision-free |r| = {result['max_abs_residual_nm']} N·m "
          f"over {result['samples']} logged samples")
    print("[observer]")
    for key in ("gain_per_s", "friction_kind", "rest_friction", "integration", "contact_threshold_nm",
                "collision_threshold_nm"):
        print(f"{key} = {json.dumps(result[key])}")
    if args.motion:
        print(f"# motion-dependent thresholds written to {result['motion_file']} "
              f"(jointguard replay --motion-thresholds); below the fixed level on "
              f"{result['motion_below_fixed_share']} of the samples per joint")
    return 0
