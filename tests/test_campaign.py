"""host_tools.campaign: a seeded paper-2r campaign on a local Dask cluster, checked against runs
re-simulated one by one; worker-count independence; resuming; the command line."""

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from jointguard.host_tools.campaign import CampaignError, CampaignSpec, finished_runs, run_campaign
from jointguard.host_tools.campaign_diagnosis import Diagnoser
from jointguard.host_tools.campaign_families import FAMILIES, draw_run, parse_families
from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

SEED = 3


def _spec(runs, **kw):
    return CampaignSpec(robot="paper-2r", runs=runs, families=parse_families("all"), seed=SEED, **kw)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    stats = run_campaign(_spec(200), out, workers=2, progress=False)
    return out, stats, {r["index"]: r for r in finished_runs(out)}


def test_report_fields_follow_the_runs(campaign):
    out, stats, records = campaign
    assert stats["runs"] == 200 and stats["workers"] == 2 and set(records) == set(range(200))
    for key in ("runs", "wall_s", "workers", "families", "false_alarms_per_hour", "confusion", "recommended_observer"):
        assert key in stats
    assert json.loads((out / "campaign.json").read_text())["families"] == stats["families"]
    assert (out / "report.html").read_text().count("<img") >= 3
    for family, entry in stats["families"].items():
        runs = [r for r in records.values() if r["family"] == family]
        assert entry["runs"] == len(runs)
        if family == "free":
            continue
        detected = [r for r in runs if r["scales"]["1"]["crossing_s"] is not None or r["monitor_s"] is not None]
        assert entry["detection_rate"] == pytest.approx(len(detected) / len(runs), abs=1e-4)
        delays = [1e3 * (min(x for x in (r["scales"]["1"]["crossing_s"], r["monitor_s"]) if x is not None)
                         - r["onset_s"]) for r in detected]
        if delays:
            assert entry["delay_ms"]["max"] == pytest.approx(max(delays), abs=1e-3)
            assert entry["delay_ms"]["median"] == pytest.approx(float(np.median(delays)), abs=1e-3)
    total = sum(sum(row.values()) for row in stats["confusion"].values())
    assert total == 200
    toml = stats["recommended_observer"]["toml"]
    assert toml.startswith("[observer]") and "collision_threshold_nm" in toml


def test_records_equal_runs_simulated_one_by_one(campaign):
    """One run of each family, again through sim.closed_loop.simulate: same onset, detection and verdict."""
    _, _, records = campaign
    robot = load_robot("paper-2r")
    dynamics = Dynamics(robot)
    families = parse_families("all")
    config = ObserverConfig.for_robot(robot)
    diagnoser = Diagnoser(robot, config, dynamics)
    picked = {}
    for index, record in sorted(records.items()):
        picked.setdefault(record["family"], index)
    for family, index in picked.items():
        record = records[index]
        draw = draw_run(robot, dynamics, SEED, index, families)
        assert draw.family == family
        settings = SimulationSettings.for_robot(robot, scenario="free", observer_config=config, seed=draw.sim_seed)
        result = simulate(settings, scenario=copy.deepcopy(draw.scenario))
        assert record["onset_s"] == result.summary["collision_onset_s"]
        assert record["detection_time_s"] == result.summary["detection_time_s"]
        verdict = diagnoser.diagnose(result.series, result.summary["collision_onset_s"])
        assert (record["diagnosis"], record["diagnosis_joint"]) == (verdict.kind, verdict.joint), family
        assert record["max_abs_residual_before_onset_nm"] == result.summary["max_abs_residual_before_onset_nm"]


def test_one_worker_gives_the_same_records(campaign, tmp_path):
    _, _, records = campaign
    run_campaign(_spec(40), tmp_path, workers=1, progress=False)
    again = {r["index"]: r for r in finished_runs(tmp_path)}
    assert set(again) == set(range(40))
    for index, record in again.items():
        assert record == records[index]


def test_resume_keeps_finished_runs(campaign, tmp_path):
    _, _, records = campaign
    first = run_campaign(_spec(12), tmp_path, workers=2, progress=False)
    assert first["simulated_now"] == 12
    victims = sorted((tmp_path / "runs").glob("*.json"))[:3]
    kept = {p.name: p.stat().st_mtime_ns for p in sorted((tmp_path / "runs").glob("*.json"))[3:]}
    for path in victims:
        path.unlink()
    second = run_campaign(_spec(12), tmp_path, workers=2, progress=False)
    assert second["simulated_now"] == 3
    for name, stamp in kept.items():
        assert (tmp_path / "runs" / name).stat().st_mtime_ns == stamp      # not rewritten
    assert {r["index"]: r for r in finished_runs(tmp_path)} == {i: records[i] for i in range(12)}
    with pytest.raises(CampaignError, match="other settings"):
        run_campaign(_spec(12, reaction="stop"), tmp_path, workers=1, progress=False)


def test_draws_depend_on_seed_and_index_only():
    robot = load_robot("paper-2r")
    dynamics = Dynamics(robot)
    families = tuple(FAMILIES)
    forward = [draw_run(robot, dynamics, 9, i, families) for i in range(6)]
    backward = [draw_run(robot, dynamics, 9, i, families) for i in reversed(range(6))][::-1]
    for a, b in zip(forward, backward):
        assert (a.family, a.sim_seed, a.parameters) == (b.family, b.sim_seed, b.parameters)
    assert draw_run(robot, dynamics, 10, 0, families).sim_seed != forward[0].sim_seed
    with pytest.raises(ValueError, match="unknown"):
        parse_families("hard-hit,meteor")


def test_command_line(tmp_path):
    out = tmp_path / "c"
    done = subprocess.run([sys.executable, "-m", "jointguard", "campaign", "--robot", "paper-2r", "--runs", "4",
                           "--families", "hard-hit,free", "--workers", "1", "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    stats = json.loads(done.stdout)
    assert stats["runs"] == 4 and set(stats["families"]) <= {"hard-hit", "free"}
    bad = subprocess.run([sys.executable, "-m", "jointguard", "campaign", "--robot", "paper-2r", "--families",
                          "meteor", "--out", str(tmp_path / "d")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "meteor" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_fixed_point_observer_runs_one_by_one():
    """--observer fixed: the bit-exact observer with the FPGA's controller, on the single-run path."""
    from dataclasses import asdict

    from jointguard.host_tools.campaign import run_chunk
    spec = CampaignSpec(robot="paper-2r", runs=2, families=("hard-hit", "current-offset"), observer="fixed", seed=1)
    records = run_chunk(asdict(spec), None, [0, 1])
    assert [r["path"] for r in records] == ["single", "single"]
    assert [r["diagnosis"] for r in records] == [r["truth_class"] for r in records]
