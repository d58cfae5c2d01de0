"""Campaigns: thousands of drawn runs on Dask, resumable, scored and summarised.

Owns the execution of a campaign (``jointguard campaign``): which runs are left to do in the
output directory, chunks of them sent to a ``dask.distributed`` cluster (a ``LocalCluster`` of
worker processes on 127.0.0.1 by default, or an existing scheduler), each run's record written
atomically as one JSON file as soon as it comes back (a crash loses only the chunks in flight; a
restart with the same ``--out`` skips the finished runs), a progress bar, and the report at the
end (``host_tools.campaign_report``).  A run is drawn from ``(seed, index)`` alone
(``host_tools.campaign_families``), simulated by the batch kernel (``sim.batch``) where it
applies — else by ``sim.closed_loop.simulate`` — and diagnosed (``host_tools.campaign_diagnosis``),
so its record does not depend on the worker that ran it nor on how many there are.

Thresholds: the loop reacts at the largest ``--threshold-scale`` × the configured thresholds;
every smaller scale's first crossing happens before that reaction, so each scale's detection
time and false alarms are exact, read from the same run's residual.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from jointguard.sim.closed_loop import SimulationSettings, simulate
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

from .campaign_families import FAMILIES, draw_run

__all__ = ["CampaignSpec", "run_campaign", "run_chunk", "finished_runs", "CampaignError", "RUN_RECORD_KEYS"]

#: Runs per task sent to a worker (one call of the batch kernel).
CHUNK_RUNS = 16
#: Keys of a run's JSON record.
RUN_RECORD_KEYS = ("index", "gain_per_s", "family", "truth_class", "truth_joint", "parameters", "sim_seed", "path",
                   "onset_s", "duration_s", "pre_onset_s", "detection_time_s", "scales", "monitor_s",
                   "monitor_false_alarms", "diagnosis", "diagnosis_joint", "diagnosis_reason",
                   "peak_contact_force_n", "peak_tau_ext_nm", "max_abs_residual_before_onset_nm")
#: The peak external torque of a detected collision is taken this long after the onset at most (s).
PEAK_TORQUE_WINDOW_S = 0.1


class CampaignError(ValueError):
    """A campaign that cannot run as asked (one line naming the value)."""


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign is (``campaign_spec.json`` in the output directory).

    robot : built-in name or file (absolute path for the workers).
    runs : runs per gain.  families : names of ``FAMILIES``.  observer : "float" or "fixed".
    gains : K values (1/s); empty: the robot file's.  threshold_scales : factors on the
    configured thresholds (sorted).  reaction, seed : as ``simulate``.
    """

    robot: str
    runs: int
    families: tuple
    observer: str = "float"
    gains: tuple = ()
    threshold_scales: tuple = (0.5, 0.75, 1.0)
    reaction: str = "zero-g"
    seed: int = 0

    def __post_init__(self):
        if int(self.runs) < 1:
            raise CampaignError(f"--runs {self.runs}; expected >= 1")
        if self.observer not in ("float", "fixed"):
            raise CampaignError(f"--observer {self.observer!r}; expected float or fixed")
        for family in self.families:
            if family not in FAMILIES:
                raise CampaignError(f"family {family!r}; expected one of {', '.join(FAMILIES)}")
        scales = tuple(sorted(float(s) for s in self.threshold_scales))
        if not scales or any(not (np.isfinite(s) and s > 0) for s in scales):
            raise CampaignError(f"--threshold-scale {list(self.threshold_scales)}; expected values > 0")
        if any(not (np.isfinite(float(k)) and float(k) > 0) for k in self.gains):
            raise CampaignError(f"--gain {list(self.gains)}; expected values > 0 (1/s)")
        object.__setattr__(self, "threshold_scales", scales)
        object.__setattr__(self, "gains", tuple(float(k) for k in self.gains))
        object.__setattr__(self, "families", tuple(self.families))

    @property
    def primary_scale(self) -> float:
        """The scale the headline figures are given at: 1.0 when listed, else the largest."""
        return 1.0 if 1.0 in self.threshold_scales else self.threshold_scales[-1]

    def identity(self) -> dict:
        """Everything but ``runs``: a restart must match it to resume."""
        out = asdict(self)
        del out["runs"]
        out["families"] = list(self.families)
        out["gains"] = list(self.gains)
        out["threshold_scales"] = list(self.threshold_scales)
        return out


# ----------------------------------------------------------------------------- worker side

_CACHE: dict = {}


def _context(spec: CampaignSpec, gain: float | None):
    """(robot, dynamics, loop config, batch simulator or None, diagnoser), once per worker process."""
    key = (spec.robot, spec.observer, spec.reaction, spec.threshold_scales[-1], gain)
    ctx = _CACHE.get(key)
    if ctx is not None:
        return ctx
    from jointguard.sim.batch import BatchSimulator, BatchUnsupported
    from jointguard.sim.dynamics import Dynamics

    from .campaign_diagnosis import Diagnoser
    robot = load_robot(spec.robot)
    dynamics = Dynamics(robot)
    base = ObserverConfig.for_robot(robot, gain_per_s=gain)
    top = spec.threshold_scales[-1]
    config = replace(base, contact_threshold_nm=tuple(top * x for x in base.contact_threshold_nm),
                     collision_threshold_nm=tuple(top * x for x in base.collision_threshold_nm))
    simulator = None
    if spec.observer == "float":
        try:
            simulator = BatchSimulator(robot, config, reaction=spec.reaction)
        except BatchUnsupported:
            simulator = None
    ctx = (robot, dynamics, base, config, simulator, Diagnoser(robot, config, dynamics))
    _CACHE[key] = ctx
    return ctx


def _single(spec: CampaignSpec, robot, config, draw):
    """The run on the single-run path (``--observer fixed`` or what the batch kernel lacks)."""
    settings = SimulationSettings.for_robot(robot, scenario="free", observer_config=config, observer=spec.observer,
                                            reaction=spec.reaction, seed=draw.sim_seed)
    scenario = copy.deepcopy(draw.scenario)
    if spec.observer == "fixed":
        from .runs import fixed_point_observer, fpga_controller
        result = simulate(settings, scenario=scenario, make_observer=fixed_point_observer,
                          make_controller=fpga_controller)
    else:
        result = simulate(settings, scenario=scenario)
    contact = scenario.contact
    peak = float(contact.peak_force_n) if contact is not None else 0.0
    return result.series, result.summary["collision_onset_s"], peak


def _scale_figures(series, onset, scales, base_collision, period):
    """Per scale: first crossing at/after the onset (s, None) and rising edges before it."""
    t = series["t_s"]
    magnitude = np.abs(series["residual_nm"])
    start = int(np.searchsorted(t, onset - 1e-12)) if onset is not None else t.shape[0]
    out = {}
    for scale in scales:
        raw = (magnitude > scale * np.asarray(base_collision)).any(axis=1)
        rising = raw & ~np.concatenate([[False], raw[:-1]])
        after = np.flatnonzero(raw[start:])
        out[f"{scale:g}"] = {"crossing_s": float(t[start + after[0]]) if after.size else None,
                             "false_alarms": int(np.count_nonzero(rising[:start]))}
    return out


def run_record(spec: CampaignSpec, gain: float | None, draw, series, onset, peak_force, path, diagnoser, base):
    """The JSON record of one simulated run (:data:`RUN_RECORD_KEYS`)."""
    period = base.sample_period_s
    t = series["t_s"]
    duration = float(t[-1] + period) if t.size else 0.0
    monitor_trips = diagnoser.monitors(series)
    verdict = diagnoser.diagnose(series, onset, monitor_trips)
    start = int(np.searchsorted(t, onset - 1e-12)) if onset is not None else t.size
    monitor_false = sum(1 for tick, _, _ in monitor_trips if tick < start)
    scales = _scale_figures(series, onset, spec.threshold_scales, base.collision_threshold_nm, period)
    stop = np.asarray(series["stop"])
    detection = float(t[int(np.argmax(stop))]) if stop.any() else None
    peak_tau = None
    if onset is not None:
        end = t[-1] + period
        if detection is not None and detection >= onset:
            end = detection
        window = (t >= onset) & (t <= min(end, onset + PEAK_TORQUE_WINDOW_S))
        if window.any():
            peak_tau = np.abs(series["tau_ext_true_nm"][window]).max(axis=0).round(4).tolist()
    before = t < onset if onset is not None else np.ones(t.size, dtype=bool)
    max_before = (np.abs(series["residual_nm"][before]).max(axis=0).round(4).tolist() if before.any()
                  else [0.0] * series["residual_nm"].shape[1])
    return {
        "index": draw.index, "gain_per_s": base.gain_per_s[0], "family": draw.family,
        "truth_class": draw.truth_class, "truth_joint": draw.truth_joint, "parameters": draw.parameters,
        "sim_seed": draw.sim_seed, "path": path, "onset_s": onset, "duration_s": round(duration, 6),
        "pre_onset_s": round(min(onset, duration) if onset is not None else duration, 6),
        "detection_time_s": detection, "scales": scales, "monitor_s": verdict.monitor_s,
        "monitor_false_alarms": monitor_false, "diagnosis": verdict.kind, "diagnosis_joint": verdict.joint,
        "diagnosis_reason": verdict.reason, "peak_contact_force_n": round(float(peak_force), 4),
        "peak_tau_ext_nm": peak_tau, "max_abs_residual_before_onset_nm": max_before,
    }


def run_chunk(spec_dict: dict, gain: float | None, indices: list) -> list[dict]:
    """Simulate and score runs ``indices`` of the campaign (a worker's task); records in order."""
    spec = CampaignSpec(**spec_dict)
    robot, dynamics, base, config, simulator, diagnoser = _context(spec, gain)
    draws = [draw_run(robot, dynamics, spec.seed, i, spec.families) for i in indices]
    records = []
    if simulator is not None:
        results = simulator.run([(copy.deepcopy(d.scenario), d.sim_seed) for d in draws])
        for draw, result in zip(draws, results):
            records.append(run_record(spec, gain, draw, result.series, result.onset_s, result.peak_contact_force_n,
                                      "batch", diagnoser, base))
        return records
    for draw in draws:
        series, onset, peak = _single(spec, robot, config, draw)
        records.append(run_record(spec, gain, draw, series, onset, peak, "single", diagnoser, base))
    return records


# ----------------------------------------------------------------------------- client side

def _record_path(out: Path, gain_per_s: float, index: int) -> Path:
    return out / "runs" / f"k{gain_per_s:g}-{index:06d}.json"


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def finished_runs(out: Path) -> list[dict]:
    """Every run record in ``out/runs`` (a half-written file cannot exist: writes are atomic)."""
    records = []
    for path in sorted((Path(out) / "runs").glob("k*.json")):
        records.append(json.loads(path.read_text()))
    return records


def _check_spec(out: Path, spec: CampaignSpec) -> None:
    path = out / "campaign_spec.json"
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != spec.identity():
            differing = sorted(k for k in set(stored) | set(spec.identity()) if stored.get(k) != spec.identity().get(k))
            raise CampaignError(f"--out {out} holds a campaign with other settings ({', '.join(differing)}); "
                                "expected the same robot, families, observer, gains, scales, reaction and seed "
                                "to resume, or another --out")
    else:
        _write_atomic(path, json.dumps(spec.identity(), indent=1))


def _open_client(workers: int, scheduler: str | None):
    """(client, cluster or None): an existing scheduler, or a LocalCluster on 127.0.0.1."""
    from distributed import Client, LocalCluster
    if scheduler:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://")):
            raise CampaignError(f"--scheduler {scheduler!r}; expected an address like tcp://127.0.0.1:8786")
        return Client(scheduler, timeout="20s"), None
    if workers < 1:
        raise CampaignError(f"--workers {workers}; expected >= 1")
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=40)
    return Client(cluster), cluster


def run_campaign(spec: CampaignSpec, out, *, workers: int = 2, scheduler: str | None = None,
                 progress: bool = True, chunk_runs: int = CHUNK_RUNS) -> dict:
    """Run what is left of ``spec`` in ``out`` on Dask, then write and return the report."""
    from .campaign_report import write_report
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    _check_spec(out, spec)
    gains = list(spec.gains) or [None]
    done = {(r["gain_per_s"], r["index"]) for r in finished_runs(out)}
    started = time.perf_counter()
    # compile the kernels here first, so that the workers load them from the cache
    for gain in gains:
        _context(spec, gain)
    base_gains = {gain: _context(spec, gain)[2].gain_per_s[0] for gain in gains}
    todo = []
    for gain in gains:
        missing = [i for i in range(spec.runs) if (base_gains[gain], i) not in done]
        for k in range(0, len(missing), chunk_runs):
            todo.append((gain, missing[k:k + chunk_runs]))
    total = sum(len(ix) for _, ix in todo)
    if todo:
        client, cluster = _open_client(workers, scheduler)
        try:
            workers_used = len(client.scheduler_info()["workers"])
            spec_dict = asdict(spec)
            futures = [client.submit(run_chunk, spec_dict, gain, indices, pure=False) for gain, indices in todo]
            _collect(futures, out, total, progress)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    else:
        workers_used = 0          # nothing left to run: no cluster was started
    wall = time.perf_counter() - started
    records = [r for r in finished_runs(out) if r["index"] < spec.runs]
    return write_report(spec, records, out, wall_s=wall, workers=workers_used, simulated_now=total)


def _collect(futures, out: Path, total: int, progress: bool) -> None:
    from distributed import as_completed
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    columns = (TextColumn("campaign"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("runs", total=total)
        for future in as_completed(futures):
            for record in future.result():
                gain = record["gain_per_s"]
                _write_atomic(_record_path(out, gain, record["index"]), json.dumps(record))
                bar.advance(task)
