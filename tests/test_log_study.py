"""host_tools.log_study: the three set-ups on the UR10 logs' held-back parts."""

from pathlib import Path

import numpy as np

from jointguard.host_tools.log_study import SETUPS, detection_study
from jointguard.host_tools.logs import read_log
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

UR10 = Path(__file__).parent / "data" / "ur10-ext-observer"


def test_identified_friction_detects_wrist_steps_sooner():
    robot = load_robot(UR10 / "ur10.toml")
    logs = [read_log(UR10 / name, robot, "ur10-ext-observer") for name in ("no_torque.csv", "ur-static.csv")]
    rows = detection_study(robot, logs, ObserverConfig.for_robot(robot, gain_per_s=10.0),
                           step_nm=[40, 40, 40, 10, 10, 10], spacing_s=4.0)
    assert [row["setup"] for row in rows] == [name for name, _, _ in SETUPS]
    assert len({tuple(row["injections_per_joint"]) for row in rows}) == 1
    nominal, identified = rows[0], rows[1]
    # the fixed levels come from the fit parts: identification lowers them on every joint
    assert np.all(np.array(identified["collision_threshold_nm"]) < np.array(nominal["collision_threshold_nm"]))
    for j in (4, 5):       # wrists: every 10 N·m step is seen, and sooner with the identified friction
        assert nominal["missed"][j] == identified["missed"][j] == 0
        assert identified["median_delay_ms"][j] < 0.7 * nominal["median_delay_ms"][j]
    # no step is seen before it happens; K = 10 1/s bounds how fast a step crosses a level
    for row in rows:
        for j, delay in enumerate(row["median_delay_ms"]):
            assert delay is None or delay >= 0


def test_simulated_logs_are_collision_free_native_logs(tmp_path):
    from jointguard.host_tools.log_study import simulated_logs
    robot = load_robot("paper-2r")
    (log,) = simulated_logs(robot, ObserverConfig.for_robot(robot), tmp_path, seeds=(3,), duration_s=0.5)
    assert log.samples == 500 and log.velocity_sampling == "mean" and log.current_a is not None
    table = np.genfromtxt(tmp_path / "free-seed3.csv", delimiter=",", names=True)
    assert not np.any(table["tau_ext_true_j1_nm"]) and not np.any(table["stop"])
