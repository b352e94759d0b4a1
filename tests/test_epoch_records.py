"""Per-epoch records of the graph estimators: equal plane-id sets share one object, the cache stays bounded."""
from __future__ import annotations

import sys

from georef_fg.estimators.graph import builder as b


def test_equal_plane_sets_share_one_object_and_ids_are_interned():
    ids_a = ["UC_W00_wall0", "dtm:" + str(12) + "_" + str(7)]          # built at run time, as the assigner does
    ids_b = ["dtm:" + str(12) + "_" + str(7), "UC_W00_wall0"]
    fa, fb = b.canonical_plane_ids(ids_a), b.canonical_plane_ids(tuple(ids_b))
    assert fa == frozenset(ids_a) and fa is fb
    assert all(x is sys.intern(x) for x in fa)
    assert b.canonical_plane_ids(["other"]) is not fa and b.canonical_plane_ids(["other"]) == {"other"}


def test_cache_is_bounded_and_still_correct_after_eviction(monkeypatch):
    monkeypatch.setattr(b, "_PLANE_SETS", {})
    monkeypatch.setattr(b, "_PLANE_SETS_MAX", 4)
    sets = [b.canonical_plane_ids([f"p{i}", "q"]) for i in range(10)]
    assert len(b._PLANE_SETS) <= 4
    assert [len(s) for s in sets] == [2] * 10 and sets[0] == {"p0", "q"}
    assert b.canonical_plane_ids(["p0", "q"]) == sets[0]                # evicted: equal, a new object is fine
