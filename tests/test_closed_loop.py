"""sim.closed_loop: the paper's experiment and its claims, on the 2R arm and the UR5."""

import dataclasses

import numpy as np
import pytest

from jointguard.sim import kernels
from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import PAPER_SETTING
from jointguard.sim.robot import load_robot


def _run(robot, scenario, **kw):
    return simulate(SimulationSettings.for_robot(robot, scenario=scenario, **kw))


@pytest.fixture(scope="module")
def paper():
    return load_robot("paper-2r")


@pytest.fixture(scope="module")
def sheet_runs(paper):
    return {reaction: _run(paper, "paper-sheet", reaction=reaction) for reaction in ("zero-g", "none")}


def test_paper_sheet_detection_saves_the_sheet(sheet_runs):
    saved, torn = sheet_runs["zero-g"].summary, sheet_runs["none"].summary
    for summary in (saved, torn):
        assert summary["detected"] and summary["false_alarms"] == 0
        assert summary["isolated_link"] == 2                     # the sheet touches link 2
        assert summary["collision_onset_s"] is not None
    assert saved["sheet_torn"] is False and torn["sheet_torn"] is True
    assert saved["peak_contact_force_n"] < torn["peak_contact_force_n"]


def test_zero_g_backs_off_after_detection(sheet_runs):
    run = sheet_runs["zero-g"]
    t = run.series["t_s"]
    detected = run.summary["detection_time_s"]
    after = t > detected + 0.2
    # once in zero-g the sheet pushes the arm back out: the contact force decays to zero
    assert run.series["contact_force_n"][after][-1] == 0.0
    # and the commanded current is the gravity current of the measured pose only (no tracking
    # torque, no reaction torque): g(q_meas) / (n·Tc)
    robot = run.settings.robot
    dyn = Dynamics(robot)
    expected = np.array([dyn.gravity(q) for q in run.series["q_meas_rad"][after]]) / robot.torque_per_amp()
    assert np.allclose(run.series["current_cmd_a"][after], expected, rtol=0, atol=1e-9)
    assert np.abs(expected).max() > 0.01                      # gravity loads the arm (A): not trivially zero


def test_our_defaults_detect_five_times_sooner_than_the_paper(paper, sheet_runs):
    ours = sheet_runs["zero-g"].summary["detection_delay_ms"]
    theirs = _run(paper, "paper-sheet", reaction="zero-g", gain_per_s=PAPER_SETTING["gain_per_s"],
                  threshold_nm=PAPER_SETTING["threshold_nm"]).summary
    assert theirs["detected"]
    assert theirs["detection_delay_ms"] >= 5 * ours


def test_free_motion_has_no_false_alarm(paper):
    summary = _run(paper, "free", reaction="none", duration_s=10.0, seed=1).summary
    assert summary["collision_onset_s"] is None
    assert summary["false_alarms"] == 0 and not summary["detected"]
    assert max(summary["max_abs_residual_before_onset_nm"]) < min(summary["collision_threshold_nm"])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_free_motion_sixty_seconds(paper, seed):
    summary = _run(paper, "free", reaction="none", duration_s=60.0, seed=seed).summary
    assert summary["false_alarms"] == 0 and not summary["detected"]


def test_faults_are_detected_and_named(paper):
    loss = _run(paper, "torque-loss", reaction="stop").summary
    assert loss["detected"] and loss["diagnosis"] == "actuator_fault" and loss["fault_actuator"] == 2
    offset = _run(paper, "sensor-offset", reaction="none").summary
    assert offset["detected"] and offset["isolated_link"] == 1


@pytest.mark.parametrize("reaction", ["stop", "reflex", "admittance"])
def test_reactions_limit_the_clamping_force(paper, reaction):
    none = _run(paper, "clamp", reaction="none").summary
    reacting = _run(paper, "clamp", reaction=reaction).summary
    assert reacting["detected"]
    assert reacting["peak_contact_force_n"] < 0.8 * none["peak_contact_force_n"]


def test_same_commands_on_the_ur5():
    robot = load_robot("ur5")
    saved = _run(robot, "paper-sheet", reaction="zero-g").summary
    assert saved["detected"] and saved["sheet_torn"] is False and saved["false_alarms"] == 0
    assert len(saved["max_abs_residual_before_onset_nm"]) == 6


def test_bad_settings_are_refused(paper):
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        SimulationSettings.for_robot(paper, scenario="nope")
    with pytest.raises(ValueError, match="gain -1"):
        SimulationSettings.for_robot(paper, scenario="free", gain_per_s=-1.0)
    with pytest.raises(ValueError, match="threshold nan"):
        SimulationSettings.for_robot(paper, scenario="free", threshold_nm=float("nan"))


def test_euler_and_exact_agree_at_small_kt(paper):
    exact = _run(paper, "stiff-hit", integration="exact").summary
    euler = _run(paper, "stiff-hit", integration="euler").summary
    assert exact["detected"] and euler["detected"]
    assert abs(exact["detection_delay_ms"] - euler["detection_delay_ms"]) <= 1.0
    assert np.allclose(exact["max_abs_residual_before_onset_nm"], euler["max_abs_residual_before_onset_nm"], atol=0.05)


# Recorded with the per-step Python plant of commit 8b66834 (before the compiled plant, issue 12):
# summaries and unrounded residual figures of two runs.  The compiled plant must reproduce them
# to float rounding: the same summary, residuals within 1e-9 relative.
_RECORDED = {
    ("paper-2r", "paper-sheet"): {
        "summary": {"collision_onset_s": 2.0067999999998105, "detected": True, "detection_time_s": 2.019,
                    "detection_delay_ms": 12.2, "isolated_link": 2, "diagnosis": "collision", "fault_actuator": None,
                    "peak_contact_force_n": 9.04, "sheet_torn": False,
                    "max_abs_residual_before_onset_nm": [0.2552, 0.1874], "false_alarms": 0, "duration_s": 4.5},
        "peak_abs_residual_nm": [3.761941412987468, 1.3703332817106206],
        "sum_abs_residual_nm": [604.4711638639595, 147.0496600355322],
        "residual_at_detection_nm": [-0.5333793902133792, -0.1963996459181254],
        "q_final_rad": [-0.018364732910079215, 0.14132902760784088],
    },
    ("ur5", "stiff-hit"): {
        "summary": {"collision_onset_s": 2.005999999999809, "detected": True, "detection_time_s": 2.011,
                    "detection_delay_ms": 5.0, "isolated_link": 4, "diagnosis": "collision", "fault_actuator": None,
                    "peak_contact_force_n": 157.316, "sheet_torn": None,
                    "max_abs_residual_before_onset_nm": [1.1795, 1.2966, 1.1707, 0.3678, 0.2866, 0.2684],
                    "false_alarms": 0, "duration_s": 4.5},
        "peak_abs_residual_nm": [45.516554301067686, 23.826109059396416, 6.697377346447121, 1.554583775234226,
                                 0.28655173272870227, 0.2683567852986263],
        "sum_abs_residual_nm": [2692.6820061063036, 1351.0366967624864, 925.1312840382683, 286.9346766687889,
                                167.5087651964931, 184.09500478739167],
        "residual_at_detection_nm": [-3.943999058060758, -1.504613149767769, 0.4637565309488964,
                                     -0.13809712757697346, -0.10298513997357168, -0.08661210893436042],
        "q_final_rad": [0.38412482116027297, -1.0597245647931752, 1.1977069649495609, -1.6477845324628508,
                        -1.3807979536291082, 0.1944387830840792],
    },
}


@pytest.mark.parametrize("robot_name, scenario", list(_RECORDED))
def test_compiled_plant_reproduces_the_recorded_runs(robot_name, scenario):
    recorded = _RECORDED[(robot_name, scenario)]
    result = simulate(SimulationSettings.for_robot(load_robot(robot_name), scenario=scenario))
    for key, value in recorded["summary"].items():
        assert result.summary[key] == value, key
    residual = result.series["residual_nm"]
    detected = int(np.argmax(result.series["stop"]))
    np.testing.assert_allclose(np.abs(residual).max(axis=0), recorded["peak_abs_residual_nm"], rtol=1e-9)
    np.testing.assert_allclose(np.abs(residual).sum(axis=0), recorded["sum_abs_residual_nm"], rtol=1e-9)
    np.testing.assert_allclose(residual[detected], recorded["residual_at_detection_nm"], rtol=1e-9)
    np.testing.assert_allclose(result.series["q_true_rad"][-1], recorded["q_final_rad"], rtol=1e-9, atol=1e-12)


def test_open_ended_loop_grows_and_matches_a_fixed_run():
    """``ClosedLoop(open_ended=True)`` (the emulator's) is never done, grows its columns past
    the scenario's length, and records the same run as a loop of that length, bit for bit."""
    from jointguard.sim.closed_loop import ClosedLoop, SimulationSettings, simulate
    from jointguard.sim.observer import MomentumObserver
    from jointguard.sim.robot import load_robot
    robot = load_robot("paper-2r")
    ticks = 4600                                          # past paper-sheet's 4.5 s
    fixed = simulate(SimulationSettings.for_robot(robot, scenario="paper-sheet", duration_s=ticks / 1000))
    loop = ClosedLoop(SimulationSettings.for_robot(robot, scenario="paper-sheet"), open_ended=True)
    observer = MomentumObserver.from_config(robot, loop.dynamics, loop.settings.observer_config)
    observer.reset(loop.initial_counts())
    capacity = len(loop.columns["t_s"])
    for _ in range(ticks):
        assert not loop.done
        loop.advance(observer.update(*loop.sample()), observer)
    assert capacity < ticks <= len(loop.columns["t_s"])
    series = loop.result().series
    for name, values in fixed.series.items():
        assert np.array_equal(series[name], values), name


def _tick(loop, observer, ticks, **advance):
    for _ in range(ticks):
        loop.advance(observer.update(*loop.sample()), observer, **advance)


def _float_observer(loop):
    from jointguard.sim.observer import MomentumObserver
    observer = MomentumObserver.from_config(loop.robot, loop.dynamics, loop.settings.observer_config)
    observer.reset(loop.initial_counts())
    return observer


def test_compiled_recording_is_numpys_stores(monkeypatch, paper):
    """A tick's row by the compiled recorder (``_record_tick``) and by numpy's stores
    (``ClosedLoop._record_checked``): the same columns bit for bit, through the sheet's contact,
    the detection, the reaction and the growth of an open-ended loop."""
    from jointguard.sim import closed_loop
    settings = SimulationSettings.for_robot(paper, scenario="paper-sheet", duration_s=2.0)
    checked = []
    record_checked = closed_loop.ClosedLoop._record_checked
    monkeypatch.setattr(closed_loop.ClosedLoop, "_record_checked",
                        lambda self, *a: checked.append(self.k) or record_checked(self, *a))
    compiled = closed_loop.ClosedLoop(settings, open_ended=True)
    _tick(compiled, _float_observer(compiled), 2400)
    assert checked == []                                  # the compiled recorder took every tick
    monkeypatch.setattr(closed_loop, "_record_tick", lambda *a: False)
    stores = closed_loop.ClosedLoop(settings, open_ended=True)
    stores._tick = None                                   # the steps one by one (the compiled tick records too)
    _tick(stores, _float_observer(stores), 2400)
    assert len(checked) == 2400
    ours, theirs = compiled.result(), stores.result()
    assert ours.summary == theirs.summary and ours.summary["detected"] and ours.summary["peak_contact_force_n"] > 0
    for name, values in theirs.series.items():
        assert ours.series[name].dtype == values.dtype and ours.series[name].flags.c_contiguous
        assert np.array_equal(ours.series[name], values), name


def test_a_given_reference_is_recorded_and_not_sampled(paper):
    """``advance(..., q_ref_rad=q)``: the column records ``q``, the scenario's reference is not
    sampled, the controller gets ``(q, 0, 0)``; a bad ``q_ref_rad`` is refused in one line."""
    from jointguard.sim.closed_loop import ClosedLoop

    class Unsampled:
        def sample(self, t):
            raise AssertionError("the scenario's reference was sampled")

    class Recorder:
        def __init__(self):
            self.references = []

        def trigger(self, t_s, q_meas):
            pass

        def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s):
            self.references.append(reference_now)
            return np.array([0.5, -0.25])

    loop = ClosedLoop(SimulationSettings.for_robot(paper, scenario="paper-sheet"))
    loop.scenario.reference = Unsampled()
    controller = Recorder()
    loop.set_controller(controller, "test")
    observer = _float_observer(loop)
    given = [np.array([0.01 * k, -0.02 * k]) for k in range(5)]
    for q in given:
        loop.advance(observer.update(*loop.sample()), observer, q_ref_rad=q)
    assert np.array_equal(loop.columns["q_ref_rad"][:5], np.array(given))
    assert np.array_equal(loop.columns["current_cmd_a"][:5], np.tile([0.5, -0.25], (5, 1)))
    for q, (q_d, qd_d, qdd_d) in zip(given, controller.references):
        assert np.array_equal(q_d, q) and not qd_d.any() and not qdd_d.any()
    out = observer.update(*loop.sample())
    with pytest.raises(ValueError, match=r"^q_ref_rad: shape \(1,\); expected \(2,\)$"):
        loop.advance(out, observer, q_ref_rad=[0.1])
    with pytest.raises(ValueError, match=r"^q_ref_rad = \[nan, 0.0\]; expected finite numbers$"):
        loop.advance(out, observer, q_ref_rad=[float("nan"), 0.0])
    assert loop.k == 5


def test_a_given_reference_of_any_array_like_is_recorded(paper):
    """``q_ref_rad`` as a list or an int array (the checked path) records the same as float arrays."""
    from jointguard.sim.closed_loop import ClosedLoop
    loops = [ClosedLoop(SimulationSettings.for_robot(paper, scenario="free", duration_s=0.02)) for _ in range(3)]
    observers = [_float_observer(loop) for loop in loops]
    for k in range(20):
        for loop, observer, given in zip(loops, observers, ([k, -k], np.array([k, -k]), np.array([k, -k], float))):
            loop.advance(observer.update(*loop.sample()), observer, q_ref_rad=given)
    series = [loop.result().series for loop in loops]
    assert np.array_equal(series[0]["q_ref_rad"][:, 0], np.arange(20.0))
    for name in series[0]:
        assert np.array_equal(series[0][name], series[1][name]) and np.array_equal(series[0][name], series[2][name])


class _Passthrough:
    """The emulator's kind of controller: it returns commands set from outside (A)."""

    def __init__(self, n):
        self.current_a = np.zeros(n)

    def trigger(self, t_s, q_meas):
        pass

    def command_a(self, t_s, q_meas, qd_est, reference_now, residual_nm, period_s):
        return self.current_a


@pytest.mark.parametrize("robot_name, scenario, analog", [
    ("paper-2r", "paper-sheet", True), ("paper-2r", "iso-hand", False), ("paper-2r", "clamp", False),
    ("paper-2r", "sensor-offset", True), ("paper-2r", "torque-loss", False), ("ur5", "stiff-hit", False)])
def test_compiled_tick_is_the_steps_one_by_one(robot_name, scenario, analog):
    """The compiled tick (record, plant, edge tracking and sensor step in one call, the contact's
    Python steps where the kernel stops) and the steps one by one (``_tick = None``): the same
    columns, analog records and final state bit for bit, with the float controller and with a
    passthrough given ``q_ref_rad`` (the emulator's way), through contacts and faults."""
    from jointguard.sim.closed_loop import ClosedLoop
    settings = SimulationSettings.for_robot(load_robot(robot_name), scenario=scenario, duration_s=1.6)
    for passthrough in (False, True):
        loops = [ClosedLoop(settings, record_analog=analog) for _ in range(2)]
        loops[1]._tick = None
        assert loops[0]._tick is not None or not kernels.JIT_ENABLED
        for loop in loops:
            observer = _float_observer(loop)
            if passthrough:
                loop.set_controller(_Passthrough(loop.robot.n_dof), "test")
                drive = np.random.default_rng(3)
            while not loop.done:
                out = observer.update(*loop.sample())
                if passthrough:
                    loop.controller.current_a = (loop.plant.current_a + drive.normal(0.0, 0.3, loop.robot.n_dof))
                    loop.advance(out, observer, q_ref_rad=loop.plant.state_rows[0].copy())
                else:
                    loop.advance(out, observer)
        ours, theirs = (loop.result() for loop in loops)
        assert ours.summary == theirs.summary
        for name, values in theirs.series.items():
            assert np.array_equal(ours.series[name], values), name
        assert np.array_equal(loops[0].plant.state_rows, loops[1].plant.state_rows)
        assert np.array_equal(np.array(loops[0].hall_v), np.array(loops[1].hall_v))
        assert np.array_equal(np.array(loops[0].q_steps), np.array(loops[1].q_steps))


def test_compiled_tick_refuses_as_the_steps_do(paper):
    """A non-finite command (the plant's state turns NaN): the compiled tick records the row,
    moves the plant and refuses the sensor step with the sensors' own error, as the steps one
    by one do; a type the kernel does not take (a list) is recorded by the steps one by one."""
    from jointguard.sim.closed_loop import ClosedLoop
    settings = SimulationSettings.for_robot(paper, scenario="free", duration_s=0.05)
    errors, rows = [], []
    for one_by_one in (False, True):
        loop = ClosedLoop(settings)
        if one_by_one:
            loop._tick = None
        controller = _Passthrough(2)
        loop.set_controller(controller, "test")
        observer = _float_observer(loop)
        for _ in range(3):
            loop.advance(observer.update(*loop.sample()), observer)
        controller.current_a = np.array([np.nan, 0.0])
        with pytest.raises(ValueError) as error:
            loop.advance(observer.update(*loop.sample()), observer)
        errors.append(str(error.value))
        rows.append(loop._rows[:4].copy())
    assert errors[0] == errors[1] and errors[0].startswith("joint angle (rad) = [nan")
    assert np.array_equal(rows[0], rows[1], equal_nan=True) and np.isnan(rows[0][3]).any()
    loops = [ClosedLoop(settings) for _ in range(2)]
    loops[1]._tick = None
    for loop in loops:
        observer = _float_observer(loop)
        for k in range(6):
            out = observer.update(*loop.sample())
            if k == 2:
                out = dataclasses.replace(out, contact=tuple(out.contact.tolist()))
            loop.advance(out, observer)
    assert loops[0]._tick is None or not kernels.JIT_ENABLED          # the tuple: the steps one by one from then on
    for name, values in loops[1].result().series.items():
        assert np.array_equal(loops[0].result().series[name], values), name


def test_compiled_sample_refuses_as_the_read_does(paper):
    """ClosedLoop.sample's compiled read and velocity sample (``_sample_tick``): a non-finite
    angle gets ``JointSensors.read``'s error and leaves the edge-timed velocity unsampled."""
    from jointguard.sim.closed_loop import ClosedLoop
    loop = ClosedLoop(SimulationSettings.for_robot(paper, scenario="free", duration_s=0.05))
    observer = _float_observer(loop)
    for _ in range(3):
        loop.advance(observer.update(*loop.sample()), observer)
    loop.sensors._q[0] = np.nan
    before = loop.velocity._edges.copy()
    with pytest.raises(ValueError, match=r"^joint angle \(rad\) = \[nan, .*\]; expected finite numbers$"):
        loop.sample()
    assert np.array_equal(loop.velocity._edges, before)
