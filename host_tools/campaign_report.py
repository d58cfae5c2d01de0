"""A campaign's statistics and its report: ``campaign.json``, ``report.html``, ``report.md``, figures.

Owns what is computed from the runs' records (``host_tools.campaign``) and how it is shown: per
family the detection rate and the delay distribution (median, p95, p99, max), false alarms per
hour of collision-free motion, the ROC over the threshold scale per K, the diagnosis confusion
matrix, peak contact forces against the ISO/TS 15066 permissible values, the smallest external
torque per joint detected in >= 99 % of the runs, and the recommended ``[observer]`` table.
It must not simulate.

Definitions.  A run is *detected* at a scale when its first alarm at or after the onset — a
residual above scale × the collision threshold, or a sensor monitor — exists; its delay is that
alarm minus the onset.  *False alarms* are collision-flag rising edges and monitor trips before
the onset (the whole run for ``free``), per hour of that pre-onset time over all runs.  The
*diagnosis* is right when the class matches the truth and, for a fault, the joint too; a
collision's link (the isolated link) is scored apart (``link_accuracy``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jointguard.sim.contact import ISO_TS_15066_BODY_REGIONS
from jointguard.sim.observer_config import ObserverConfig
from jointguard.sim.robot import load_robot

from .campaign_families import DIAGNOSIS_CLASSES, FAMILIES

__all__ = ["campaign_statistics", "write_report", "DETECTION_TARGET"]

#: The share of runs the "smallest detected torque" must be detected in.
DETECTION_TARGET = 0.99


def _alarm(record: dict, scale: float):
    figures = record["scales"][f"{scale:g}"]
    times = [x for x in (figures["crossing_s"], record["monitor_s"]) if x is not None]
    return min(times) if times else None


def _delays(records, scale):
    out = []
    for r in records:
        alarm = _alarm(r, scale)
        if alarm is not None and r["onset_s"] is not None:
            out.append(1e3 * (alarm - r["onset_s"]))
    return out


def _distribution(values) -> dict:
    if not values:
        return {"median": None, "p95": None, "p99": None, "max": None}
    v = np.asarray(values, dtype=float)
    return {"median": round(float(np.median(v)), 3), "p95": round(float(np.percentile(v, 95)), 3),
            "p99": round(float(np.percentile(v, 99)), 3), "max": round(float(v.max()), 3)}


def _false_alarms(records, scale) -> tuple[int, float]:
    count = sum(r["scales"][f"{scale:g}"]["false_alarms"] + r["monitor_false_alarms"] for r in records)
    hours = sum(r["pre_onset_s"] for r in records) / 3600.0
    return count, hours


def _correct(record) -> bool:
    """The class, and for a fault its joint (a collision's link is scored by ``link_accuracy``)."""
    return record["diagnosis"] == record["truth_class"] and (
        record["truth_class"] in ("none", "collision") or record["diagnosis_joint"] == record["truth_joint"])


def _smallest_detected_torque(records, scale, collision_nm) -> list:
    """Per joint j: the smallest level L such that >= 99 % of the collision runs whose true
    external torque on j reached L (within PEAK_TORQUE_WINDOW_S of the onset) were detected,
    counting the runs where j carries the largest torque relative to its collision threshold
    (the joint whose residual decides); None with fewer than 5 such runs."""
    out = []
    levels = np.asarray(collision_nm, dtype=float)
    runs = [r for r in records if FAMILIES[r["family"]][0] == "collision" and r["peak_tau_ext_nm"] is not None]
    for j in range(levels.size):
        pairs = sorted((r["peak_tau_ext_nm"][j], _alarm(r, scale) is not None) for r in runs
                       if int(np.argmax(np.asarray(r["peak_tau_ext_nm"]) / levels)) == j and r["peak_tau_ext_nm"][j] > 0)
        level = None
        for k in range(len(pairs)):
            above = pairs[k:]
            if sum(hit for _, hit in above) >= DETECTION_TARGET * len(above) and len(above) >= 5:
                level = round(float(pairs[k][0]), 3)
                break
        out.append(level)
    return out


def campaign_statistics(spec, records: list, *, wall_s: float, workers: int, simulated_now: int = 0) -> dict:
    """The ``campaign.json`` object (keys of issue 16 plus the ROC, ISO and torque tables)."""
    gains = sorted({r["gain_per_s"] for r in records})
    primary = spec.primary_scale
    per_gain = {}
    for gain in gains:
        runs = [r for r in records if r["gain_per_s"] == gain]
        families = {}
        for family in spec.families:
            fam = [r for r in runs if r["family"] == family]
            if not fam:
                continue
            entry = {"runs": len(fam), "diagnosis_accuracy": round(sum(map(_correct, fam)) / len(fam), 4),
                     "class_accuracy": round(sum(r["diagnosis"] == r["truth_class"] for r in fam) / len(fam), 4)}
            if FAMILIES[family][0] == "collision":
                entry["link_accuracy"] = round(sum(r["diagnosis"] == "collision" and r["diagnosis_joint"] == r["truth_joint"]
                                                   for r in fam) / len(fam), 4)
            if family == "free":
                count, hours = _false_alarms(fam, primary)
                entry.update(detection_rate=None, delay_ms=_distribution([]), false_alarms=count,
                             hours=round(hours, 5))
            else:
                detected = [_alarm(r, primary) is not None for r in fam]
                entry.update(detection_rate=round(sum(detected) / len(fam), 4),
                             delay_ms=_distribution(_delays(fam, primary)))
            families[family] = entry
        roc = []
        faulty = [r for r in runs if r["family"] != "free"]
        for scale in spec.threshold_scales:
            count, hours = _false_alarms(runs, scale)
            rate = sum(_alarm(r, scale) is not None for r in faulty) / len(faulty) if faulty else None
            roc.append({"scale": scale, "detection_rate": None if rate is None else round(rate, 4),
                        "false_alarms": count, "false_alarms_per_hour": round(count / hours, 3) if hours else None,
                        "median_delay_ms": _distribution(_delays(faulty, scale))["median"]})
        confusion = {truth: {kind: 0 for kind in DIAGNOSIS_CLASSES} for truth in DIAGNOSIS_CLASSES}
        for r in runs:
            confusion[r["truth_class"]][r["diagnosis"]] += 1
        confusion = {t: row for t, row in confusion.items() if sum(row.values())}
        forces = {}
        for family in ("hard-hit", "clamp", "iso-hand"):
            fam = [r["peak_contact_force_n"] for r in runs if r["family"] == family]
            if fam:
                entry = {"reaction": spec.reaction, "runs": len(fam), **_distribution(fam)}
                if family == "iso-hand":
                    limit = ISO_TS_15066_BODY_REGIONS["hand"]["permissible_force_n"]
                    entry.update(permissible_n=limit, share_above=round(sum(f > limit for f in fam) / len(fam), 4))
                forces[family] = entry
        count, hours = _false_alarms(runs, primary)
        zero_fa = [row for row in roc if row["false_alarms"] == 0]
        zero_scale = zero_fa[0]["scale"] if zero_fa else None
        # without a scale free of false alarms: the one with the fewest (said in torque_scale)
        torque_scale = zero_scale if zero_scale is not None else min(roc, key=lambda r: (r["false_alarms"], r["scale"]))["scale"]
        per_gain[gain] = {
            "families": families, "false_alarms": count, "false_alarm_hours": round(hours, 5),
            "false_alarms_per_hour": round(count / hours, 3) if hours else None, "confusion": confusion,
            "roc": roc, "peak_contact_force_n": forces, "zero_false_alarm_scale": zero_scale,
            "smallest_detected_torque_nm": _smallest_detected_torque(
                runs, torque_scale, ObserverConfig.for_robot(load_robot(spec.robot), gain_per_s=gain).collision_threshold_nm),
            "smallest_detected_torque_scale": torque_scale,
        }
    recommended = _recommend(spec, records, per_gain)
    head = per_gain[gains[0]] if gains else {"families": {}, "false_alarms_per_hour": None, "confusion": {}}
    paths = sorted({r["path"] for r in records})
    return {
        "robot": spec.robot, "runs": len(records), "wall_s": round(wall_s, 3), "workers": workers,
        "simulated_now": simulated_now, "seed": spec.seed, "reaction": spec.reaction, "observer": spec.observer,
        "threshold_scales": list(spec.threshold_scales), "primary_scale": primary, "gains": gains,
        "simulation_paths": paths,
        "families": head["families"], "false_alarms_per_hour": head["false_alarms_per_hour"],
        "confusion": head["confusion"], "recommended_observer": recommended,
        "per_gain": {f"{g:g}": v for g, v in per_gain.items()},
    }


def _recommend(spec, records, per_gain) -> dict | None:
    """The (K, scale) with no false alarm that detects most (then fastest); else the fewest false alarms."""
    best = None
    for gain, stats in per_gain.items():
        for row in stats["roc"]:
            if row["detection_rate"] is None:
                continue
            delay = row["median_delay_ms"] if row["median_delay_ms"] is not None else float("inf")
            key = (row["false_alarms"], -row["detection_rate"], delay)
            if best is None or key < best[0]:
                best = (key, gain, row)
    if best is None:
        return None
    _, gain, row = best
    config = ObserverConfig.for_robot(load_robot(spec.robot), gain_per_s=gain)
    contact = [round(row["scale"] * x, 4) for x in config.contact_threshold_nm]
    collision = [round(row["scale"] * x, 4) for x in config.collision_threshold_nm]
    toml = ("[observer]\n"
            f"# jointguard campaign: {len(records)} runs, seed {spec.seed}: detection rate {row['detection_rate']}, "
            f"{row['false_alarms']} false alarms at K = {gain:g} 1/s, threshold scale {row['scale']:g}\n"
            f"gain_per_s = {gain:g}\ncontact_threshold_nm = {contact}\ncollision_threshold_nm = {collision}\n")
    return {"gain_per_s": gain, "threshold_scale": row["scale"], "contact_threshold_nm": contact,
            "collision_threshold_nm": collision, "detection_rate": row["detection_rate"],
            "false_alarms": row["false_alarms"], "toml": toml}


# ----------------------------------------------------------------------------- files

def _figures(stats: dict, records: list, spec, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for gain, block in stats["per_gain"].items():
        rows = [r for r in block["roc"] if r["detection_rate"] is not None]
        ax.plot([r["false_alarms_per_hour"] or 0.0 for r in rows], [r["detection_rate"] for r in rows], "o-",
                label=f"K = {gain} 1/s")
        for r in rows:
            ax.annotate(f"×{r['scale']:g}", ((r["false_alarms_per_hour"] or 0.0), r["detection_rate"]), fontsize=7)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("false alarms per hour of collision-free motion (symlog)")
    ax.set_ylabel("detection rate (all fault and collision runs)")
    ax.set_title("ROC over the threshold scale")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "roc.png", dpi=110)
    plt.close(fig)
    names.append("roc.png")
    families = [f for f in stats["families"] if f != "free"]
    if families:
        first = stats["gains"][0]
        fig, ax = plt.subplots(figsize=(8, 4))
        data = [_delays([r for r in records if r["family"] == f and r["gain_per_s"] == first], stats["primary_scale"])
                or [np.nan] for f in families]
        ax.boxplot(data, whis=(1, 99), showfliers=True)
        ax.set_xticks(range(1, len(families) + 1), families, rotation=30, fontsize=8)
        ax.set_ylabel("detection delay (ms)")
        ax.set_yscale("log")
        ax.set_title(f"delay per family (K = {first:g} 1/s, scale {stats['primary_scale']:g}; whiskers p1-p99)")
        fig.tight_layout()
        fig.savefig(out / "delays.png", dpi=110)
        plt.close(fig)
        names.append("delays.png")
    confusion = stats["confusion"]
    if confusion:
        rows = list(confusion)
        cols = list(DIAGNOSIS_CLASSES)
        matrix = np.array([[confusion[r][c] for c in cols] for r in rows], dtype=float)
        fig, ax = plt.subplots(figsize=(8, 0.5 * len(rows) + 2))
        ax.imshow(matrix / np.maximum(matrix.sum(axis=1, keepdims=True), 1), cmap="Blues", vmin=0, vmax=1)
        for i in range(len(rows)):
            for k in range(len(cols)):
                if matrix[i, k]:
                    ax.text(k, i, f"{int(matrix[i, k])}", ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(cols)), cols, rotation=35, fontsize=8)
        ax.set_yticks(range(len(rows)), rows, fontsize=8)
        ax.set_xlabel("diagnosed")
        ax.set_ylabel("truth")
        ax.set_title("diagnosis confusion matrix")
        fig.tight_layout()
        fig.savefig(out / "confusion.png", dpi=110)
        plt.close(fig)
        names.append("confusion.png")
    forces = {f: [r["peak_contact_force_n"] for r in records if r["family"] == f] for f in ("hard-hit", "clamp", "iso-hand")}
    forces = {f: v for f, v in forces.items() if v}
    if forces:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.boxplot(list(forces.values()), whis=(1, 99))
        ax.set_xticks(range(1, len(forces) + 1), list(forces))
        ax.axhline(ISO_TS_15066_BODY_REGIONS["hand"]["permissible_force_n"], color="r", lw=0.8,
                   label="ISO/TS 15066 hand, 140 N")
        ax.set_ylabel("peak contact force (N)")
        ax.set_title(f"peak contact force, reaction '{spec.reaction}'")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "forces.png", dpi=110)
        plt.close(fig)
        names.append("forces.png")
    return names


def _markdown(stats: dict) -> str:
    lines = [f"# Campaign: {stats['robot']}, {stats['runs']} runs", "",
             f"wall {stats['wall_s']} s on {stats['workers']} workers (simulated now: {stats['simulated_now']}); "
             f"seed {stats['seed']}; reaction {stats['reaction']}; observer {stats['observer']}; paths "
             f"{', '.join(stats['simulation_paths'])}; headline at threshold scale {stats['primary_scale']:g}", "",
             "| family | runs | detection rate | delay median / p95 / p99 / max (ms) | diagnosis accuracy |",
             "|---|---|---|---|---|"]
    for family, f in stats["families"].items():
        d = f["delay_ms"]
        rate = "–" if f["detection_rate"] is None else f"{f['detection_rate']:.3f}"
        delay = " / ".join("–" if d[k] is None else f"{d[k]:g}" for k in ("median", "p95", "p99", "max"))
        lines.append(f"| {family} | {f['runs']} | {rate} | {delay} | {f['diagnosis_accuracy']:.3f} |")
    lines += ["", f"False alarms per hour of collision-free motion: {stats['false_alarms_per_hour']}", ""]
    for gain, block in stats["per_gain"].items():
        lines += [f"## K = {gain} 1/s", "", "| threshold scale | detection rate | false alarms | per hour | median delay (ms) |",
                  "|---|---|---|---|---|"]
        for r in block["roc"]:
            lines.append(f"| {r['scale']:g} | {r['detection_rate']} | {r['false_alarms']} | {r['false_alarms_per_hour']} "
                         f"| {r['median_delay_ms']} |")
        which = ("the smallest without false alarms" if block["zero_false_alarm_scale"] is not None
                 else "no scale is free of false alarms: the one with the fewest")
        lines += ["", f"Smallest external torque per joint detected in >= 99 % of collision runs (scale "
                      f"{block['smallest_detected_torque_scale']:g}, {which}): "
                      f"{block['smallest_detected_torque_nm']} N·m", ""]
        for family, f in block["peak_contact_force_n"].items():
            extra = f", above {f['permissible_n']} N: {f['share_above']:.3f}" if "permissible_n" in f else ""
            lines.append(f"- peak contact force {family} ({f['reaction']}): median {f['median']} N, p95 {f['p95']} N, "
                         f"max {f['max']} N{extra}")
        lines.append("")
    lines += ["## Confusion (truth → diagnosed)", "", "| truth | " + " | ".join(DIAGNOSIS_CLASSES) + " |",
              "|---|" + "---|" * len(DIAGNOSIS_CLASSES)]
    for truth, row in stats["confusion"].items():
        lines.append(f"| {truth} | " + " | ".join(str(row[c]) for c in DIAGNOSIS_CLASSES) + " |")
    rec = stats["recommended_observer"]
    if rec:
        lines += ["", "## Recommended observer", "", "```toml", rec["toml"].rstrip(), "```"]
    return "\n".join(lines) + "\n"


def _html(markdown: str, figures: list) -> str:
    import html
    body = []
    in_table = in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            body.append("</pre>" if in_code else "<pre>")
            in_code = not in_code
            continue
        if in_code:
            body.append(html.escape(line))
            continue
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            if not in_table:
                body.append("<table border=1 cellspacing=0 cellpadding=3>")
                in_table = True
            body.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            body.append("</table>")
            in_table = False
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{html.escape(line.lstrip('#').strip())}</h{level}>")
        elif line:
            body.append(f"<p>{html.escape(line)}</p>")
    if in_table:
        body.append("</table>")
    body += [f'<p><img src="{name}" alt="{name}"></p>' for name in figures]
    return "<!doctype html><html><head><meta charset='utf-8'><title>JointGuard campaign</title></head><body>\n" \
           + "\n".join(body) + "\n</body></html>\n"


def write_report(spec, records: list, out, *, wall_s: float, workers: int, simulated_now: int = 0) -> dict:
    """Write ``campaign.json``, ``report.md``, ``report.html`` and the figures; return the statistics."""
    out = Path(out)
    stats = campaign_statistics(spec, records, wall_s=wall_s, workers=workers, simulated_now=simulated_now)
    (out / "campaign.json").write_text(json.dumps(stats, indent=1))
    markdown = _markdown(stats)
    (out / "report.md").write_text(markdown)
    figures = _figures(stats, records, spec, out) if records else []
    (out / "report.html").write_text(_html(markdown, figures))
    return stats
