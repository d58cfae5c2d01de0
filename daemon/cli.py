"""``jointguard daemon`` and ``jointguard ctl``: their arguments, output and exit codes.

Owns :func:`cmd_daemon` (load the config — a refused value exits 2 before the bus is opened —,
start, supervise until SIGTERM/SIGINT, close every log), :func:`cmd_ctl` (``status [--json]``,
``move``, ``stop``, ``reset``, ``reaction``, ``watch``: a live ``rich`` view of residuals against
thresholds) and the two ``add_*_parser`` functions ``jointguard.cli`` calls.  Exit codes: 0, 1
(bring-up refused / no daemon / a refused request), 2 (bad input).
"""

from __future__ import annotations

import faulthandler
import json
import pathlib
import signal
import sys
import time
import tomllib

__all__ = ["cmd_daemon", "cmd_ctl", "add_daemon_parser", "add_ctl_parser", "socket_path_of"]


def cmd_daemon(args) -> int:
    from .config import load_config
    from .master import BringUpError
    from .service import DaemonError, JointGuardDaemon
    config = load_config(args.config)              # ConfigError (ValueError): exit 2, nothing sent
    waypoints = None
    if getattr(args, "waypoints", None):
        from .motion import read_waypoints
        waypoints = read_waypoints(args.waypoints, config.n_joints)     # MotionError (ValueError): exit 2
    faulthandler.register(signal.SIGUSR1)           # kill -USR1 PID: every thread's stack on stderr
    from jointguard.can_bus import respond_quickly, set_realtime_priority
    respond_quickly()                               # the reaction worker wakes without waiting 5 ms
    if getattr(args, "rt_priority", None) is not None:          # before any thread starts: they inherit it
        print(f"jointguard daemon: {set_realtime_priority(args.rt_priority)}", file=sys.stderr, flush=True)
    daemon = JointGuardDaemon(config)

    def stop(signum, frame):
        daemon.request_stop()
        # a stop that hangs (a bus call that never returns) must not outlive systemd's patience
        # silently: after 15 s every thread's stack goes to stderr and the process exits
        faulthandler.dump_traceback_later(15.0, exit=True)

    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            daemon.start(waypoints)
        except BringUpError as exc:
            daemon.events.write("bring_up_failed", error=str(exc))
            print(f"jointguard daemon: bring-up stopped: {exc}", file=sys.stderr)
            return 1
        except DaemonError as exc:              # the move given with --waypoints was refused
            daemon.events.write("start_failed", error=str(exc))
            print(f"jointguard daemon: {exc}", file=sys.stderr)
            return 1
        import gc
        gc.freeze()             # bring-up's objects out of the collector's sight: no long pauses in a reaction
        daemon.run()
    finally:
        daemon.close()
        faulthandler.cancel_dump_traceback_later()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"jointguard daemon: stopped; logs in {config.log_dir}", file=sys.stderr)
    return 0


def socket_path_of(args) -> pathlib.Path:
    """``--socket``, else the ``[control] socket`` of ``--config``, else the default."""
    from .config import default_socket_path
    if getattr(args, "socket", None):
        return pathlib.Path(args.socket)
    if getattr(args, "config", None):
        try:
            data = tomllib.loads(pathlib.Path(args.config).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"--config {args.config}: {exc}") from None
        sock = data.get("control", {}).get("socket")
        if sock:
            return pathlib.Path(sock)
    return default_socket_path()


def _bar(value: float, threshold: float | None, width: int = 30) -> str:
    if not threshold:
        return ""
    filled = min(width, int(round(abs(value) / threshold * width * 0.5)))
    mark = width // 2
    cells = ["█" if k < filled else "·" for k in range(width)]
    cells[mark] = "|"
    return "".join(cells)


def _watch_table(status: dict):
    from rich.table import Table
    node = status.get("node") or {}
    title = (f"jointguard  state {status['state']}  {status.get('detail') or ''}  "
             f"cia402 {node.get('cia402', '?')}  reaction {node.get('reaction', '?')}")
    table = Table(title=title)
    for column in ("joint", "position rad", "current A", "residual N·m", "contact N·m", "collision N·m",
                   "|r| vs collision (| = threshold)"):
        table.add_column(column, justify="right" if column != "|r| vs collision (| = threshold)" else "left")
    for j, joint in enumerate(status.get("joints", [])):
        r, contact, collision = joint["residual_nm"], joint["contact_threshold_nm"], joint["collision_threshold_nm"]
        style = "red" if collision and abs(r) > collision else "yellow" if contact and abs(r) > contact else ""
        table.add_row(str(j + 1), f"{joint['position_rad']:+.4f}", f"{joint['current_a']:+.3f}", f"[{style}]{r:+.3f}[/]"
                      if style else f"{r:+.3f}", f"{contact:.3f}", f"{collision:.3f}", _bar(r, collision))
    event = status.get("last_event")
    if event:
        table.caption = f"last event: {event.get('kind')} {json.dumps({k: v for k, v in event.items() if k not in ('time', 'kind')})[:120]}"
    return table


def cmd_ctl(args) -> int:
    from .control import NoDaemon, request
    path = socket_path_of(args)
    command = args.ctl_command
    try:
        if command == "watch":
            from rich.live import Live
            with Live(_watch_table(_checked(request(path, {"command": "status"}))), refresh_per_second=10) as live:
                while True:
                    time.sleep(1.0 / args.rate)
                    live.update(_watch_table(_checked(request(path, {"command": "status"}))))
        req = {"command": command}
        if command == "move":
            target = args.target or None
            if (target is None) == (args.waypoints is None):
                raise ValueError("ctl move: give joint positions (rad) or --waypoints FILE, not both or neither")
            if target is not None:
                req["target_rad"] = target
            else:
                req["waypoints"] = str(pathlib.Path(args.waypoints).resolve())
        elif command == "reaction":
            req.update(level=args.level, fpga=args.fpga, daemon=args.daemon)
        answer = request(path, req)
    except NoDaemon as exc:
        print(f"jointguard ctl: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    except _Refused as exc:
        print(f"jointguard ctl: {exc}", file=sys.stderr)
        return 1
    if not answer.get("ok"):
        print(f"jointguard ctl: {command} refused: {answer.get('error')}", file=sys.stderr)
        return 1
    answer.pop("ok")
    if command == "status" and not args.json:
        _print_status(answer)
    else:
        print(json.dumps(answer, default=str))
    return 0


class _Refused(RuntimeError):
    pass


def _checked(answer: dict) -> dict:
    if not answer.get("ok"):
        raise _Refused(answer.get("error"))
    return answer


def _print_status(s: dict) -> None:
    node = s.get("node") or {}
    print(f"state {s['state']}{' (' + s['detail'] + ')' if s.get('detail') else ''}; node {s['node_id']} on {s['bus']}; "
          f"NMT {s.get('nmt')}, CiA 402 {node.get('cia402')}, reaction {node.get('reaction')}")
    for j, joint in enumerate(s.get("joints", [])):
        print(f"  joint {j + 1}: q {joint['position_rad']:+.4f} rad  i {joint['current_a']:+.3f} A  "
              f"r {joint['residual_nm']:+.3f} N·m  (contact {joint['contact_threshold_nm']:.3f}, "
              f"collision {joint['collision_threshold_nm']:.3f})")
    if s.get("last_event"):
        e = s["last_event"]
        print(f"  last event: {e.get('kind')} {json.dumps({k: v for k, v in e.items() if k not in ('time', 'kind')})}")
    lat = s.get("reaction_latency") or {}
    if lat.get("count"):
        print(f"  reaction latency: median {lat['median_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms ({lat['count']})")


def add_daemon_parser(sub) -> None:
    """``daemon`` under the top-level subparsers ``sub``."""
    daemon = sub.add_parser("daemon", help="the CANopen master of the FPGA node: bring-up, motion, reactions, logs")
    daemon.add_argument("--config", required=True, help="TOML file (see daemon/example.toml)")
    daemon.add_argument("--rt-priority", type=int, default=None, metavar="N",
                        help="run with SCHED_FIFO priority N (1 .. 99; needs CAP_SYS_NICE): the reaction latency "
                             "on a loaded machine (default: normal priority)")
    daemon.add_argument("--waypoints", default=None,
                        help="file: one line of joint positions (rad) per waypoint, moved to once the node is up "
                             "(as ctl move --waypoints; in lockstep before the first SYNC)")
    daemon.set_defaults(func=cmd_daemon)


def add_ctl_parser(sub) -> None:
    """``ctl`` under the top-level subparsers ``sub``."""
    ctl = sub.add_parser("ctl", help="talk to a running daemon over its control socket")
    ctl.add_argument("--socket", default=None, help="control socket (default: the config's, else $XDG_RUNTIME_DIR/jointguard.sock)")
    ctl.add_argument("--config", default=None, help="the daemon's TOML (for its control socket)")
    ctl_sub = ctl.add_subparsers(dest="ctl_command", required=True)
    status = ctl_sub.add_parser("status", help="state, joints, residuals, thresholds, last event")
    status.add_argument("--json", action="store_true", help="one JSON object")
    move = ctl_sub.add_parser("move", help="point-to-point (joint positions in rad) or a waypoint file")
    move.add_argument("target", nargs="*", type=float, default=None, help="joint positions, rad")
    move.add_argument("--waypoints", default=None, help="file: one line of joint positions (rad) per waypoint")
    ctl_sub.add_parser("stop", help="abort the motion and quick-stop the drive")
    ctl_sub.add_parser("reset", help="clear the flags and the reaction, enable operation again")
    reaction = ctl_sub.add_parser("reaction", help="change a level's reaction")
    reaction.add_argument("level", choices=("contact", "collision"))
    reaction.add_argument("--fpga", default=None, help="none, stop, zero-g, reflex, cut-torque")
    reaction.add_argument("--daemon", default=None, help="none, hold, backoff, admittance")
    watch = ctl_sub.add_parser("watch", help="live view of residuals against thresholds")
    watch.add_argument("--rate", type=float, default=10.0, help="refreshes per second")
    ctl.set_defaults(func=cmd_ctl)
    for p in (status, move, reaction, watch):
        p.set_defaults(func=cmd_ctl)
