"""The fixed-lag smoother's gtsam.ISAM2 ("lag" backend, graph.incremental.LagSmoother): chronological Bayes tree
(the keys that leave the window are leaves, the constraint planes in the root), the same solution as
gtsam.IncrementalFixedLagSmoother, and a solver state that does not grow with the run."""
from __future__ import annotations

import os
import re
import tempfile

import numpy as np
import pytest

from georef_fg.config import ConstraintConfig
from georef_fg.estimators.fixed_lag import FixedLagSmoother
from georef_fg.estimators.graph import incremental as inc
from test_graph_synthetic import BOX_PLANES, Scene, make_config, make_ctx, make_scene

PLANES = BOX_PLANES[:2] + (("wall_n", BOX_PLANES[2][1], "constraint"),) + BOX_PLANES[3:]
_LABEL = re.compile(r'label="([^"]*)"')


def cliques(isam) -> list[tuple[list[str], list[str]]]:
    """(frontal key names, separator key names) of every clique of the iSAM2 Bayes tree (from saveGraph)."""
    fd, path = tempfile.mkstemp(suffix=".dot")
    os.close(fd)
    try:
        isam.saveGraph(path)
        text = open(path).read()
    finally:
        os.unlink(path)
    out = []
    for label in _LABEL.findall(text):
        fr, _, sep = label.partition(" : ")
        out.append(([x.strip() for x in fr.split(",") if x.strip()], [x.strip() for x in sep.split(",") if x.strip()]))
    return out


def tree_violations(isam) -> list[str]:
    """Cliques that break the chronological chain: a plane that is not in the root, or a frontal state newer than
    a state in the clique's separator (then the oldest state need not be a leaf)."""
    bad = []
    for fr, sep in cliques(isam):
        epochs = lambda names: [int(n[1:]) for n in names if n[0] in "xv"]   # noqa: E731
        if sep and any(n[0] == "p" for n in fr):
            bad.append(f"plane below the root: {fr} : {sep}")
        if sep and epochs(fr) and epochs(sep) and max(epochs(fr)) > min(epochs(sep)):
            bad.append(f"newer frontal: {fr} : {sep}")
    return bad


def gap_scene(K: int, seen_until: int) -> Scene:
    """The constraint facade wall_n seen in epochs [0, seen_until), out of view afterwards."""
    seen = make_scene(K=K, sigma_points=0.01, planes=PLANES, seed=3)
    unseen = make_scene(K=K, sigma_points=0.01, planes=tuple(p for p in PLANES if p[0] != "wall_n"), seed=4)
    epochs = [seen.epochs[k] if k < seen_until else unseen.epochs[k] for k in range(K)]
    assigner = seen.assigner
    assigner.table.update(unseen.assigner.table)
    return Scene(epochs, seen.truth_t, seen.truth_theta, assigner, seen.dt)


def constraint_cfg(**graph):
    return make_config(**graph).model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})


def record_tree_violations(monkeypatch) -> list[str]:
    """A list that collects tree_violations after every LagSmoother.update from now on (monkeypatched)."""
    found: list[str] = []
    orig = inc.LagSmoother.update

    def checked(self, *a, **kw):
        orig(self, *a, **kw)
        found.extend(tree_violations(self.isam))

    monkeypatch.setattr(inc.LagSmoother, "update", checked)
    return found


@pytest.mark.parametrize("seen_until", [80, 15])
def test_bayes_tree_stays_chronological(monkeypatch, seen_until):
    """After every update: planes only in the root, no clique whose frontal state is newer than its separator's.
    With the facade out of view for 6.5 lags (seen_until=15) the unobserved plane is only linked to the oldest
    state (the marginal factor); iSAM2's default ordering then eliminated it below the window and
    marginalizeLeaves crashed gtsam on the real canyon (issue 5). Both cases broke the invariant before."""
    found = record_tree_violations(monkeypatch)
    scene = gap_scene(80, seen_until)
    res = FixedLagSmoother().run(scene.epochs, make_ctx(scene, constraint_cfg()))
    assert res.complete and res.epochs == 80
    assert found == []
    assert np.max(np.linalg.norm(res.positions - scene.truth_t, axis=1)) < 0.05


def test_tree_checker_detects_a_plane_below_the_root(monkeypatch):
    """The checker itself: with iSAM2's default ordering (no constrainedKeys) the plane leaves the root."""
    found: list[str] = []
    orig = inc.LagSmoother.update

    def checked(self, *a, **kw):
        orig(self, *a, **kw)
        found.extend(tree_violations(self.isam))

    monkeypatch.setattr(inc.LagSmoother, "_update_params", lambda self, g, v: inc.gtsam.ISAM2UpdateParams())
    monkeypatch.setattr(inc.LagSmoother, "update", checked)
    scene = gap_scene(30, 30)
    FixedLagSmoother().run(scene.epochs, make_ctx(scene, constraint_cfg()))
    assert any("plane below the root" in v for v in found)


@pytest.mark.parametrize("planes", [BOX_PLANES, PLANES], ids=["no_constraint", "constraint"])
def test_lag_backend_equals_incremental_fixed_lag_smoother(planes):
    """Same factors, same marginalisation as gtsam.IncrementalFixedLagSmoother (the "ifls" reference): the same
    smoothed poses and covariances (round-off)."""
    scene = make_scene(K=60, sigma_points=0.02, planes=planes, seed=5, pose_obs_sigma=(0.3, 0.01))
    cfg = constraint_cfg(fixed_lag_s=0.5)
    a = FixedLagSmoother("lag").run(scene.epochs, make_ctx(scene, cfg))
    b = FixedLagSmoother("ifls").run(scene.epochs, make_ctx(scene, cfg))
    assert a.complete and b.complete
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-9)
    np.testing.assert_allclose(a.euler_rad, b.euler_rad, atol=1e-9)
    np.testing.assert_allclose(a.covariances, b.covariances, atol=1e-12)


def test_solver_state_does_not_grow(monkeypatch):
    """Constant memory: after the first window the iSAM2 holds the same number of variables and factor slots and
    a bounded tree, however long the run (200 epochs = 20 windows)."""
    sizes: list[tuple[int, int, int]] = []
    orig = inc.LagSmoother.update

    def measured(self, g=None, values=None, stamps=None):
        orig(self, g, values, stamps)
        if stamps:                                        # once per epoch (not the extra iterations)
            sizes.append((self.isam.getLinearizationPoint().size(), self.isam.getFactorsUnsafe().size(),
                          self.isam.treeNnz()))

    monkeypatch.setattr(inc.LagSmoother, "update", measured)
    scene = gap_scene(200, 120)
    res = FixedLagSmoother().run(scene.epochs, make_ctx(scene, constraint_cfg()))
    assert res.complete
    s = np.array(sizes)
    window = int(round(1.0 / scene.dt))                    # fixed_lag_s = 1 s
    # variables: the window's states (window or window + 1 epochs, as the stamps round) and the plane
    assert set(s[2 * window:, 0]) <= {2 * window + 1, 2 * (window + 1) + 1}
    assert s[2 * window:, 1].max() <= s[2 * window:4 * window, 1].max()   # factor slots are reused
    assert s[2 * window:, 2].max() <= 1.2 * s[2 * window:4 * window, 2].max()


def test_batch_update_constrains_every_variable(monkeypatch):
    """When iSAM2 takes its batch path (predictUpdateInfo's flag) it re-orders every variable, but the predicted
    affected set does not hold them all; the keys left out of constrainedKeys fell into group 0 with the oldest
    window state. Every batch update must give every variable (and the new ones) a group."""
    checked: list[int] = []
    orig = inc.LagSmoother._update_params

    def params(self, g, values):
        up = orig(self, g, values)
        _, batch = self.isam.predictUpdateInfo(g, values, inc.gtsam.ISAM2UpdateParams())
        if batch:
            keys = {int(k) for k in self.isam.getLinearizationPoint().keys()} | {int(k) for k in values.keys()}
            groups = up.constrainedKeys
            assert groups.size() == len(keys)
            levels = [groups.at(k) for k in keys]             # raises for a key without a group
            assert sorted(set(levels)) == list(range(max(levels) + 1))      # dense group numbers
            checked.append(len(keys))
        return up

    monkeypatch.setattr(inc.LagSmoother, "_update_params", params)
    scene = make_scene(K=60, sigma_points=0.02, planes=PLANES, seed=5, pose_obs_sigma=(0.3, 0.01))
    res = FixedLagSmoother().run(scene.epochs, make_ctx(scene, constraint_cfg(fixed_lag_s=0.5,
                                                                           relinearize_threshold=1e-4)))
    assert res.complete
    assert len(checked) >= 5                          # batch updates happened, also with a full window


def test_constraint_study_realisation_runs_through(monkeypatch, tmp_path):
    """Realisation 2 of the constraint-facade study (filter_vs_smoother.toml), 150 epochs: batch updates (old
    states relinearised while the pose prior pulls at start-up) re-ordered the keys missing from
    predictUpdateInfo's set freely, x10 was eliminated before x9, and marginalizeLeaves of the non-leaf dropped
    a window state: "Requested the BayesTree clique for a key that is not in the BayesTree" at epoch 110."""
    from pathlib import Path

    from georef_fg.studies.config import load_study
    from georef_fg.studies.runner import make_tasks, run_task

    found = record_tree_violations(monkeypatch)
    root = Path(__file__).resolve().parents[1]
    (tmp_path / "tasks").mkdir()
    tasks = make_tasks(load_study(root / "scenarios/studies/filter_vs_smoother.toml"), tmp_path, realisations=3,
                       epochs=150)
    task = next(t for t in tasks if t["variant"] == "constraint" and t["realisation"] == 2)
    task["estimators"] = ["fixed-lag"]
    row = next(r for r in run_task(task)["rows"] if r["estimator"] == "fixed-lag")
    assert row["error"] is None and row["epochs"] == 150
    assert found == []
