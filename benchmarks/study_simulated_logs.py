"""Simulated logs with a friction the observer does not know: identification errors and
detection delays (the README's "Simulated logs" tables).

Two 10 s collision-free runs of paper-2r (``free`` scenario, seeds 11 and 12) on a plant whose
Stribeck friction is the robot file's scaled by (static, Coulomb, viscous) = (1.5, 1.4, 0.6)
(``host_tools.log_study.simulated_logs``); Stribeck friction identified on the first 70 % of
each; steps of ± STEP N·m every 0.25 s on the held-back 30 % with each set-up's thresholds
calibrated on the fit parts (``host_tools.log_study.detection_study``).
Run: ``python benchmarks/study_simulated_logs.py [step_nm]`` (about a minute).
"""

import sys
import tempfile

from jointguard.host_tools.identify import identify
from jointguard.host_tools.log_study import detection_study, simulated_logs
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

SCALE = (1.5, 1.4, 0.6)
FIELDS = (("static_nm", 0), ("coulomb_nm", 1), ("viscous_nm_s_rad", 2))


def _cells(values):
    return ", ".join("–" if v is None else f"{v:g}" for v in values)


def main(step_nm: float = 1.0) -> None:
    robot = load_robot("paper-2r")
    config = ObserverConfig.for_robot(robot)
    with tempfile.TemporaryDirectory() as work:
        logs = simulated_logs(robot, config, work, friction_scale=SCALE)
        result = identify(robot, logs, config, friction_kind="stribeck")
        print("| joint | parameter | plant (truth) | nominal (error) | identified (error) |")
        print("|---|---|---|---|---|")
        for j, (joint, fitted) in enumerate(zip(robot.joints, result.friction)):
            for name, k in FIELDS:
                nominal = getattr(joint.friction, name)
                truth = SCALE[k] * nominal
                found = getattr(fitted, name)
                print(f"| {j + 1} | {name} | {truth:.3f} | {nominal:.3f} ({(nominal - truth) / truth:+.0%}) | "
                      f"{found:.3f} ({(found - truth) / truth:+.0%}) |")
        print(f"\nsteps of ± {step_nm:g} N·m every 0.25 s on the held-back parts (K = {config.gain_per_s[0]:g} 1/s)")
        print("| set-up | false alarms | median delay j1, j2 (ms) | worst (ms) | missed (of 24) |")
        print("|---|---|---|---|---|")
        for row in detection_study(robot, logs, config, friction_kind="stribeck", step_nm=step_nm, spacing_s=0.25):
            print(f"| {row['setup']} | {row['false_alarms']} | {_cells(row['median_delay_ms'])} | "
                  f"{_cells(row['worst_delay_ms'])} | {_cells(row['missed'])} |")


if __name__ == "__main__":
    main(*(float(a) for a in sys.argv[1:]))
