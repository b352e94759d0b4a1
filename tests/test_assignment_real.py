"""PlaneAssigner on the real NRW LoD-2 tile (1016 walls, triangles and irregular polygons): points sampled
inside walls are assigned to their wall (or a coincident one: party walls), none to a wrong plane."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.io.citygml import read_citygml
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.building import triangulate_facade

pytestmark = [pytest.mark.data, pytest.mark.slow]   # ~3 s: reading the tile and building its mesh index
NRW = "citygml/LoD2_32_327_5727_1_NW.gml"


def _boundary_distance(p: np.ndarray, f) -> np.ndarray:
    """Independent 3-D computation: distance of points (on the facade plane) to the nearest ring edge."""
    best = np.full(len(p), np.inf)
    for ring in (f.polygon, *f.holes):
        A = np.asarray(ring)
        B = np.roll(A, -1, axis=0)
        for a, b in zip(A, B):
            ab = b - a
            t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return best


def test_points_inside_real_walls_get_their_wall(data_dir):
    model = read_citygml(data_dir / NRW)
    g = np.random.default_rng(7)
    walls = [i for i, f in enumerate(model.facades) if f.kind == "wall" and f.area_m2 > 10.0]
    chosen = g.choice(walls, 120, replace=False)
    pts, src = [], []
    for i in chosen:
        f = model.facades[i]
        V, T = triangulate_facade(f)
        area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
        tri = T[g.choice(len(T), 60, p=area / area.sum())]
        r1, r2 = g.uniform(size=(2, 60))
        s = np.sqrt(r1)
        p = (1 - s)[:, None] * V[tri[:, 0]] + (s * (1 - r2))[:, None] * V[tri[:, 1]] + (s * r2)[:, None] * V[tri[:, 2]]
        p = p - np.outer(f.plane.signed_distance(p), f.plane.n)          # exactly on the LS plane
        p = p[_boundary_distance(p, f) > 0.3]                            # buffer 0.2 m + 0.1 m margin
        pts.append(p + np.outer(g.normal(0, 0.01, len(p)), f.plane.n))
        src += [f.id] * len(p)
    pw = np.vstack(pts)
    src = np.array(src, dtype=object)
    centre = pw.mean(axis=0)
    pose = Pose(centre + [3.0, -2.0, 1.5], np.array([0.01, -0.02, 1.1]))
    pb = (pw - pose.t) @ pose.R
    cov = np.diag([0.02**2] * 3 + [np.radians(0.02) ** 2] * 3)
    # points on every wall of the tile around one pose: most are hidden from it (line of sight: test_visibility)
    a = PlaneAssigner(model, None, AssignmentConfig(line_of_sight_test=False), MeasurementNoise(sigma_ls_model_m=0.02))
    asg = a.assign(pb, pose, cov)
    lut = {tuple(p): k for k, p in enumerate(pb)}
    got = np.full(len(pb), "", dtype=object)
    for p, k in zip(asg.points_b, asg.plane_index):
        got[lut[tuple(p)]] = asg.plane_ids[k]
    ok = got != ""
    assert ok.mean() > 0.985                                    # 3-sigma MAD losses only
    other = np.flatnonzero(ok & (got != src))
    # a different facade only if it is coincident: the point lies on it (party walls of adjacent buildings and
    # building parts are modelled twice in this tile; a scanner never sees them, either copy is the same plane)
    for k in other:
        f = model.facade(got[k])
        assert abs(f.plane.signed_distance(pw[k][None])[0]) < 0.05            # 5 sigma of the 1 cm noise
        assert abs(abs(f.plane.n @ model.facade(src[k]).plane.n) - 1.0) < 1e-3
    assert len(other) < 0.2 * ok.sum()
