"""The ``jointguard`` commands of the CAN protocol: ``protocol export`` and ``bus load``.

Owns their arguments and output only (``jointguard.cli`` owns the parser and the exit codes);
the work is done by ``host_tools.protocol_export`` and ``protocol.busload``.
"""

from __future__ import annotations

import json

__all__ = ["cmd_protocol_export", "cmd_bus_load", "add_protocol_parser", "add_bus_load_parser"]


def cmd_protocol_export(args) -> int:
    """``jointguard protocol export``: the EDS, DBC, register map and PDO packing of a robot."""
    from jointguard.host_tools.protocol_export import export_protocol
    for path in export_protocol(args.robot, args.out, node_id=args.node_id):
        print(f"wrote {path}")
    return 0


def cmd_bus_load(args) -> int:
    """``jointguard bus load``: per message and total; above 70 % a one-line error (exit 2)."""
    from jointguard.host_tools.protocol_export import bus_load_report
    report = bus_load_report(args.robot, fd=args.fd, sync_hz=args.sync_hz)     # BusLoadError: exit 2
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{report['robot']}: {report['bus']}, SYNC {report['sync_hz']:g} Hz")
    for m in report["messages"]:
        cob = "" if m["cob_id"] is None else f"0x{m['cob_id']:03X}"
        length = f"{m['bits_per_frame']} bits" if "bits_per_frame" in m else f"{m['us_per_frame']} µs"
        print(f"  {m['name']:28s} {cob:6s} {m['bytes']:2d} B  {length:>10s}  {m['frames_per_s']:8.1f}/s  {m['percent']:7.3f} %")
    print(f"  {'cyclic':28s} {report['cyclic_percent']:7.3f} %")
    print(f"  {'total':28s} {report['total_percent']:7.3f} % (limit {report['limit_percent']} %)")
    return 0


def add_protocol_parser(sub) -> None:
    """``protocol export`` under the top-level subparsers ``sub``."""
    protocol = sub.add_parser("protocol", help="the CAN message set: device files")
    protocol_sub = protocol.add_subparsers(dest="protocol_command", required=True)
    export = protocol_sub.add_parser("export", help="write the EDS, DBC, register map and PDO packing of a robot")
    export.add_argument("--robot", required=True, help="built-in name or .toml/.urdf file")
    export.add_argument("--out", required=True, help="directory")
    export.add_argument("--node-id", type=int, default=1, help="CANopen node-ID (default 1)")
    export.set_defaults(func=cmd_protocol_export)


def add_bus_load_parser(bus_sub) -> None:
    """``bus load`` under the ``bus`` subparsers ``bus_sub``."""
    load = bus_sub.add_parser("load", help="bus load of a robot's message set (refused above 70 %%)")
    load.add_argument("--robot", required=True)
    load.add_argument("--fd", action="store_true", help="CAN FD at 1 Mbit/s arbitration, 5 Mbit/s data")
    load.add_argument("--sync-hz", type=float, default=None, help="SYNC rate (default: the robot's default)")
    load.add_argument("--json", action="store_true", help="print one JSON object (key total_percent)")
    load.set_defaults(func=cmd_bus_load)
