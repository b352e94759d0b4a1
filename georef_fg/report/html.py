"""`build_report(results_dir) -> Path`: figures, point clouds and one self-contained report.html.

report.html has no external resources: figures are inline base64 PNGs, the CSS is inline. Every number in
the tables is formatted from summary.json by `format_value` and carries the raw JSON value in a
`data-value` attribute and its dotted path in `data-key` (so a test can compare both with summary.json).
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import logging
import math
import platform
from pathlib import Path
from typing import Any, Iterable, Mapping

from georef_fg.io.results import atomic_write_text
from georef_fg.report.build import FigureInfo, make_clouds, make_figures, primary_estimator
from georef_fg.report.data import ResultsData, load_results, order_names

log = logging.getLogger(__name__)

#: Summary table columns: (header, dotted key in the estimator's entry, scale, format spec, unit note).
SUMMARY_COLUMNS: tuple[tuple[str, str, float, str], ...] = (
    ("RMSE east [cm]", "rmse_m.east", 100.0, ".2f"),
    ("RMSE north [cm]", "rmse_m.north", 100.0, ".2f"),
    ("RMSE up [cm]", "rmse_m.up", 100.0, ".2f"),
    ("RMSE horiz. [cm]", "rmse_m.horizontal", 100.0, ".2f"),
    ("RMSE 3D [cm]", "rmse_m.3d", 100.0, ".2f"),
    ("runtime [s]", "runtime_s", 1.0, ".2f"),
    ("real-time factor", "realtime_factor", 1.0, ".2f"),
    ("epochs", "epochs", 1.0, "d"),
    ("mean assigned points", "mean_assigned_points", 1.0, ".1f"),
    ("mean assigned planes", "mean_assigned_planes", 1.0, ".1f"),
    ("distinct facades", "distinct_facades", 1.0, "d"),
    ("NEES in 95 % interval [%]", "nees_share_95", 100.0, ".1f"),
)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;
color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .5em;max-width:40em;overflow-wrap:anywhere}th{background:#f2f2f2}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444}pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.8em}
.note{background:#fff6d5;border-left:4px solid #e0b000;padding:.4em .8em;margin:.3em 0}
"""


def get_path(d: Mapping[str, Any], dotted: str) -> Any:
    """d["a"]["b"] for "a.b" (None if any level is missing)."""
    cur: Any = d
    for part in dotted.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            return None
        cur = cur[part]
    return cur


def format_value(value: Any, scale: float = 1.0, spec: str | None = None) -> str:
    """The text of one table cell: '–' for missing/null, the format spec applied to value*scale for numbers
    (integers with spec 'd'), json for other scalars."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        if spec == "d":
            return format(int(round(value * scale)), "d")
        if spec:
            return format(value * scale, spec)
        return format(value, ".10g") if isinstance(value, float) else str(value)
    if isinstance(value, (list, tuple)):
        return ", ".join(format_value(v) for v in value)
    return str(value)


def _cell(value: Any, key: str, scale: float = 1.0, spec: str | None = None) -> str:
    raw = html.escape(json.dumps(value), quote=True)
    cls = ' class="num"' if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
    return (f'<td{cls} data-key="{html.escape(key, quote=True)}" data-value="{raw}">'
            f"{html.escape(format_value(value, scale, spec))}</td>")


def _flatten(d: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            yield from _flatten(v, key + ".")
        else:
            yield key, v


def summary_table(summary: Mapping[str, Any]) -> str:
    est = summary.get("estimators") or {}
    head = "".join(f"<th>{html.escape(h)}</th>" for h, *_ in SUMMARY_COLUMNS)
    rows = []
    for name in order_names(est):
        e = est[name] or {}
        label = f'<th scope="row" data-estimator="{html.escape(name, quote=True)}">{html.escape(name)}</th>'
        if e.get("error"):
            rows.append(f'<tr data-estimator="{html.escape(name, quote=True)}">{label}'
                        f'<td colspan="{len(SUMMARY_COLUMNS)}">failed: {html.escape(str(e["error"]))}</td></tr>')
            continue
        cells = "".join(_cell(get_path(e, key), f"estimators.{name}.{key}", scale, spec)
                        for _, key, scale, spec in SUMMARY_COLUMNS)
        rows.append(f'<tr data-estimator="{html.escape(name, quote=True)}">{label}{cells}</tr>')
    return (f'<table id="summary-table"><thead><tr><th>estimator</th>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table>")


def key_value_table(d: Mapping[str, Any], table_id: str, prefix: str) -> str:
    rows = "".join(f"<tr><th scope=\"row\">{html.escape(k)}</th>{_cell(v, prefix + k)}</tr>"
                   for k, v in _flatten(d))
    return f'<table id="{table_id}"><tbody>{rows}</tbody></table>'


def assigned_table(summary: Mapping[str, Any], name: str) -> str:
    """The assignment rows of Table 5.1 (median assigned points per epoch, distinct facades, DTM cells),
    taken from the estimator whose poses the point clouds use."""
    e = (summary.get("estimators") or {}).get(name) or {}
    keys = [k for k in ("median_assigned_points", "mean_assigned_points", "median_assigned_planes",
                        "distinct_facades", "distinct_dtm_cells") if k in e]
    if not keys:
        return ""
    rows = "".join(f"<tr><th scope=\"row\">{html.escape(k)} ({html.escape(name)})</th>"
                   f"{_cell(e[k], f'estimators.{name}.{k}')}</tr>" for k in keys)
    return f'<table id="assigned-table"><tbody>{rows}</tbody></table>'


DEGENERACY_AXES = ("east", "north", "up", "omega", "phi", "kappa")


def degeneracy_table(summary: Mapping[str, Any]) -> str:
    """Epochs with weakly constrained directions per estimator: in total and per pose axis (summary.json
    "degenerate_epochs_total", "degenerate_epochs"); "" when no estimator was analysed."""
    est = summary.get("estimators") or {}
    names = [n for n in order_names(est) if isinstance((est[n] or {}).get("degenerate_epochs"), Mapping)]
    if not names:
        return ""
    head = "".join(f"<th>{a}</th>" for a in ("epochs", "weak epochs") + DEGENERACY_AXES)
    rows = []
    for n in names:
        e = est[n]
        cells = _cell(e.get("epochs"), f"estimators.{n}.epochs") + \
            _cell(e.get("degenerate_epochs_total"), f"estimators.{n}.degenerate_epochs_total") + \
            "".join(_cell(e["degenerate_epochs"].get(a), f"estimators.{n}.degenerate_epochs.{a}")
                    for a in DEGENERACY_AXES)
        rows.append(f'<tr data-estimator="{html.escape(n, quote=True)}"><th scope="row">{html.escape(n)}</th>'
                    f"{cells}</tr>")
    return (f'<table id="degeneracy-table"><thead><tr><th>estimator</th>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table>")


def metrics_table(summary: Mapping[str, Any]) -> str:
    """Every further metric of every estimator (one row per estimator and key)."""
    est = summary.get("estimators") or {}
    shown = {k for _, k, _, _ in SUMMARY_COLUMNS}
    rows = []
    for name in order_names(est):
        for k, v in _flatten(est[name] or {}):
            if k in shown or k == "error":
                continue
            rows.append(f"<tr><th scope=\"row\">{html.escape(name)}</th><td>{html.escape(k)}</td>"
                        f"{_cell(v, f'estimators.{name}.{k}')}</tr>")
    return ('<table id="metrics-table"><thead><tr><th>estimator</th><th>metric</th><th>value</th></tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table>")


def find_seeds(d: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every key named 'seed' (or ending in '_seed') anywhere in summary.json, with its dotted path."""
    out = []
    if isinstance(d, Mapping):
        for k, v in d.items():
            key = f"{prefix}{k}"
            if (k == "seed" or str(k).endswith("_seed")) and not isinstance(v, Mapping):
                out.append((key, v))
            else:
                out.extend(find_seeds(v, key + "."))
    return out


def _versions(summary: Mapping[str, Any]) -> dict[str, Any]:
    import matplotlib
    import numpy

    import georef_fg

    run = {k: summary[k] for k in ("version", "versions", "git_revision", "git") if k in summary}
    return {"run": run or {"version": None},
            "report": {"georef_fg": georef_fg.__version__, "python": platform.python_version(),
                       "numpy": numpy.__version__, "matplotlib": matplotlib.__version__}}


def _figure_html(fig: FigureInfo) -> str:
    data = base64.b64encode(fig.path.read_bytes()).decode("ascii")
    cap = html.escape(fig.caption)
    return (f'<figure id="fig-{html.escape(fig.key, quote=True)}" data-file="{html.escape(fig.path.name)}">'
            f'<img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>')


def render_html(data: ResultsData, figures: list[FigureInfo], clouds: dict[str, Path]) -> str:
    s = data.summary
    title = f"georef_fg report: {html.escape(str((s.get('dataset') or {}).get('name', data.root.name)))}"
    notes = "".join(f'<p class="note">{html.escape(n)}</p>' for n in dict.fromkeys(data.notes))
    seeds = find_seeds(s)
    seed_rows = "".join(f"<tr><th scope=\"row\">{html.escape(k)}</th>{_cell(v, k)}</tr>" for k, v in seeds) \
        or "<tr><td>no seed recorded in summary.json</td></tr>"
    cloud_list = "".join(f"<li>{html.escape(str(p.relative_to(data.root)))} ({p.stat().st_size / 1e6:.1f} MB)</li>"
                         for p in clouds.values() if p.is_file())
    files = "".join(f"<li>{html.escape(p.name)}</li>" for p in sorted(data.root.glob("trajectory_*")))
    run_info = {k: v for k, v in s.items() if k not in ("dataset", "config", "estimators", "version", "versions",
                                                         "git_revision", "git")}
    parts = [
        f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title>",
        f"<style>{_CSS}</style></head><body><h1>{title}</h1>",
        f"<p>Results directory <code>{html.escape(str(data.root))}</code>; report generated "
        f"{_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}. Errors are reflector (laser-tracker "
        "CCR) positions, estimate minus reference, in the project CRS axes.</p>",
        notes,
        "<h2 id=\"summary\">Summary per estimator</h2>", summary_table(s),
        ("<h2 id=\"degeneracy\">Weakly constrained epochs (degenerate_axes)</h2>" + degeneracy_table(s))
        if degeneracy_table(s) else "",
        ("<h2 id=\"run\">Run</h2>" + key_value_table(run_info, "run-table", "")) if run_info else "",
        "<h2 id=\"figures\">Figures</h2>", "".join(_figure_html(f) for f in figures),
        "<h2 id=\"dataset\">Dataset (cf. thesis Table 5.1)</h2>",
        key_value_table(s.get("dataset") or {}, "dataset-table", "dataset."),
        assigned_table(s, primary_estimator(data)),
        "<h2 id=\"metrics\">All metrics</h2>", metrics_table(s),
        "<h2 id=\"files\">Files</h2><ul>", files, cloud_list, "</ul>",
        "<h2 id=\"seed\">Seed</h2>", f'<table id="seed-table"><tbody>{seed_rows}</tbody></table>',
        "<h2 id=\"versions\">Versions</h2>", key_value_table(_versions(s), "versions-table", "versions."),
        "<h2 id=\"config\">Resolved configuration</h2>",
        f'<pre id="config-json">{html.escape(json.dumps(s.get("config") or {}, indent=2, sort_keys=True))}</pre>',
        "</body></html>",
    ]
    return "\n".join(p for p in parts if p)


def build_report(results_dir: str | Path, dataset=None, clouds: bool = True, cloud_estimator: str | None = None,
                 cloud_format: str = "laz") -> Path:
    """Write RESULTS_DIR/figures/*.png, clouds/<name>_{all,assigned}.<fmt> (if the dataset's scans are
    reachable, for `cloud_estimator`, default the IEKF or the first of isam2, smoother, ...) and
    RESULTS_DIR/report.html; returns the report's path. Reads only RESULTS_DIR files and the dataset
    named in summary.json (or `dataset`, an already loaded io.dataset.Dataset)."""
    data = load_results(results_dir, dataset=dataset)
    cloud_set = None
    if clouds:
        name = cloud_estimator or primary_estimator(data)
        if name in data.trajectories:
            try:
                cloud_set = make_clouds(data, name, cloud_format)
            except Exception as e:  # noqa: BLE001 - a cloud problem must not cost the whole report
                log.warning("point clouds of %s failed: %s", name, e)
                data.notes.append(f"point clouds of {name} failed: {e}")
    figures = make_figures(data, cloud_set)
    html_text = render_html(data, figures, cloud_set.paths if cloud_set else {})
    return atomic_write_text(data.root / "report.html", html_text)
