"""What identification and motion-dependent thresholds buy on real logs: false alarms and
detection delays of injected test torques on held-back data.

Owns the comparison behind the README's UR10 table: the logs are split (``identify.split_log``);
on the fit parts the friction is identified (``host_tools.identify``) and the thresholds are
calibrated (``host_tools.thresholds``) for three set-ups — the nominal model with fixed
thresholds, the identified friction with fixed thresholds, the identified friction with
motion-dependent thresholds — and on the held-back parts each set-up is replayed
(``host_tools.replay``) without injection (false alarms) and with test-torque steps of ± the
given size on each joint at regular instants (detection delay: the first collision flag at or
after the step).  Each injection replays a window from ``lead_s`` before the step to
``window_s`` after it, the observer starting at r = 0 at the window's start (``lead_s`` should
be several 1/K).  :func:`simulated_logs` makes the same kind of logs with the simulator, where the truth is
known: collision-free random excitation (the ``free`` scenario) of a plant whose friction is the
robot file's scaled by ``friction_scale`` (``sim.plant.PlantConfig``), i.e. a friction the
observer does not know.  It holds no observer arithmetic.
"""

from __future__ import annotations

import numpy as np

from jointguard.sim.closed_loop import PlantConfig, SimulationSettings, simulate
from jointguard.sim.dynamics import Dynamics

from .identify import identify, split_log
from .logs import read_log
from .plots import timeseries_columns
from .replay import Injection, replay
from .thresholds import calibrate_from_logs

__all__ = ["detection_study", "simulated_logs", "SETUPS"]

#: The compared set-ups: (name, friction, thresholds).
SETUPS = (("nominal model, fixed thresholds", "nominal", "fixed"),
          ("identified friction, fixed thresholds", "identified", "fixed"),
          ("identified friction, motion-dependent thresholds", "identified", "motion"))


def _window(log, start_s: float, stop_s: float):
    t = log.time_s - log.time_s[0]
    first, last = int(np.searchsorted(t, start_s)), int(np.searchsorted(t, stop_s))
    return log.slice(first, max(last, first + 3)) if last - first >= 3 else None


def detection_study(robot, logs, config, *, friction_kind: str = "paper", step_nm, holdout: float = 0.3,
                    spacing_s: float = 1.0, lead_s: float = 1.0, window_s: float = 0.5) -> list[dict]:
    """One row per set-up (:data:`SETUPS`): false alarms on the held-back parts, and per joint
    the median and worst detection delay (ms) of ± ``step_nm[j]`` steps and how many were missed
    (no flag within ``window_s``).  ``config``: the observer settings (gain, rest rule, …)."""
    step_nm = np.broadcast_to(np.asarray(step_nm, dtype=float), (robot.n_dof,))
    parts = [split_log(log, holdout) for log in logs]
    fit_logs, held_logs = [p[0] for p in parts], [p[1] for p in parts]
    result = identify(robot, logs, config, friction_kind=friction_kind, holdout=holdout)
    models = {"nominal": (robot, config),
              "identified": (result.robot, config.with_options(friction_kind=friction_kind,
                                                               friction=result.friction))}
    rows = []
    for name, friction, thresholds in SETUPS:
        bot, cfg = models[friction]
        dynamics = Dynamics(bot)
        calibration = calibrate_from_logs(bot, fit_logs, cfg, motion=thresholds == "motion")
        cfg = cfg.with_options(contact_threshold_nm=tuple(calibration["contact_threshold_nm"]),
                               collision_threshold_nm=tuple(calibration["collision_threshold_nm"]))
        motion = ((np.array(calibration["motion_contact"]), np.array(calibration["motion_collision"]))
                  if thresholds == "motion" else None)
        false_alarms = sum(replay(bot, log, cfg, motion_thresholds=motion, dynamics=dynamics).summary["false_alarms"]
                           for log in held_logs)
        delays = [[] for _ in range(bot.n_dof)]
        missed = [0] * bot.n_dof
        for log in held_logs:
            span = float(log.time_s[-1] - log.time_s[0])
            for at in np.arange(lead_s, span - window_s, spacing_s):
                window = _window(log, at - lead_s, at + window_s)
                if window is None:
                    continue
                onset = float(log.time_s[0] + at - window.time_s[0])
                for j in range(bot.n_dof):
                    for sign in (1.0, -1.0):
                        summary = replay(bot, window, cfg, injection=Injection(j + 1, "step", sign * step_nm[j], onset),
                                         motion_thresholds=motion, dynamics=dynamics).summary
                        if summary["detected"]:
                            delays[j].append(summary["detection_delay_ms"])
                        else:
                            missed[j] += 1
        rows.append({"setup": name, "false_alarms": false_alarms,
                     "collision_threshold_nm": calibration["collision_threshold_nm"] if motion is None else None,
                     "motion_collision": calibration.get("motion_collision"),
                     "median_delay_ms": [round(float(np.median(d)), 1) if d else None for d in delays],
                     "worst_delay_ms": [round(float(np.max(d)), 1) if d else None for d in delays],
                     "missed": missed, "injections_per_joint": [len(d) + m for d, m in zip(delays, missed)]})
    return rows


def simulated_logs(robot, config, out_dir, *, friction_scale=(1.5, 1.4, 0.6), seeds=(11, 12),
                   duration_s: float = 10.0) -> list:
    """Collision-free logs (``timeseries.csv`` format, one per seed, in ``out_dir``) of the
    ``free`` scenario on a plant with friction ``friction_scale`` = (static, Coulomb, viscous)
    × the robot file's; returns them read back (``JointLog``)."""
    from pathlib import Path
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    silent = config.with_options(contact_threshold_nm=(1e9,) * robot.n_dof, collision_threshold_nm=(1e9,) * robot.n_dof)
    logs = []
    for seed in seeds:
        settings = SimulationSettings.for_robot(robot, scenario="free", observer_config=silent, duration_s=duration_s,
                                                seed=int(seed), reaction="none",
                                                plant=PlantConfig(friction_scale=tuple(friction_scale)))
        names, table = timeseries_columns(simulate(settings).series)
        path = out / f"free-seed{seed}.csv"
        np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
        logs.append(read_log(path, robot))
    return logs
