"""The thesis's figures 5.12-5.18 for our runs, as PNGs (matplotlib Figure objects, Agg, no pyplot state).

Every function takes loaded data (numpy arrays, facades, a DTM-like object) and a PNG path, writes the PNG
and returns the path. Colours: Okabe-Ito (colour-blind safe) per estimator and per axis; viridis for altitude.
Positions in metres in the world (local ENU) frame or as project-CRS differences, angles in degrees.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from georef_fg.conventions import FloatArray

#: Okabe-Ito palette.
OKABE_ITO = {"black": "#000000", "orange": "#E69F00", "sky": "#56B4E9", "green": "#009E73",
             "yellow": "#F0E442", "blue": "#0072B2", "vermillion": "#D55E00", "purple": "#CC79A7"}
ESTIMATOR_STYLE = {
    "pose": dict(color="#555555", linestyle="--"),
    "lkf": dict(color=OKABE_ITO["orange"], linestyle="-"),
    "iekf": dict(color=OKABE_ITO["blue"], linestyle="-"),
    "isam2": dict(color=OKABE_ITO["sky"], linestyle="-."),
    "isam2-smoothed": dict(color=OKABE_ITO["purple"], linestyle=":"),
    "fixed-lag": dict(color=OKABE_ITO["green"], linestyle="-"),
    "smoother": dict(color=OKABE_ITO["vermillion"], linestyle="-"),
}
AXIS_COLORS = (OKABE_ITO["blue"], OKABE_ITO["vermillion"], OKABE_ITO["green"])
AXIS_LABELS = ("east", "north", "up")
ANGLE_LABELS = ("ω (roll)", "φ (pitch)", "κ (yaw)")
SECONDARY_COLOR = "#999999"
DPI = 130


def style(name: str, i: int = 0) -> dict:
    """Line style of an estimator (a fixed palette for the registry names, cycling otherwise)."""
    if name in ESTIMATOR_STYLE:
        return dict(ESTIMATOR_STYLE[name])
    extra = [OKABE_ITO["yellow"], OKABE_ITO["black"], OKABE_ITO["purple"]]
    return dict(color=extra[i % len(extra)], linestyle="--")


def _save(fig: Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=DPI)
    return p


def _secondary(ax, times: FloatArray, values: FloatArray, label: str, binary: bool = False):
    """Number of planes (or a 0/1 flag) as a light step area on a right-hand axis, drawn behind the lines."""
    ax2 = ax.twinx()
    v = np.asarray(values, float)
    ax2.fill_between(times, 0, v, step="post", color=SECONDARY_COLOR, alpha=0.25, linewidth=0)
    ax2.step(times, v, where="post", color=SECONDARY_COLOR, linewidth=0.6)
    ax2.set_ylabel(label, color="#666666")
    ax2.tick_params(axis="y", colors="#666666")
    if binary:
        ax2.set_ylim(-0.05, 1.6)
        ax2.set_yticks([0, 1])
        ax2.set_yticklabels(["off", "on"])
    else:
        top = float(np.nanmax(v)) if v.size and np.isfinite(v).any() else 1.0
        ax2.set_ylim(0, max(1.0, top) * 1.6)  # keep the area in the lower part, away from the curves
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    return ax2


def plain_log_axis(ax) -> None:
    """Log y axis with plain tick labels (0.5, 2, 300 instead of 5x10^-1 ...); minor labels (2, 5) only when
    the axis spans less than three decades."""
    ax.set_yscale("log")
    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(fmt)
    lo, hi = ax.get_ylim()
    if lo > 0 and hi / lo < 1000:
        ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
        ax.yaxis.set_minor_formatter(fmt)
    else:
        ax.yaxis.set_minor_formatter(NullFormatter())


def is_noisy(v: FloatArray, min_len: int = 400) -> bool:
    """A long series that is mostly white noise (lag-1 autocorrelation < 0.5): drawn as dots, not as a line,
    because a line through it becomes a solid band that hides everything else."""
    x = np.asarray(v, float)
    x = x[np.isfinite(x)]
    if x.size < min_len or np.std(x) == 0:
        return False
    d = x - x.mean()
    return bool(np.sum(d[1:] * d[:-1]) / np.sum(d * d) < 0.5)


def running_mean(t: FloatArray, v: FloatArray, window_s: float) -> FloatArray:
    """Centred running mean over window_s (NaN-aware), same length as v."""
    t = np.asarray(t, float)
    v = np.asarray(v, float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    n = min(max(1, int(round(window_s / dt))), max(1, v.size))
    ok = np.isfinite(v)
    k = np.ones(n)
    num = np.convolve(np.where(ok, v, 0.0), k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _relative_time(times: FloatArray, t0: float | None = None) -> FloatArray:
    t = np.asarray(times, float)
    return t - (t[0] if t0 is None and t.size else (t0 or 0.0))


# --- Fig. 5.12: plan view -------------------------------------------------------------------------------------
def plot_plan_view(path: str | Path, trajectories: Mapping[str, FloatArray], facades: Sequence | None = None,
                   dtm=None, reference_xy: FloatArray | None = None, margin_m: float = 25.0,
                   title: str = "Trajectories over the building model and DTM (plan view)",
                   origin_label: str = "", pose_xy: FloatArray | None = None,
                   start_end_xy: FloatArray | None = None) -> Path:
    """Plan view (Fig. 5.12). trajectories: name -> (K,2|3) world (local ENU) m; facades: Facade objects
    (walls drawn as lines, roofs/ground as light footprints); dtm: object with x0, y0, resolution_m,
    heights (ny,nx) (node grid, local frame); reference_xy: (M,2) laser-tracker positions; pose_xy: (K,2)
    pose information, drawn as faint dots; start_end_xy: (K,2) track whose first/last points mark start and
    end (default: the first trajectory)."""
    fig = Figure(figsize=(8.0, 7.6), layout="constrained")
    ax = fig.add_subplot()
    all_xy = np.vstack([np.asarray(v, float)[:, :2] for v in trajectories.values() if len(v)] or [np.zeros((1, 2))])
    all_xy = all_xy[np.all(np.isfinite(all_xy), axis=1)]
    lo, hi = all_xy.min(axis=0) - margin_m, all_xy.max(axis=0) + margin_m
    # square-ish extent so the aspect ratio stays 1
    span = float(max(hi - lo))
    c = (lo + hi) / 2
    lo, hi = c - span / 2, c + span / 2
    if dtm is not None and getattr(dtm, "heights", None) is not None:
        h = np.asarray(dtm.heights, float)
        r = float(dtm.resolution_m)
        ext = (dtm.x0 - r / 2, dtm.x0 + (h.shape[1] - 0.5) * r, dtm.y0 - r / 2, dtm.y0 + (h.shape[0] - 0.5) * r)
        cols = (np.arange(h.shape[1]) * r + dtm.x0)
        rows = (np.arange(h.shape[0]) * r + dtm.y0)
        vis = h[np.ix_((rows >= lo[1]) & (rows <= hi[1]), (cols >= lo[0]) & (cols <= hi[0]))]
        vmin, vmax = (np.nanpercentile(vis, [1, 99]) if np.isfinite(vis).any() else (None, None))
        im = ax.imshow(h, origin="lower", extent=ext, cmap="Greys_r", vmin=vmin, vmax=vmax, alpha=0.55,
                       interpolation="nearest", zorder=0)
        cb = fig.colorbar(im, ax=ax, shrink=0.6, pad=0.01)
        cb.set_label("DTM height [m, local frame]")
    if facades:
        walls, feet = [], []
        for f in facades:
            poly = np.asarray(f.polygon, float)
            if f.kind == "wall":
                # a wall projects to (nearly) a segment: its two extreme plan points
                xy = poly[:, :2]
                d = xy - xy.mean(axis=0)
                u, s, vt = np.linalg.svd(d, full_matrices=False)
                proj = d @ vt[0]
                walls.append([xy[np.argmin(proj)], xy[np.argmax(proj)]])
            elif f.kind in ("roof", "ground"):
                feet.append(poly[:, :2])
        if feet:
            ax.add_collection(PolyCollection(feet, facecolor="#E8D9B0", edgecolor="none", alpha=0.6, zorder=1,
                                             label="roof / ground footprints"))
        if walls:
            ax.add_collection(LineCollection(walls, colors="#333333", linewidths=1.2, zorder=2,
                                             label="LoD-2 walls"))
    if reference_xy is not None and len(reference_xy):
        ref = np.asarray(reference_xy, float)
        ax.plot(ref[:, 0], ref[:, 1], color="black", linewidth=3.0, alpha=0.25, zorder=3,
                label="laser tracker (reflector)")
    if pose_xy is not None and len(pose_xy):
        pxy = np.asarray(pose_xy, float)
        ax.plot(pxy[:, 0], pxy[:, 1], linestyle="none", marker=".", markersize=1.5, alpha=0.25,
                color=ESTIMATOR_STYLE["pose"]["color"], zorder=3, label="pose information")
    for i, (name, xy) in enumerate(trajectories.items()):
        xy = np.asarray(xy, float)
        st = style(name, i)
        ax.plot(xy[:, 0], xy[:, 1], linewidth=1.0, zorder=4 + i, label=name, **st)
    first = np.asarray(start_end_xy if start_end_xy is not None else next(iter(trajectories.values())), float)
    if len(first):
        ax.plot(*first[0, :2], marker="o", color="black", markersize=6, linestyle="none", zorder=20, label="start")
        ax.plot(*first[-1, :2], marker="s", color="black", markersize=6, linestyle="none", zorder=20, label="end")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east [m, local frame]" + (f"  ({origin_label})" if origin_label else ""))
    ax.set_ylabel("north [m, local frame]")
    fig.suptitle(title)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(5, len(labels)), fontsize=8,
               frameon=False)
    return _save(fig, path)


# --- Fig. 5.13 / 5.16: point clouds ----------------------------------------------------------------------------
def _subsample(points: FloatArray, max_points: int, seed: int) -> FloatArray:
    p = np.asarray(points, float)
    if len(p) <= max_points:
        return p
    idx = np.random.default_rng(seed).choice(len(p), size=max_points, replace=False)
    return p[np.sort(idx)]


def _side_azimuth(points: FloatArray, direction_deg: float | None = None) -> float:
    """Viewing azimuth (deg): from behind along the main horizontal direction of the cloud, 35 deg to the side
    (both sides of a street stay visible, the near one does not hide the far one)."""
    if direction_deg is not None:
        return float(direction_deg + 180.0 + 35.0)
    if len(points) < 3:
        return -60.0
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy[:: max(1, len(xy) // 20000)], full_matrices=False)
    d = np.degrees(np.arctan2(vt[0, 1], vt[0, 0]))
    return float(d + 180.0 + 35.0)


def plot_point_clouds(path: str | Path, points_all: FloatArray, points_assigned: FloatArray | None = None,
                      title: str = "Transformed point clouds", view: str = "oblique",
                      max_points: int = 150_000, seed: int = 0, z_range: tuple[float, float] | None = None,
                      travel_direction_deg: float | None = None) -> Path:
    """Fig. 5.13/5.16: (N,3) world points (all), (M,3) assigned points, coloured by altitude on one shared
    scale; view "plan" (top-down) or "oblique" (3D perspective, from behind and above along
    travel_direction_deg, the mathematical angle of the direction of travel from east; default: the cloud's
    main horizontal axis). Randomly subsampled to max_points each."""
    panels = [("(a) all points", points_all)]
    if points_assigned is not None:
        panels.append(("(b) assigned points only", points_assigned))
    pa = np.asarray(points_all, float)
    if z_range is None:
        z_range = tuple(np.percentile(pa[:, 2], [1, 99])) if len(pa) else (0.0, 1.0)
    box_lo = np.percentile(pa, 0.5, axis=0) if len(pa) else np.zeros(3)
    box_hi = np.percentile(pa, 99.5, axis=0) if len(pa) else np.ones(3)
    fig = Figure(figsize=(6.0 * len(panels) + 0.8, 6.0), layout="constrained")
    sc = None
    for i, (label, pts) in enumerate(panels):
        p = _subsample(np.asarray(pts, float).reshape(-1, 3), max_points, seed + i)
        p = p[np.argsort(p[:, 2])]  # high points drawn last (on top in plan view)
        if view == "plan":
            ax = fig.add_subplot(1, len(panels), i + 1)
            sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.3, cmap="viridis", vmin=z_range[0],
                            vmax=z_range[1], linewidths=0, rasterized=True)
            ax.set_xlim(box_lo[0], box_hi[0])
            ax.set_ylim(box_lo[1], box_hi[1])
            ax.set_aspect("equal")
            ax.set_xlabel("east [m]")
            ax.set_ylabel("north [m]")
            ax.grid(True, linewidth=0.3, alpha=0.5)
        else:
            ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
            sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=p[:, 2], s=0.4, cmap="viridis", vmin=z_range[0],
                            vmax=z_range[1], linewidths=0, depthshade=False, rasterized=True)
            ax.set_xlim(box_lo[0], box_hi[0])
            ax.set_ylim(box_lo[1], box_hi[1])
            ax.set_zlim(box_lo[2], box_hi[2])
            ext = box_hi - box_lo
            ax.set_box_aspect((ext[0], ext[1], max(ext[2], 0.15 * max(ext[0], ext[1]))), zoom=1.0)
            ax.view_init(elev=30, azim=_side_azimuth(pa, travel_direction_deg))
            ax.set_xlabel("east [m]", labelpad=6)
            ax.set_ylabel("north [m]", labelpad=6)
            ax.set_zlabel("up [m]", labelpad=2)
            ax.tick_params(labelsize=7)
        ax.set_title(f"{label}  (n = {len(pts):,}{', shown ' + format(len(p), ',') if len(p) < len(pts) else ''})",
                     fontsize=10)
    if sc is not None:
        cb = fig.colorbar(sc, ax=fig.axes, shrink=0.6, pad=0.02)
        cb.set_label("altitude [m, local frame]")
    fig.suptitle(title)
    return _save(fig, path)


# --- Fig. 5.14: pose change and standard deviations -----------------------------------------------------------
def plot_pose_change(path: str | Path, times_s: FloatArray, positions: FloatArray, euler_deg: FloatArray,
                     sigma_xyz_m: FloatArray, sigma_euler_deg: FloatArray, n_planes: np.ndarray | None,
                     name: str) -> Path:
    """Fig. 5.14: (a) position and (b) orientation change since the first epoch, (c) position and
    (d) orientation standard deviations (log scale) with the number of assigned planes on a second axis.
    positions (K,3) m (world frame), euler_deg (K,3), sigmas (K,3) m / deg."""
    t = _relative_time(times_s)
    dpos = np.asarray(positions, float) - np.asarray(positions, float)[0]
    dang = (np.asarray(euler_deg, float) - np.asarray(euler_deg, float)[0] + 180.0) % 360.0 - 180.0
    sx, se = np.asarray(sigma_xyz_m, float), np.asarray(sigma_euler_deg, float)
    constant = bool(len(t) and np.ptp(sx, axis=0).max() == 0 and np.ptp(se, axis=0).max() == 0)
    if constant:  # e.g. the pose information: two flat lines would waste half the figure
        fig = Figure(figsize=(9.0, 5.6), layout="constrained")
        axs = fig.subplots(2, 1, sharex=True)
        for ax, d, labels in ((axs[0], dpos, AXIS_LABELS), (axs[1], dang, ANGLE_LABELS)):
            for a in range(3):
                if is_noisy(d[:, a] - running_mean(t, d[:, a], 1.0)) and is_noisy(np.diff(d[:, a])):
                    ax.plot(t, d[:, a], linestyle="none", marker=".", markersize=1.5, alpha=0.3,
                            color=AXIS_COLORS[a])
                    ax.plot(t, running_mean(t, d[:, a], 1.0), color=AXIS_COLORS[a], linewidth=1.3,
                            label=f"{labels[a]} (1 s mean)")
                else:
                    ax.plot(t, d[:, a], color=AXIS_COLORS[a], linewidth=0.9, label=labels[a])
        axs[0].set_ylabel("position change [m]")
        axs[1].set_ylabel("orientation change [°]")
        for ax, lab in zip(axs, "ab"):
            ax.grid(True, linewidth=0.3, alpha=0.5)
            ax.legend(loc="upper right", fontsize=8, ncol=3, framealpha=0.85)
            ax.set_title(f"({lab})", loc="left", fontsize=9)
        axs[-1].set_xlabel("time since first epoch [s]")
        ps = sorted(set(np.round(sx[0], 6)))
        os_ = sorted(set(np.round(se[0], 6)))
        sig = "/".join(f"{v:g}" for v in ps) + " m, " + "/".join(f"{v:g}" for v in os_) + "°"
        fig.suptitle(f"{name}: pose change since the first epoch (σ constant: {sig})")
        return _save(fig, path)
    fig = Figure(figsize=(9.0, 10.0), layout="constrained")
    axs = fig.subplots(4, 1, sharex=True)
    for a in range(3):
        axs[0].plot(t, dpos[:, a], color=AXIS_COLORS[a], linewidth=1.0, label=AXIS_LABELS[a])
        axs[1].plot(t, dang[:, a], color=AXIS_COLORS[a], linewidth=1.0, label=ANGLE_LABELS[a])
        axs[2].plot(t, 1000.0 * np.asarray(sigma_xyz_m, float)[:, a], color=AXIS_COLORS[a], linewidth=0.9,
                    label=f"σ {AXIS_LABELS[a]}")
        axs[3].plot(t, np.asarray(sigma_euler_deg, float)[:, a], color=AXIS_COLORS[a], linewidth=0.9,
                    label=f"σ {ANGLE_LABELS[a]}")
    axs[0].set_ylabel("position change [m]")
    axs[1].set_ylabel("orientation change [°]")
    axs[2].set_ylabel("σ position [mm]")
    axs[3].set_ylabel("σ orientation [°]")
    for ax in axs[2:]:
        plain_log_axis(ax)
        if n_planes is not None:
            _secondary(ax, t, n_planes, "assigned planes")
    for ax, lab in zip(axs, "abcd"):
        ax.grid(True, linewidth=0.3, alpha=0.5)
        ax.legend(loc="upper right", fontsize=8, ncol=3, framealpha=0.85)
        ax.set_title(f"({lab})", loc="left", fontsize=9)
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(f"{name}: pose change since the first epoch and its standard deviations")
    return _save(fig, path)


# --- Fig. 5.15: deviations from the laser tracker -------------------------------------------------------------
def plot_reference_deviation(path: str | Path, series: Mapping[str, tuple[FloatArray, FloatArray]],
                             title: str = "Deviation from the laser-tracker reference",
                             t0: float | None = None) -> Path:
    """Fig. 5.15(b, c): per series name -> (times_s (K,), errors (K,3) m, estimate - reference), one panel each,
    east/north/up in cm over time."""
    fig = Figure(figsize=(9.0, 2.8 * len(series) + 0.6), layout="constrained")
    axs = np.atleast_1d(fig.subplots(len(series), 1, sharex=True, squeeze=False)[:, 0])
    if t0 is None:
        t0 = min(float(np.asarray(ts)[0]) for ts, _ in series.values())
    for ax, (name, (ts, err)) in zip(axs, series.items()):
        tt = np.asarray(ts, float) - t0
        e = 100.0 * np.asarray(err, float)
        noisy = any(is_noisy(e[:, a]) for a in range(3))
        for a in range(3):
            if noisy:  # dots for the samples, a 1 s running mean on top
                ax.plot(tt, e[:, a], linestyle="none", marker=".", markersize=1.5, alpha=0.3, color=AXIS_COLORS[a])
                ax.plot(tt, running_mean(tt, e[:, a], 1.0), color=AXIS_COLORS[a], linewidth=1.4,
                        label=f"{AXIS_LABELS[a]} (dots: epochs, line: 1 s mean)")
            else:
                ax.plot(tt, e[:, a], color=AXIS_COLORS[a], linewidth=0.8, label=AXIS_LABELS[a])
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.set_ylabel("deviation [cm]")
        ax.set_title(name, loc="left", fontsize=10)
        ax.grid(True, linewidth=0.3, alpha=0.5)
        ax.legend(loc="upper right", fontsize=8, ncol=3, framealpha=0.85)
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(title)
    return _save(fig, path)


# --- Fig. 5.17 / 5.18: cumulative RMSE --------------------------------------------------------------------------
def plot_cumulative_rmse(path: str | Path, series: Mapping[str, tuple[FloatArray, FloatArray]],
                         secondary: tuple[FloatArray, FloatArray, str, bool] | None = None,
                         title: str = "Cumulative RMSE against the laser tracker",
                         t0: float | None = None) -> Path:
    """Fig. 5.17/5.18: series name -> (times_s (K,), cumulative RMSE (K,3) m); one panel per axis (cm);
    secondary = (times_s, values, label, binary): assigned planes, or the 0/1 constraint flag."""
    fig = Figure(figsize=(9.0, 9.5), layout="constrained")
    axs = fig.subplots(3, 1, sharex=True)
    if t0 is None:
        t0 = min(float(np.asarray(ts)[0]) for ts, _ in series.values())
    finals = [np.asarray(cr, float)[-1] for _, cr in series.values() if len(cr)]
    finals = np.array(finals)[np.isfinite(finals).all(axis=1)] if finals else np.zeros((0, 3))
    log_scale = bool(len(finals) and np.min(finals) > 0 and np.max(finals) / np.min(finals) > 10.0)
    for a, ax in enumerate(axs):
        if secondary is not None:
            st, sv, slabel, binary = secondary
            _secondary(ax, np.asarray(st, float) - t0, sv, slabel, binary)
        for i, (name, (ts, cr)) in enumerate(series.items()):
            st = style(name, i)
            ax.plot(np.asarray(ts, float) - t0, 100.0 * np.asarray(cr, float)[:, a],
                    linewidth=1.8 if st["linestyle"] == ":" else 1.2, label=name, **st)
        ax.set_ylabel(f"RMSE {AXIS_LABELS[a]} [cm]" + (" (log)" if log_scale else ""))
        if log_scale:
            vals = np.concatenate([100.0 * np.asarray(cr, float)[:, a] for _, cr in series.values()])
            vals = vals[np.isfinite(vals) & (vals > 0)]
            if vals.size:
                ax.set_ylim(np.percentile(vals, 0.5) / 1.5, vals.max() * 1.5)
            plain_log_axis(ax)
        else:
            ax.set_ylim(bottom=0)
        ax.grid(True, linewidth=0.3, alpha=0.5)
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(7, len(series)), fontsize=9,
               frameon=False)
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(title)
    return _save(fig, path)


# --- degeneracy: weakly constrained axes over time ----------------------------------------------------------------
POSE_AXES = ("east", "north", "up", "omega", "phi", "kappa")


def weak_axis_matrix(labels: Sequence[str]) -> np.ndarray:
    """K labels "north;kappa" ("" = none) -> (6, K) bool, rows in the order POSE_AXES."""
    sets = [set(str(lab).split(";")) if lab else set() for lab in labels]
    return np.array([[ax in s for s in sets] for ax in POSE_AXES], dtype=bool).reshape(6, len(sets))


def _runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in a (K,) bool array."""
    d = np.diff(np.r_[0, flags.astype(np.int8), 0])
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def plot_degeneracy(path: str | Path, series: Mapping[str, tuple[FloatArray, Sequence[str]]],
                    title: str = "Weakly constrained pose axes per epoch (assigned planes only)",
                    t0: float | None = None) -> Path:
    """series name -> (times_s (K,), K degenerate_axes labels): one raster panel per estimator, a row per pose
    axis (east ... kappa), filled where the epoch's assigned planes leave the axis weakly constrained; the
    share of weak epochs per axis is written at the right."""
    n = max(len(series), 1)
    fig = Figure(figsize=(9.0, 1.0 + 1.35 * n), layout="constrained")
    axs = np.atleast_1d(fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0])
    if t0 is None:
        t0 = min((float(np.asarray(ts)[0]) for ts, _ in series.values() if len(ts)), default=0.0)
    for ax, (i, (name, (ts, labels))) in zip(axs, enumerate(series.items())):
        tt = np.asarray(ts, float) - t0
        W = weak_axis_matrix(labels)
        dt = float(np.median(np.diff(tt))) if tt.size > 1 else 1.0
        edges = np.r_[tt, tt[-1] + dt] if tt.size else np.zeros(1)
        color = style(name, i)["color"]
        for r in range(6):
            a, b = _runs(W[r])
            if a.size:
                ax.broken_barh(list(zip(edges[a], edges[b] - edges[a])), (r - 0.4, 0.8), facecolors=color,
                               linewidth=0)
            share = 100.0 * W[r].mean() if W.shape[1] else 0.0
            ax.text(1.005, r, f"{share:.0f} %", transform=ax.get_yaxis_transform(), fontsize=7,
                    va="center", ha="left", color="#444444")
        ax.set_yticks(range(6))
        ax.set_yticklabels(POSE_AXES, fontsize=8)
        ax.set_ylim(5.6, -0.6)
        ax.set_ylabel(name, fontsize=9)
        ax.grid(True, axis="x", linewidth=0.3, alpha=0.5)
        if tt.size:
            ax.set_xlim(edges[0], edges[-1])
        if not W.any():
            ax.text(0.5, 0.5, "no weakly constrained epoch", transform=ax.transAxes, ha="center", va="center",
                    fontsize=9, color="#666666")
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(title)
    return _save(fig, path)


# --- error with +-3 sigma bands (filter vs smoother) -----------------------------------------------------------
def plot_error_bands(path: str | Path, series: Mapping[str, tuple[FloatArray, FloatArray, FloatArray]],
                     title: str = "Position error with ±3σ bands", t0: float | None = None) -> Path:
    """series name -> (times_s (K,), errors (K,3) m, sigmas (K,3) m): per axis the error line and a ±3σ band
    per estimator (cm); meant for one filter and one smoother."""
    fig = Figure(figsize=(9.0, 9.0), layout="constrained")
    axs = fig.subplots(3, 1, sharex=True)
    if t0 is None:
        t0 = min(float(np.asarray(ts)[0]) for ts, _, _ in series.values())
    for a, ax in enumerate(axs):
        lim = 0.0
        for i, (name, (ts, err, sig)) in enumerate(series.items()):
            tt = np.asarray(ts, float) - t0
            e = 100.0 * np.asarray(err, float)[:, a]
            s3 = 300.0 * np.asarray(sig, float)[:, a]
            st = style(name, i)
            ax.plot(tt, s3, color=st["color"], linewidth=1.1, linestyle="--", label=f"{name} ±3σ")
            ax.plot(tt, -s3, color=st["color"], linewidth=1.1, linestyle="--")
            ax.plot(tt, e, color=st["color"], linewidth=0.7, alpha=0.9, label=f"{name} error")
            # y range from the epochs after the start-up (first 10 %), so that the start-up does not squash
            # the rest; the start-up may leave the plot (said in the caption)
            after = slice(len(e) // 10, None)
            fin = np.abs(e[after][np.isfinite(e[after])])
            s_after = s3[after][np.isfinite(s3[after])]
            if fin.size:
                lim = max(lim, float(np.percentile(fin, 99.5)), float(np.max(s_after)) if s_after.size else 0.0)
        ax.axhline(0.0, color="black", linewidth=0.5)
        if lim > 0:
            ax.set_ylim(-1.3 * lim, 1.3 * lim)
        ax.set_ylabel(f"{AXIS_LABELS[a]} [cm]")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=9, frameon=False)
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(title)
    return _save(fig, path)


# --- NEES -------------------------------------------------------------------------------------------------------
def plot_nees(path: str | Path, series: Mapping[str, tuple[FloatArray, FloatArray]], dof: int,
              bounds: tuple[float, float], probability: float = 0.95,
              title: str = "Position NEES", t0: float | None = None) -> Path:
    """series name -> (times_s (K,), NEES (K,)); one small panel per estimator, log scale, with the two-sided
    chi-square(dof) bounds and the share of epochs inside them."""
    n = len(series)
    fig = Figure(figsize=(9.0, 1.9 * n + 1.0), layout="constrained")
    axs = np.atleast_1d(fig.subplots(n, 1, sharex=True, sharey=True, squeeze=False)[:, 0])
    if t0 is None:
        t0 = min(float(np.asarray(ts)[0]) for ts, _ in series.values())
    lo, hi = bounds
    allv = np.concatenate([np.asarray(v, float) for _, v in series.values()])
    allv = allv[np.isfinite(allv) & (allv > 0)]
    ylo = min(lo / 3.0, float(np.percentile(allv, 1))) if allv.size else lo / 3.0
    yhi = max(hi * 3.0, float(np.percentile(allv, 99.5)) * 1.5) if allv.size else hi * 3.0
    for i, (ax, (name, (ts, nees))) in enumerate(zip(axs, series.items())):
        v = np.asarray(nees, float)
        fin = np.isfinite(v)
        share = float(np.mean((v[fin] >= lo) & (v[fin] <= hi))) if fin.any() else float("nan")
        if is_noisy(np.log(np.clip(v, 1e-12, None))):
            ax.plot(np.asarray(ts, float) - t0, np.clip(v, ylo, yhi), linestyle="none", marker=".",
                    markersize=1.5, alpha=0.4, color=style(name, i)["color"])
        else:
            ax.plot(np.asarray(ts, float) - t0, np.clip(v, ylo, yhi), color=style(name, i)["color"],
                    linewidth=0.6)
        ax.axhspan(lo, hi, color="#CCCCCC", alpha=0.4, linewidth=0)
        ax.axhline(lo, color="black", linewidth=0.6, linestyle="--")
        ax.axhline(hi, color="black", linewidth=0.6, linestyle="--")
        ax.axhline(dof, color="black", linewidth=0.5, linestyle=":")
        ax.set_ylim(ylo, yhi)
        plain_log_axis(ax)
        ax.set_title(f"{name}: {100 * share:.1f} % of epochs inside the {100 * probability:.0f} % bounds "
                     f"(consistent: ≈ {100 * probability:.0f} %)",
                     loc="left", fontsize=9)
        ax.set_ylabel("NEES")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axs[-1].set_xlabel("time since first epoch [s]")
    fig.suptitle(f"{title} (χ²({dof}); bounds [{lo:.2f}, {hi:.2f}] dashed, expectation {dof} dotted)")
    return _save(fig, path)
