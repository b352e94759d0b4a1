"""Study outputs: study.json, study.csv (one row per task and estimator), aggregates.csv (mean, std, median,
95 % interval per variant, estimator and metric), figures (box plots, RMSE against each swept value), study.html.
"""
from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from georef_fg.io.results import atomic_write_text, to_jsonable
from georef_fg.report.data import ESTIMATOR_ORDER, order_names
from georef_fg.report.figures import plain_log_axis, style

METRICS = ("rmse_east", "rmse_north", "rmse_up", "rmse_horizontal", "rmse_3d", "nees_share_95", "runtime_s")


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (variant, estimator, metric): n, mean, std (ddof 1), median, p2.5, p97.5 over the realisations."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("error"):
            continue
        groups.setdefault((r["variant"], r["estimator"]), []).append(r)
    out = []
    for (variant, est), rs in groups.items():
        for m in METRICS:
            v = np.array([x[m] for x in rs if isinstance(x.get(m), (int, float))], float)
            v = v[np.isfinite(v)]
            if not v.size:
                continue
            out.append({"variant": variant, "estimator": est, "metric": m, "n": int(v.size),
                        "mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
                        "median": float(np.median(v)), "p2_5": float(np.percentile(v, 2.5)),
                        "p97_5": float(np.percentile(v, 97.5))})
    def rank(e: str) -> int:
        return ESTIMATOR_ORDER.index(e) if e in ESTIMATOR_ORDER else len(ESTIMATOR_ORDER)

    out.sort(key=lambda a: (a["variant"], rank(a["estimator"]), a["estimator"], METRICS.index(a["metric"])))
    return out


def _csv_text(rows: list[dict[str, Any]]) -> str:
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                    for k in keys})
    return buf.getvalue()


def format_aggregates(aggs: list[dict[str, Any]]) -> str:
    """Mean ± std RMSE (cm) per variant and estimator, east/north/up/3D, and the NEES share."""
    by: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for a in aggs:
        by.setdefault((a["variant"], a["estimator"]), {})[a["metric"]] = a
    head = f"{'variant':<28}{'estimator':<15}" + "".join(f"{h:>16}" for h in ("E cm", "N cm", "U cm", "3D cm")) \
        + f"{'NEES95':>8}{'n':>4}"
    lines = [head, "-" * len(head)]
    for (v, e), m in by.items():
        cells = []
        for k in ("rmse_east", "rmse_north", "rmse_up", "rmse_3d"):
            a = m.get(k)
            cells.append(f"{100 * a['mean']:8.2f} ± {100 * a['std']:5.2f}" if a else f"{'-':>16}")
        ne = m.get("nees_share_95")
        n = max((x["n"] for x in m.values()), default=0)
        lines.append(f"{v:<28}{e:<15}" + "".join(f"{c:>16}" for c in cells)
                     + (f"{ne['mean']:8.2f}" if ne else f"{'-':>8}") + f"{n:>4}")
    return "\n".join(lines)


def estimator_errors(rows: list[dict[str, Any]]) -> dict[tuple[str, str], int]:
    """(estimator, error message with its numbers replaced by '#') -> number of tasks in which that estimator
    failed (or stopped early, "incomplete: ...") so; such rows are not in the aggregates."""
    out: dict[tuple[str, str], int] = {}
    for r in rows:
        if r.get("error"):
            k = (r["estimator"], re.sub(r"\d+", "#", str(r["error"])))
            out[k] = out.get(k, 0) + 1
    return out


def timing_medians(timings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant: n tasks and the median of every timing column (s) over its tasks."""
    by: dict[str, list[dict[str, Any]]] = {}
    for t in timings:
        by.setdefault(t["variant"], []).append(t)
    out = []
    for v, ts in by.items():
        cols = [k for k in ts[0] if k.endswith("_s")] + [k for t in ts for k in t
                                                          if k.endswith("_s") and k not in ts[0]]
        row: dict[str, Any] = {"variant": v, "n": len(ts)}
        for c in dict.fromkeys(cols):
            vals = [t[c] for t in ts if isinstance(t.get(c), (int, float))]
            if vals:
                row[c] = float(np.median(vals))
        out.append(row)
    return out


def format_timings(medians: list[dict[str, Any]]) -> str:
    """One line per variant: median seconds per task and part."""
    lines = []
    for m in medians:
        parts = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in m.items() if k.endswith("_s"))
        lines.append(f"median s per task, {m['variant']} ({m['n']} run): {parts}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- figures
def plot_boxes(path: Path, rows: list[dict[str, Any]], variants: list[str]) -> Path:
    """RMSE per axis (cm): one panel per axis, groups by estimator, one box per variant."""
    ests = order_names({r["estimator"] for r in rows if not r.get("error")})
    fig = Figure(figsize=(max(8.0, 1.0 + 0.45 * len(ests) * len(variants)), 9.0), layout="constrained")
    axs = fig.subplots(3, 1, sharex=True)
    width = 0.8 / max(1, len(variants))
    palette = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000"]
    for a, (ax, m) in enumerate(zip(axs, ("rmse_east", "rmse_north", "rmse_up"))):
        for vi, v in enumerate(variants):
            data, pos = [], []
            for ei, e in enumerate(ests):
                vals = [100 * r[m] for r in rows if r["variant"] == v and r["estimator"] == e
                        and isinstance(r.get(m), (int, float))]
                if vals:
                    data.append(vals)
                    pos.append(ei - 0.4 + width * (vi + 0.5))
            if data:
                bp = ax.boxplot(data, positions=pos, widths=width * 0.85, patch_artist=True, manage_ticks=False,
                                flierprops=dict(markersize=2, alpha=0.5),
                                medianprops=dict(color="black", linewidth=1.2))
                for b in bp["boxes"]:
                    b.set_facecolor(palette[vi % len(palette)])
                    b.set_alpha(0.6)
                ax.plot([], [], color=palette[vi % len(palette)], linewidth=6, alpha=0.6, label=v)
        ax.set_ylabel(f"RMSE {('east', 'north', 'up')[a]} [cm]")
        plain_log_axis(ax)
        ax.grid(True, axis="y", linewidth=0.3, alpha=0.5)
    axs[-1].set_xticks(range(len(ests)), ests)
    h, lab = axs[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncol=min(4, len(variants)), fontsize=8, frameon=False)
    fig.suptitle("RMSE over the realisations per estimator and variant (box: quartiles, line: median)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def plot_sweep(path: Path, rows: list[dict[str, Any]], key: str) -> Path:
    """RMSE 3D (mean ± std over realisations and other variants) against one swept value, per estimator."""
    col = f"swept.{key}"
    ests = order_names({r["estimator"] for r in rows if col in r and not r.get("error")})
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    ax = fig.add_subplot()
    for i, e in enumerate(ests):
        xs = sorted({r[col] for r in rows if r["estimator"] == e and col in r}, key=lambda x: (str(type(x)), x))
        mean, std, xv = [], [], []
        for x in xs:
            v = np.array([r["rmse_3d"] for r in rows if r["estimator"] == e and r.get(col) == x
                          and isinstance(r.get("rmse_3d"), (int, float))], float)
            if v.size:
                xv.append(x)
                mean.append(100 * v.mean())
                std.append(100 * v.std(ddof=1) if v.size > 1 else 0.0)
        if xv and all(isinstance(x, (int, float)) for x in xv):
            st = style(e, i)
            ax.errorbar(xv, mean, yerr=std, marker="o", markersize=4, capsize=3, linewidth=1.2, label=e, **st)
    xs_all = [r[col] for r in rows if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)]
    if xs_all and min(xs_all) > 0 and max(xs_all) / min(xs_all) >= 4:   # geometric sweeps: log x
        ax.set_xscale("log")
        ax.set_xticks(sorted(set(xs_all)), [f"{x:g}" for x in sorted(set(xs_all))])
        ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(key)
    ax.set_ylabel("RMSE 3D [cm] (mean ± std)")
    plain_log_axis(ax)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.legend(fontsize=8)
    ax.set_title(f"RMSE against {key.rsplit('.', 1)[-1]}")
    fig.savefig(path, dpi=120)
    return path


# ------------------------------------------------------------------------------------------------ write
def write_outputs(out: Path, study, tasks: list[dict[str, Any]], rows: list[dict[str, Any]],
                  failed: list[str], timings: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    aggs = aggregate(rows)
    atomic_write_text(out / "study.csv", _csv_text(rows))
    atomic_write_text(out / "aggregates.csv", _csv_text(aggs))
    doc = {"study": study.settings.model_dump(mode="json"), "study_file": str(study.path),
           "scenario": str(study.scenario_path),
           "variants": [{"name": v.name, "overrides": v.overrides, "swept": v.swept} for v in study.variants],
           "seeds": sorted({t["seed"] for t in tasks}), "tasks": len(tasks), "failed": failed,
           "rows": rows, "aggregates": aggs, "timings": timings or [],
           "timing_medians": timing_medians(timings or [])}
    atomic_write_text(out / "study.json", json.dumps(to_jsonable(doc), indent=1, allow_nan=False))
    figs = []
    if rows:
        figs.append(("RMSE per estimator and variant", plot_boxes(out / "figures" / "boxes.png", rows,
                                                                   [v.name for v in study.variants])))
        for key in {k for v in study.variants for k in v.swept}:
            figs.append((f"RMSE against {key}", plot_sweep(out / "figures" / f"sweep_{key.replace('.', '_')}.png",
                                                           rows, key)))
    atomic_write_text(out / "study.html", _html(study, aggs, figs, failed, rows))
    return aggs


def _html(study, aggs, figs, failed, study_rows) -> str:
    def num(x):
        return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.4g}"

    rows = "".join(
        f"<tr><td>{html.escape(a['variant'])}</td><td>{html.escape(a['estimator'])}</td>"
        f"<td>{html.escape(a['metric'])}</td><td>{a['n']}</td>"
        + "".join(f'<td class="num">{num(a[k])}</td>' for k in ("mean", "std", "median", "p2_5", "p97_5"))
        + "</tr>" for a in aggs)
    imgs = "".join(f'<figure><img alt="{html.escape(c)}" src="data:image/png;base64,'
                   f'{base64.b64encode(p.read_bytes()).decode()}"><figcaption>{html.escape(c)}</figcaption></figure>'
                   for c, p in figs)
    errs = estimator_errors(study_rows)
    fail = "".join(f"<li>{html.escape(f)}</li>" for f in failed) + "".join(
        f"<li>{html.escape(e)} failed in {n} task(s): {html.escape(m)}</li>" for (e, m), n in errs.items())
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>study {html.escape(study.settings.name)}"
            "</title><style>body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto}"
            "table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #ccc;padding:.2em .5em}"
            "td.num{text-align:right}img{max-width:100%}</style></head><body>"
            f"<h1>Study {html.escape(study.settings.name)}</h1><p>{html.escape(study.settings.description)}</p>"
            f"<p>Scenario <code>{html.escape(str(study.scenario_path))}</code>; {len(study.variants)} variants; "
            f"master seed {study.settings.master_seed}. RMSE in metres, NEES share as a fraction.</p>"
            + (f"<h2>Failures</h2><ul>{fail}</ul>" if fail else "")
            + f"<h2>Figures</h2>{imgs}<h2>Aggregates</h2><table><thead><tr><th>variant</th><th>estimator</th>"
            "<th>metric</th><th>n</th><th>mean</th><th>std</th><th>median</th><th>2.5 %</th><th>97.5 %</th></tr>"
            f"</thead><tbody>{rows}</tbody></table></body></html>")
