"""The true counterpart of LoD-2 walls and roofs: what the generalised model leaves out.

A model wall polygon (bottom edge first, world frame, metres) becomes a perturbed wall sheet (offset and
tilt) with window and door openings (reveals; rooms behind a share of the windows), recessed entrances,
balconies, loggias, oriels, shop fronts with awnings, facade relief and downpipes (`WorldEffects`); roofs
get overhangs. See `true_wall` and `true_roof`.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mapbox_earcut as earcut
import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import WorldEffects
from georef_fg.sim.mesh import (LABEL_DETAIL, LABEL_INTERIOR, LABEL_ROOF, LABEL_WALL, MeshBuilder, _Z, _lift,
                                _rotation_about)

if TYPE_CHECKING:
    from georef_fg.sim.world import BuildingSpec


def _open_box(mb: MeshBuilder, to3d, ua: float, ub: float, wa: float, wb: float, d0: float, d1: float,
              label: int, back: bool = True) -> None:
    """A box open towards the wall: back at depth d1 (unless back=False: a tube), floor, ceiling and sides from
    d0 to d1 (wall coordinates u along, w up, depth positive behind the wall)."""
    U = np.array([ua, ub, ub, ua])
    Wv = np.array([wa, wa, wb, wb])
    front = to3d(U, Wv, -d0)
    rear = to3d(U, Wv, -d1)
    if back:
        mb.quad(*rear, label)
    back_ = rear
    for i in range(4):
        j = (i + 1) % 4
        mb.quad(front[i], front[j], back_[j], back_[i], label)


#: Rooms behind windows end this far (m) from the wall's ends: returns from inside a building never lie near
#: the plane of a side (party) wall, which an assignment would otherwise take for that wall seen from inside.
ROOM_END_MARGIN_M = 1.2


def _room(ra: float, rb: float, ua: float, ub: float, L: float, wa: float, wb: float
          ) -> tuple[float, float, float, float] | None:
    """The room behind an opening [ua, ub] (wall coordinates), clipped to ROOM_END_MARGIN_M from the wall's
    ends; None if the opening does not fit inside it."""
    ra, rb = max(ra, ROOM_END_MARGIN_M), min(rb, L - ROOM_END_MARGIN_M)
    if ra > ua - 0.05 or rb < ub + 0.05:
        return None
    return ra, rb, wa, wb


def true_wall(mb: MeshBuilder, poly: FloatArray, openings: bool, eff: WorldEffects,
              rng: np.random.Generator, below_ground_m: float = 0.4, room_depth_max_m: float | None = None,
              details: bool = True, label: int = LABEL_WALL) -> None:
    """The real counterpart of one model wall polygon (bottom edge first): perturbed, with openings and the
    things LoD-2 leaves out.

    openings: windows (reveals; behind a share of them the room: window_interior_probability) and doors
    (some of them recessed entrances, 1-2 m deep), balconies (solid boxes), oriels (bay windows on the
    upper floors) and shop fronts (the ground floor's slots as shop windows with the shop behind, one
    door, sometimes an awning). room_depth_max_m caps how deep a room / porch may reach behind the wall (the building's
    depth). details: downpipes (a 10 cm pipe in front of the wall near one end)."""
    p0, p1 = poly[0], poly[1]
    L = float(np.linalg.norm((p1 - p0)[:2]))
    if L < 1e-3:
        return
    e = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.cross(e, _Z)
    n /= np.linalg.norm(n)
    offset = rng.normal(0.0, eff.facade_offset_sigma_m) if eff.facade_offset_sigma_m > 0 else 0.0
    tilt = math.radians(rng.normal(0.0, eff.facade_tilt_sigma_deg)) if eff.facade_tilt_sigma_deg > 0 else 0.0
    R = _rotation_about(e, tilt)

    def to3d(u: FloatArray, w: FloatArray, depth: FloatArray | float = 0.0) -> FloatArray:
        local = u[:, None] * e + w[:, None] * _Z + np.asarray(depth).reshape(-1, 1) * n
        return p0 + local @ R.T + offset * n

    uw = np.column_stack([(poly - p0) @ e, poly[:, 2] - p0[2]])
    uw[0, 1] = uw[1, 1] = -below_ground_m
    top_rect = float(min(uw[2:, 1].min(), uw[2, 1], uw[-1, 1]))   # eave height above the wall bottom
    dmax = np.inf if room_depth_max_m is None else max(float(room_depth_max_m), 0.0)
    fh = eff.floor_height_m
    r = eff.window_recess_m
    # openings: (u_a, w_a, u_b, w_b, room (u_a, u_b, w_a, w_b) or None, depth of room / porch)
    holes: list[tuple[float, float, float, float, tuple | None, float]] = []
    balconies: list[tuple[float, float]] = []   # (u centre, floor level w)
    oriel: tuple[float, float, float, float, float] | None = None   # u_a, u_b, w_a, w_b, depth
    awning: tuple[float, float, float, float, float] | None = None  # u_a, u_b, w_a, w_b, depth
    loggia: tuple[float, float, float] | None = None   # u_a, u_b, depth: a column of loggias, floors >= 1
    if openings and r > 0 and L > 2.0:
        sp = eff.window_spacing_m
        n_slots = int((L - 1.2) // sp)
        n_floors = int(top_rect // fh)
        if (n_slots > 0 and n_floors >= 3 and L >= 7.0 and eff.oriel_probability > 0
                and rng.random() < eff.oriel_probability):
            ow = min(rng.uniform(*eff.oriel_width_m), L - 2.0)
            ua = rng.uniform(1.0, L - 1.0 - ow)
            f_top = min(n_floors - 1, 1 + int(rng.integers(2, 4)))
            oriel = (ua, ua + ow, fh + 0.2, f_top * fh - 0.1, rng.uniform(*eff.oriel_depth_m))
        shop = (n_slots >= 2 and n_floors >= 2 and eff.shop_front_probability > 0
                and rng.random() < eff.shop_front_probability)
        if (n_slots > 0 and n_floors >= 2 and L >= 5.0 and eff.loggia_probability > 0
                and rng.random() < eff.loggia_probability):
            lw = min(eff.loggia_width_m, L - 2 * ROOM_END_MARGIN_M)
            uc = (L - n_slots * sp) / 2 + sp / 2 + sp * int(rng.integers(0, n_slots))
            uc = min(max(uc, lw / 2 + ROOM_END_MARGIN_M), L - lw / 2 - ROOM_END_MARGIN_M)
            if lw >= 1.5:
                loggia = (uc - lw / 2, uc + lw / 2, min(rng.uniform(*eff.loggia_depth_m), dmax))
        if n_slots > 0:
            u0 = (L - n_slots * sp) / 2 + sp / 2
            shop_door = int(rng.integers(0, n_slots)) if shop else -1
            if shop and rng.random() < 0.5:      # awning over the shop windows
                awning = (u0 - sp / 2 + 0.2, u0 + (n_slots - 0.5) * sp - 0.2, fh - 0.4, fh - 0.15,
                          rng.uniform(0.9, 1.5))
            for f in range(n_floors):
                for k in range(n_slots):
                    uc = u0 + k * sp
                    room = None
                    depth = r
                    if f == 0 and shop and k != shop_door:      # shop window, the shop behind it
                        hw, w_lo, w_hi = (sp - 0.5) / 2, 0.5, fh - 0.4
                        rd = min(rng.uniform(*eff.shop_depth_m), dmax)
                        if rd > r + 0.3:
                            room = _room(uc - sp / 2 + 0.05, uc + sp / 2 - 0.05, uc - hw, uc + hw, L, 0.05,
                                         min(fh - 0.1, top_rect - 0.1))
                            depth = rd if room is not None else r
                    elif f == 0 and (k == shop_door or rng.random() < eff.door_probability):
                        hw, w_lo, w_hi = eff.door_width_m / 2, 0.05, min(eff.door_height_m, fh - 0.3)
                        hw_r = min(eff.entrance_recess_width_m, sp - 0.3) / 2
                        if (eff.entrance_recess_probability > 0 and rng.random() < eff.entrance_recess_probability
                                and ROOM_END_MARGIN_M <= uc - hw_r and uc + hw_r <= L - ROOM_END_MARGIN_M):
                            hw = hw_r
                            w_hi = min(w_hi + 0.4, fh - 0.3)
                            depth = min(rng.uniform(*eff.entrance_recess_depth_m), dmax)
                    else:
                        hw = eff.window_width_m / 2
                        w_lo = f * fh + eff.window_sill_m
                        w_hi = w_lo + eff.window_height_m
                        if eff.window_interior_probability > 0 and rng.random() < eff.window_interior_probability:
                            rd = min(rng.uniform(*eff.room_depth_m), dmax)
                            if rd > r + 0.3:
                                half = max(hw + 0.2, sp / 2 - 0.05)
                                room = _room(uc - half, uc + half, uc - hw, uc + hw, L, f * fh + 0.05,
                                             min((f + 1) * fh - 0.3, top_rect - 0.1))
                                depth = rd if room is not None else r
                    if w_hi > top_rect - 0.25 or hw * 2 > sp - 0.2:
                        continue
                    if oriel is not None and oriel[0] - 0.1 < uc < oriel[1] + 0.1 and f >= 1 and w_lo < oriel[3]:
                        continue          # hidden behind the oriel: no opening needed
                    if loggia is not None and f >= 1 and loggia[0] - hw - 0.2 < uc < loggia[1] + hw + 0.2:
                        continue          # the loggia takes this slot
                    holes.append((uc - hw, w_lo, uc + hw, w_hi, room, depth))
                    if f >= 1 and rng.random() < eff.balcony_probability and loggia is None and (
                            oriel is None or not (oriel[0] - 1.5 < uc < oriel[1] + 1.5)):
                        balconies.append((uc, f * fh))
    if loggia is not None:                # recessed balconies: parapet 1 m, the recess up to below the next floor
        for f in range(1, int(top_rect // fh)):
            w_top = min((f + 1) * fh - 0.35, top_rect - 0.25)
            if w_top - (f * fh + 1.0) > 1.0:
                holes.append((loggia[0], f * fh + 1.0, loggia[1], w_top, (loggia[0], loggia[1], f * fh + 0.05, w_top),
                              loggia[2]))
    rings = [uw] + [np.array([[ua, wa], [ua, wb], [ub, wb], [ub, wa]]) for ua, wa, ub, wb, _, _ in holes]
    verts2 = np.concatenate(rings)
    ends = np.cumsum([len(q) for q in rings]).astype(np.uint32)
    tri = earcut.triangulate_float64(verts2, ends).reshape(-1, 3)
    mb.add(to3d(verts2[:, 0], verts2[:, 1]), tri, label)
    for ua, wa, ub, wb, room, depth in holes:
        if room is None:                  # reveal + glass / curtain / door (or a recessed entrance)
            _open_box(mb, to3d, ua, ub, wa, wb, 0.0, depth, LABEL_DETAIL)
        elif room[0] == ua and room[1] == ub:     # a loggia: one recess from the wall back
            _open_box(mb, to3d, ua, ub, room[2], room[3], 0.0, depth, LABEL_DETAIL)
        else:                             # reveal, then the room behind the window
            _open_box(mb, to3d, ua, ub, wa, wb, 0.0, r, LABEL_DETAIL, back=False)
            ra, rb, rw0, rw1 = room
            _open_box(mb, to3d, ra, rb, rw0, rw1, r, depth, LABEL_INTERIOR)
    for uc, wf in balconies:
        hw = eff.balcony_width_m / 2
        d = eff.balcony_depth_m
        center = to3d(np.array([uc]), np.array([wf + eff.balcony_height_m / 2]), d / 2)[0]
        mb.box(center, np.array([R @ e, R @ _Z, n]), np.array([hw, eff.balcony_height_m / 2, d / 2]),
               LABEL_DETAIL)
    if oriel is not None:
        ua, ub, wa, wb, d = oriel
        center = to3d(np.array([(ua + ub) / 2]), np.array([(wa + wb) / 2]), d / 2)[0]
        mb.box(center, np.array([R @ e, R @ _Z, n]), np.array([(ub - ua) / 2, (wb - wa) / 2, d / 2]),
               LABEL_DETAIL)
    if awning is not None:
        ua, ub, wa, wb, d = awning
        center = to3d(np.array([(ua + ub) / 2]), np.array([(wa + wb) / 2]), d / 2)[0]
        mb.box(center, np.array([R @ e, R @ _Z, n]), np.array([(ub - ua) / 2, (wb - wa) / 2, d / 2]),
               LABEL_DETAIL)
    if openings and eff.relief_probability > 0 and L > 3.0 and top_rect > 3.0 and rng.random() < eff.relief_probability:
        # facade relief (period facades): plinth, floor cornices, main cornice below the eave, pilasters
        axes = np.array([R @ e, R @ _Z, n])

        def band(ua: float, ub: float, wa: float, wb: float, d: float) -> None:
            c = to3d(np.array([(ua + ub) / 2]), np.array([(wa + wb) / 2]), d / 2 - 0.02)[0]
            mb.box(c, axes, np.array([(ub - ua) / 2, (wb - wa) / 2, d / 2 + 0.02]), LABEL_DETAIL)

        lo_d, hi_d = eff.relief_depth_m
        band(0.0, L, -below_ground_m, 0.8, 0.5 * lo_d)
        for f in range(1, int(top_rect // fh) + 1):
            if f * fh + 0.1 < top_rect - 0.7:
                band(0.05, L - 0.05, f * fh - 0.15, f * fh + 0.1, rng.uniform(lo_d, hi_d))
        band(0.0, L, top_rect - 0.6, top_rect - 0.05, rng.uniform(hi_d, 2 * hi_d))
        sp = eff.window_spacing_m
        n_slots = int((L - 1.2) // sp)
        if n_slots > 0:
            u0 = (L - n_slots * sp) / 2
            d_p = rng.uniform(0.5 * lo_d, lo_d)
            for k in range(n_slots + 1):
                up = u0 + k * sp
                band(max(up - 0.25, 0.05), min(up + 0.25, L - 0.05), 0.8, top_rect - 0.6, d_p)
    if details and openings and eff.downpipe_probability > 0 and L > 3.0 and rng.random() < eff.downpipe_probability:
        uc = rng.choice([0.35, L - 0.35])
        center = to3d(np.array([uc]), np.array([(top_rect - 0.1) / 2]), 0.13)[0]
        mb.box(center, np.array([R @ e, R @ _Z, n]), np.array([0.05, (top_rect + 0.1) / 2, 0.05]), LABEL_DETAIL)


def _expand_rect(c: FloatArray, o: float) -> FloatArray:
    a = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    b = (c[3] - c[0]) / np.linalg.norm(c[3] - c[0])
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * o
    return c + s[:, :1] * a + s[:, 1:] * b


def true_roof(mb: MeshBuilder, b: BuildingSpec, eff: WorldEffects, label: int = LABEL_ROOF) -> None:
    """Roof with overhang (eaves and gable ends), as single surfaces (flat roofs as a 25 cm slab)."""
    o = eff.roof_overhang_m if b.parent_id is None else min(eff.roof_overhang_m, 0.1)
    c = b.footprint
    if b.roof == "gable":
        a = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        half_depth = np.linalg.norm(c[3] - c[0]) / 2
        rise = b.ridge_z - b.eave_z
        drop = o * rise / half_depth
        r0 = (c[0] + c[3]) / 2 - o * a
        r1 = (c[1] + c[2]) / 2 + o * a
        for (i, j) in ((0, 1), (2, 3)):
            out = (c[i] + c[j]) / 2 - (c[0] + c[3] + c[1] + c[2]) / 4
            out = out / np.linalg.norm(out)
            ei = c[i] + o * out + (-o * a if i == 0 else o * a)
            ej = c[j] + o * out + (o * a if i == 0 else -o * a)
            ri, rj = (r1, r0) if i == 0 else (r0, r1)
            mb.quad(_lift(ei, b.eave_z - drop), _lift(ej, b.eave_z - drop), _lift(ri, b.ridge_z),
                    _lift(rj, b.ridge_z), label)
    else:
        e = _expand_rect(c, o)
        top = [_lift(p, b.eave_z) for p in e]
        bot = [_lift(p, b.eave_z - 0.25) for p in e]
        mb.quad(*top, label)
        mb.quad(*bot[::-1], label)
        for i in range(4):
            j = (i + 1) % 4
            mb.quad(bot[i], bot[j], top[j], top[i], label)
