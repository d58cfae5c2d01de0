"""host_tools.campaign_diagnosis on the campaign's families: sensor faults told from collisions,
with the joint named; the monitors stay quiet on collision-free motion."""

from collections import Counter
from dataclasses import asdict

import numpy as np
from jointguard.host_tools.campaign import CampaignSpec, run_chunk
from jointguard.host_tools.campaign_diagnosis import Diagnoser, STUCK_SAMPLES
from jointguard.host_tools.campaign_families import SENSOR_FAMILIES
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot


def _records(families, runs, seed):
    spec = CampaignSpec(robot="paper-2r", runs=runs, families=families, seed=seed)
    return run_chunk(asdict(spec), None, list(range(runs)))


def test_sensor_faults_are_named_with_their_joint():
    records = _records(SENSOR_FAMILIES, 50, 21)
    by_family = Counter(r["family"] for r in records)
    right = Counter(r["family"] for r in records
                    if r["diagnosis"] == r["truth_class"] and r["diagnosis_joint"] == r["truth_joint"])
    assert set(by_family) == set(SENSOR_FAMILIES)
    for family, count in by_family.items():
        assert right[family] >= 0.9 * count, (family, right[family], count)
    assert sum(right.values()) >= 0.95 * len(records)
    assert all(r["monitor_s"] is not None and r["monitor_s"] >= r["onset_s"] for r in records)


def test_collisions_and_free_motion_do_not_trip_the_monitors():
    records = _records(("hard-hit", "clamp", "iso-hand", "free"), 24, 22)
    for r in records:
        assert r["monitor_s"] is None and r["monitor_false_alarms"] == 0, r["family"]
        if r["family"] != "free":
            assert r["diagnosis"] == "collision", (r["index"], r["diagnosis_reason"])


def test_monitors_on_synthetic_streams():
    robot = load_robot("paper-2r")
    diagnoser = Diagnoser(robot, ObserverConfig.for_robot(robot))
    ticks, n = 400, robot.n_dof
    rng = np.random.default_rng(0)
    command = np.tile(np.linspace(0.2, 1.0, ticks)[:, None], (1, n))
    noise = diagnoser.current_sigma_a * rng.standard_normal((ticks, n))
    measured = np.vstack([command[:1], command[:-1]]) + noise
    series = {"t_s": np.arange(ticks) * 1e-3, "current_cmd_a": command, "current_meas_a": measured,
              "q_meas_rad": np.zeros((ticks, n)), "qd_est_rad_s": np.zeros((ticks, n))}
    assert diagnoser.monitors(series) == []
    offset = dict(series, current_meas_a=measured + np.where(np.arange(ticks)[:, None] >= 200, [0.0, 0.3], 0.0))
    (tick, joint, kind), = diagnoser.monitors(offset)
    assert (joint, kind) == (1, "current") and 200 <= tick <= 240
    assert diagnoser._current_kind(offset, tick, joint) == "current_offset"
    gain = dict(series, current_meas_a=measured * np.where(np.arange(ticks)[:, None] >= 200, [1.0, 1.3], 1.0))
    (tick, joint, kind), = diagnoser.monitors(gain)
    assert diagnoser._current_kind(gain, tick, joint) == "current_gain"
    stuck = measured.copy()
    stuck[100:, 0] = stuck[100, 0]
    trips = diagnoser.monitors(dict(series, current_meas_a=stuck))
    assert (100 + STUCK_SAMPLES - 1, 0, "adc_stuck") in trips
    lost = -100 * 2 * np.pi / robot.joints[1].counts_per_joint_rev          # 100 counts (rad)
    jump = dict(series, q_meas_rad=np.where(np.arange(ticks)[:, None] >= 300, [0.0, lost], 0.0))
    assert diagnoser.monitors(jump) == [(300, 1, "encoder_loss")]
