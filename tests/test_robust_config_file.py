"""`run --config` lays a settings file over the scenario's / dataset's estimation settings
(pipeline.load_run_config): keys it sets replace, keys it omits keep the base's; a misspelt key names the file.
The shipped scenarios/settings/robust.toml equals tools/bench_robustness.py's "robust" setting."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from georef_fg import pipeline
from georef_fg.config import EstimationConfig
from georef_fg.errors import ConfigError
from georef_fg.sim.config import load_scenario

REPO = Path(__file__).resolve().parents[1]
RIEGL = REPO / "scenarios" / "urban_canyon_riegl.toml"


def test_overlay_keeps_the_scenario_settings(tmp_path):
    over = tmp_path / "over.toml"
    over.write_text('[estimation.graph]\nrobust_kernel = "cauchy"\n\n[estimation.measurement]\n'
                    'sigma_ls_model_m = 0.1\n')
    base = load_scenario(RIEGL).estimation
    cfg = pipeline.load_run_config(None, RIEGL, over)
    assert cfg.graph.robust_kernel == "cauchy" and cfg.measurement.sigma_ls_model_m == 0.1
    # everything else is the scenario's, not the defaults (the Riegl pose's sigmas differ from them)
    assert base.measurement.sigma_position_m != EstimationConfig().measurement.sigma_position_m
    assert cfg.measurement.sigma_position_m == base.measurement.sigma_position_m
    assert cfg.measurement.sigma_ls_dtm_m == base.measurement.sigma_ls_dtm_m
    assert cfg.graph.model_copy(update={"robust_kernel": base.graph.robust_kernel}) == base.graph
    assert cfg.model_copy(update={"graph": base.graph, "measurement": base.measurement}) == base


def test_overlay_without_base_is_over_the_defaults(tmp_path):
    over = tmp_path / "over.toml"
    over.write_text("[estimation.iekf]\ninnovation_gate_k = 4.0\n")
    cfg = pipeline.load_run_config(None, None, over)
    assert cfg == EstimationConfig().model_copy(update={"iekf": EstimationConfig().iekf.model_copy(
        update={"innovation_gate_k": 4.0})})


def test_overlay_misspelt_key_names_the_file(tmp_path):
    over = tmp_path / "bad.toml"
    over.write_text("[estimation.graph]\nrobust_kernell = \"huber\"\n")
    with pytest.raises(ConfigError) as e:
        pipeline.load_run_config(None, RIEGL, over)
    assert "bad.toml" in str(e.value) and "robust_kernell" in str(e.value)


def test_shipped_robust_file_equals_the_bench_setting():
    sys.path.insert(0, str(REPO / "tools"))
    try:
        from bench_robustness import SCENARIOS, robust_config
    finally:
        sys.path.pop(0)
    for name in ("clean", "faulted_facade"):
        base = load_scenario(SCENARIOS[name]).estimation
        cfg = pipeline.load_run_config(None, SCENARIOS[name], REPO / "scenarios" / "settings" / "robust.toml")
        assert cfg == robust_config(base, 3.0, "huber")
        assert cfg != base


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "scenarios" / "settings").glob("*.toml")))
def test_shipped_settings_files_are_valid_overlays(name):
    """Every shipped settings file lays over a scenario without error and changes what it says it changes."""
    cfg = pipeline.load_run_config(None, RIEGL, REPO / "scenarios" / "settings" / name)
    assert cfg != load_scenario(RIEGL).estimation
    if name == "model_planes.toml":                     # the graph's and the IEKF's, nothing else
        base = load_scenario(RIEGL).estimation
        assert cfg.graph.model_plane_sigma_m == cfg.iekf.model_plane_sigma_m == 0.03
        assert cfg.model_copy(update={"graph": base.graph, "iekf": base.iekf}) == base


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "scenarios" / "studies").glob("*.toml")))
def test_shipped_study_files_load(name):
    """Every shipped study file validates (its variants' dotted keys exist, its estimators are known)."""
    from georef_fg.studies.config import load_study

    st = load_study(REPO / "scenarios" / "studies" / name)
    assert st.variants


def test_two_overlays_in_order_equal_the_bench_setting():
    """--config robust.toml --config model_planes.toml = tools/bench_robustness.py's "robust-model-planes"; the
    later file wins where both set a key."""
    sys.path.insert(0, str(REPO / "tools"))
    try:
        from bench_robustness import MODEL_PLANE_SIGMA_M, robust_config
    finally:
        sys.path.pop(0)

    s = REPO / "scenarios" / "settings"
    scen = REPO / "scenarios" / "urban_canyon_artificial.toml"
    cfg = pipeline.load_run_config(None, scen, [s / "robust.toml", s / "model_planes.toml"])
    base = load_scenario(scen).estimation
    assert cfg == robust_config(base, 3.0, "huber", model_planes_m=MODEL_PLANE_SIGMA_M)
    assert cfg.graph.model_plane_sigma_m == cfg.iekf.model_plane_sigma_m == 0.03
    assert cfg.graph.robust_kernel == "huber"
    rev = pipeline.load_run_config(None, scen, [s / "model_planes.toml", s / "robust.toml"])
    assert rev == cfg                                   # disjoint keys: the order does not matter here


def test_later_overlay_wins(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text("[estimation.graph]\nrobust_k = 2.0\nrobust_kernel = \"huber\"\n")
    b.write_text("[estimation.graph]\nrobust_k = 3.0\n")
    cfg = pipeline.load_run_config(None, RIEGL, [a, b])
    assert cfg.graph.robust_k == 3.0 and cfg.graph.robust_kernel == "huber"
