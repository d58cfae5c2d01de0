"""Run artefacts: the time series of a simulated run (CSV) and the paper's figures (PNG).

Owns the on-disk format of ``jointguard simulate --out DIR``:

* ``timeseries.csv`` — one row per control tick; a header row of column names, each ending in
  its unit (``_s``, ``_rad``, ``_rad_s``, ``_a``, ``_nm``, ``_n``; flags are 0/1); per-joint
  columns are suffixed ``_j1``, ``_j2``, …  ``numpy.genfromtxt(path, delimiter=",", names=True)``
  and ``pandas.read_csv(path)`` open it.
* ``summary.json`` — the run summary (what ``--json`` prints).
* ``fig5_current_no_friction.png``, ``fig6_current_with_friction.png`` — model vs measured motor
  current without / with the friction model (the paper's Fig. 5 and 6).
* ``fig8_residual.png`` — residual vs collision threshold around the collision (Fig. 8).

and of ``jointguard replay --out DIR`` (:func:`write_replay`): the same ``timeseries.csv`` naming
and ``summary.json``, and ``residual.png`` (residual vs threshold over the whole log).

It must not run simulations.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["write_run", "write_replay", "residual_figure", "timeseries_columns", "model_currents_a"]


def timeseries_columns(series: dict) -> tuple[list[str], np.ndarray]:
    """Flatten the run's arrays into CSV column names and a 2-D table."""
    names, blocks = [], []
    for key, values in series.items():
        arr = np.asarray(values)
        if arr.dtype == bool:
            arr = arr.astype(np.int8)
        stem, unit = _split_unit(key)
        if arr.ndim == 1:
            names.append(key)
            blocks.append(arr[:, None].astype(float))
        else:
            for j in range(arr.shape[1]):
                names.append(f"{stem}_j{j + 1}{unit}")
            blocks.append(arr.astype(float))
    return names, np.hstack(blocks)


def _split_unit(key: str) -> tuple[str, str]:
    for unit in ("_rad_s", "_rad", "_nm", "_a", "_n", "_s"):
        if key.endswith(unit):
            return key[: -len(unit)], unit
    return key, ""


def model_currents_a(result, with_friction: bool) -> np.ndarray:
    """Motor currents (A) the nominal model predicts along the measured motion.

    τ = M(q) q̈ + C q̇ + g (+ the observer's friction model, ``settings.observer_config``), q and q̇ measured, q̈ the
    derivative of the estimated velocity smoothed over 15 ms (offline, for the figure only).
    """
    from jointguard.sim.dynamics import Dynamics
    from jointguard.sim.friction import FrictionModel
    robot = result.settings.robot
    dyn = Dynamics(robot)
    series = result.series
    period = result.settings.control_period_s
    qd = series["qd_est_rad_s"]
    width = 15
    kernel = np.ones(width) / width
    padded = np.pad(qd, ((width // 2, width // 2), (0, 0)), mode="edge")     # no roll-off at the ends
    smooth = np.column_stack([np.convolve(padded[:, j], kernel, mode="valid") for j in range(qd.shape[1])])
    qdd = np.gradient(smooth, period, axis=0)
    config = result.settings.observer_config
    friction = FrictionModel.from_params(config.friction, config.friction_kind)
    tau = np.array([dyn.inverse_dynamics(q, v, a) for q, v, a in zip(series["q_meas_rad"], smooth, qdd)])
    if with_friction:
        tau = tau + friction.torque(smooth)
    return tau / robot.torque_per_amp()


def _write_series_and_summary(series: dict, summary: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    names, table = timeseries_columns(series)
    csv_path = out / "timeseries.csv"
    np.savetxt(csv_path, table, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return [csv_path, summary_path]


def write_run(result, out_dir) -> list[Path]:
    """Write the CSV, the summary and the figures of ``result`` into ``out_dir``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    written = _write_series_and_summary(result.series, result.summary, out)

    t = result.series["t_s"]
    measured = result.series["current_meas_a"]
    n = measured.shape[1]
    onset = result.summary.get("collision_onset_s")
    free = t < onset if onset is not None else np.ones_like(t, dtype=bool)
    for with_friction, name, title in ((False, "fig5_current_no_friction.png", "without friction model"),
                                       (True, "fig6_current_with_friction.png", "with friction model")):
        model = model_currents_a(result, with_friction)
        fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True, squeeze=False)
        for j in range(n):
            ax = axes[j, 0]
            err = np.max(np.abs(model[free, j] - measured[free, j])) if free.any() else float("nan")
            ax.plot(t, measured[:, j], lw=0.7, label="measured (ADC)")
            ax.plot(t, model[:, j], lw=0.9, label="model")
            if onset is not None:
                ax.axvline(onset, color="k", lw=0.6, ls=":", label="collision onset")
            ax.set_ylabel(f"joint {j + 1} current (A)")
            ax.set_title(f"joint {j + 1}: max |error| before any contact {err:.2f} A", fontsize=9)
            ax.legend(loc="upper right", fontsize=7)
        axes[-1, 0].set_xlabel("time (s)")
        fig.suptitle(f"{result.settings.robot.name}: model vs measured current, {title}")
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    residual = result.series["residual_nm"]
    window = np.ones_like(t, dtype=bool) if onset is None else (t > onset - 0.5) & (t < onset + 1.0)
    path = out / "fig8_residual.png"
    residual_figure(path, t[window], residual[window], result.settings.collision_threshold_nm,
                    f"{result.settings.robot.name} / {result.settings.scenario}: residual vs threshold",
                    reference=result.series["tau_ext_true_nm"][window], reference_label="true τ_ext",
                    onset_s=onset, detection_s=result.summary.get("detection_time_s"))
    written.append(path)
    return written


def residual_figure(path, t_s, residual_nm, threshold_nm, title: str, *, reference=None,
                    reference_label: str = "", onset_s=None, detection_s=None) -> Path:
    """One panel per joint: the residual (N·m) against ± its collision threshold ((n,), or
    (m, n) for a threshold per sample), with an
    optional reference torque (the true or injected τ_ext), the onset and the detection."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = residual_nm.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t_s, residual_nm[:, j], lw=0.9, label="residual r̂")
        if reference is not None:
            ax.plot(t_s, reference[:, j], lw=0.7, ls="--", label=reference_label)
        if np.ndim(threshold_nm) == 2:          # a threshold per sample (motion-dependent)
            ax.plot(t_s, threshold_nm[:, j], color="r", lw=0.8, label="collision threshold")
            ax.plot(t_s, -threshold_nm[:, j], color="r", lw=0.8)
        else:
            ax.axhline(threshold_nm[j], color="r", lw=0.8, label="collision threshold")
            ax.axhline(-threshold_nm[j], color="r", lw=0.8)
        if onset_s is not None:
            ax.axvline(onset_s, color="k", lw=0.6, ls=":", label="onset")
        if detection_s is not None:
            ax.axvline(detection_s, color="g", lw=0.8, label="detected")
        ax.set_ylabel(f"joint {j + 1} (N·m)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_replay(result, out_dir) -> list[Path]:
    """Write a replay (``host_tools.replay.ReplayResult``) as ``simulate --out`` writes a run:
    ``timeseries.csv`` (same naming), ``summary.json`` and ``residual.png`` (residual vs
    threshold over the whole log, with the injected test torque)."""
    out = Path(out_dir)
    csv_path, summary_path = _write_series_and_summary(result.series, result.summary, out)
    injected = result.series["tau_inj_nm"]
    figure = residual_figure(out / "residual.png", result.series["t_s"], result.series["residual_nm"],
                             result.series["collision_threshold_nm"], f"{result.title}: residual vs threshold",
                             reference=injected if np.any(injected) else None, reference_label="injected τ_ext",
                             onset_s=result.summary.get("onset_s"), detection_s=result.summary.get("detection_time_s"))
    return [csv_path, summary_path, figure]
