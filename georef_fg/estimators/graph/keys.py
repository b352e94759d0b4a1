"""Graph keys: the only place where variable keys are made or decoded.

- ``X(k)``: gtsam.Pose3, body -> world pose of epoch k (world = local ENU, metres).
- ``V(k)``: 6-vector velocity of epoch k, ``[v_t (3) world m/s, v_theta (3) Euler-angle rates rad/s]``
  (the thesis's constant-velocity state, see georef_fg.estimators.graph.factors).
- ``P(c)``: gtsam.OrientedPlane3 of constraint facade number c; facade ids map to c via :class:`PlaneKeys`.

Epoch indices k are positions in the estimator's epoch sequence (0, 1, ...), not ``Epoch.index``.
"""
from __future__ import annotations

import gtsam

_X = gtsam.symbol_shorthand.X
_V = gtsam.symbol_shorthand.V
_P = gtsam.symbol_shorthand.P


def X(k: int) -> int:
    """Key of the pose (gtsam.Pose3, body -> world) of epoch k."""
    return _X(int(k))


def V(k: int) -> int:
    """Key of the velocity (6-vector [v_t world m/s, Euler rates rad/s]) of epoch k."""
    return _V(int(k))


def P(c: int) -> int:
    """Key of the plane (gtsam.OrientedPlane3) of constraint facade number c."""
    return _P(int(c))


def key_name(key: int) -> str:
    """Human-readable key, e.g. 'x12', 'v3', 'p0' (for error messages)."""
    s = gtsam.Symbol(int(key))
    return f"{chr(s.chr())}{s.index()}"


def key_epoch(key: int) -> int:
    """The epoch (or plane) number encoded in a key."""
    return int(gtsam.Symbol(int(key)).index())


class PlaneKeys:
    """Facade id <-> plane number c (in order of first use) <-> key P(c); `model_priors`: facade id -> its
    model plane for the model facades that are plane variables (graph.model_plane_sigma_m), shared with the
    key map when a graph is rebuilt."""

    def __init__(self) -> None:
        self._index: dict[str, int] = {}
        self._ids: list[str] = []
        self.model_priors: dict = {}

    def __contains__(self, facade_id: str) -> bool:
        return facade_id in self._index

    def __len__(self) -> int:
        return len(self._ids)

    def key(self, facade_id: str) -> int:
        """Key of the facade's plane; a new facade gets the next number."""
        c = self._index.get(facade_id)
        if c is None:
            c = len(self._ids)
            self._index[facade_id] = c
            self._ids.append(facade_id)
        return P(c)

    def ids(self) -> tuple[str, ...]:
        return tuple(self._ids)

    def items(self) -> list[tuple[str, int]]:
        """[(facade id, key)] in order of first use."""
        return [(fid, P(c)) for c, fid in enumerate(self._ids)]
