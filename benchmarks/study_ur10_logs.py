"""The UR10 logs (tests/data/ur10-ext-observer): held-back residuals and detection delays.

Prints the two README tables of "Real logs": (1) max and RMS |r| per joint on the held-back 30 %
of no_torque.csv and ur-static.csv with the URDF's nominal model (no friction) and with the
friction identified on the other 70 % (``jointguard identify``), with and without the armature
(and a payload);
(2) ``host_tools.log_study.detection_study``: false alarms and detection delays of ± test-torque
steps on the held-back parts for nominal / identified friction with fixed / motion-dependent
thresholds calibrated on the fit parts.  Run: ``python benchmarks/study_ur10_logs.py [gain]``
(about 30 s at K = 10 1/s).
"""

import pathlib
import sys

from jointguard.host_tools.identify import identify
from jointguard.host_tools.log_study import detection_study
from jointguard.host_tools.logs import read_log
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

DATA = pathlib.Path(__file__).resolve().parent.parent / "tests" / "data" / "ur10-ext-observer"
STEPS_NM = [40, 40, 40, 10, 10, 10]


def _cells(values):
    return ", ".join("–" if v is None else f"{v:g}" for v in values)


def main(gain: float = 10.0) -> None:
    robot = load_robot(DATA / "ur10.toml")
    logs = [read_log(DATA / name, robot, "ur10-ext-observer") for name in ("no_torque.csv", "ur-static.csv")]
    config = ObserverConfig.for_robot(robot, gain_per_s=gain)
    print(f"K = {gain:g} 1/s, rest friction {config.rest_friction}; held-back max / RMS |r| (N·m)")
    print("| model | " + " | ".join(f"j{j + 1} max / RMS" for j in range(6)) + " |")
    print("|---" * 7 + "|")
    plain = identify(robot, logs, config, friction_kind="paper")
    armature = identify(robot, logs, config, friction_kind="paper", armature=True)
    stribeck = identify(robot, logs, config, friction_kind="stribeck")
    payload = identify(robot, logs, config, friction_kind="paper", armature=True, payload=True)
    rows = [("URDF nominal, no friction", plain.validation["nominal"]),
            ("identified paper friction", plain.validation["identified"]),
            ("identified Stribeck friction", stribeck.validation["identified"]),
            ("identified paper friction + armature", armature.validation["identified"]),
            ("identified paper friction + armature + payload", payload.validation["identified"])]
    for name, stats in rows:
        print(f"| {name} | " + " | ".join(f"{m:.2f} / {r:.2f}" for m, r in zip(stats["max_nm"], stats["rms_nm"]))
              + " |")
    print("identified armature n²·J (kg·m²):", [round(float(a), 3) for a in armature.armature_kgm2])
    print(f"identified payload (point mass at the last link's origin): {payload.payload_kg:.3f} kg")
    print(f"\nsteps of ± {STEPS_NM} N·m every 1 s on the held-back parts, 0.5 s to detect")
    print("| set-up | false alarms | median delay j1…j6 (ms) | missed j1…j6 (of 28) |")
    print("|---|---|---|---|")
    for row in detection_study(robot, logs, config, step_nm=STEPS_NM, spacing_s=1.0):
        print(f"| {row['setup']} | {row['false_alarms']} | {_cells(row['median_delay_ms'])} | "
              f"{_cells(row['missed'])} |")


if __name__ == "__main__":
    main(*(float(a) for a in sys.argv[1:]))
