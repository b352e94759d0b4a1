"""Study files: a base scenario, estimators, realisations, a master seed, variants and sweeps by dotted key.

```toml
[study]
name = "sensitivity"
scenario = "../urban_canyon_artificial.toml"      # relative to the study file
estimators = ["lkf", "iekf", "isam2"]
realisations = 10
master_seed = 20201
epochs = 500                                       # optional: shorten every run
realise = "pose_information"                       # or "full" (see below)

[variants.base]                                    # optional named variants: dotted key = value
[variants.constraint]
"estimation.constraints.facades" = ["UC_W00_wall0"]

[sweeps]                                           # optional: every combination with every variant
"estimation.measurement.sigma_ls_model_m" = [0.05, 0.1, 0.2, 0.4]
```
`sweep_mode = "one_at_a_time"` varies one swept key at a time (the others at the scenario's value) instead of
the full product.
Dotted keys address the scenario document (`estimation.…`, `simulation.…`); each must name a field the
scenario model has, and every variant is validated as a whole scenario before anything runs.
Seeds: realisation r uses `SeedSequence(master_seed).spawn(realisations)[r]` (the same seeds in every
variant: common random numbers, so variants compare on the same noise).

What a realisation draws anew (`realise`):
- `"pose_information"` (the default): the world, trajectory, scans and laser-tracker reference are
  simulated ONCE per simulation configuration, with the scenario's own seed; realisation r re-draws only the
  pose information (the artificial pose of Eq. 5.21/5.22 on the base's Riegl pose, or the Riegl pose's
  white noise) and the initial pose given to the estimators, with its seed (georef_fg.sim.realisation).
  This is the thesis's set-up -- one campaign, many artificial poses -- and costs a pose file per
  realisation instead of a simulation (~11-15 s for the canyon).
- `"full"`: every realisation simulates the whole scenario with its seed (world effects, scanner noise,
  Riegl and tracker noise, initial pose: a Monte Carlo over everything the simulator draws).
Datasets are shared by every variant with the same simulation settings: estimation overrides never
re-simulate (the simulation uses the scenario with the simulation overrides only), and in
"pose_information" mode overrides of the pose information alone (`simulation.poses.pose_information`,
`.artificial.*`, `.riegl.*`, `.initial.*`) re-draw the poses on the same scans. Any other simulation override simulates
its own base dataset.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from georef_fg.config import _Frozen, parse_model, read_toml
from georef_fg.errors import ConfigError


class StudySettings(_Frozen):
    name: str
    scenario: str
    estimators: tuple[str, ...] = ("lkf", "iekf", "isam2", "smoother", "fixed-lag")
    realisations: int = Field(10, ge=1)
    master_seed: int = Field(0, ge=0)
    epochs: int | None = Field(None, ge=1)
    description: str = ""
    sweep_mode: Literal["product", "one_at_a_time"] = "product"
    realise: Literal["pose_information", "full"] = "pose_information"


class StudyFile(_Frozen):
    study: StudySettings
    variants: dict[str, dict[str, Any]] = {}
    sweeps: dict[str, list[Any]] = {}


@dataclass(frozen=True)
class Variant:
    """One configuration of the study: name, dotted overrides, the swept values (key -> value)."""

    name: str
    overrides: dict[str, Any]
    swept: dict[str, Any] = field(default_factory=dict)

    @property
    def simulation_overrides(self) -> dict[str, Any]:
        """Overrides of anything but the estimation settings (what a simulation depends on)."""
        return {k: v for k, v in self.overrides.items() if not k.startswith("estimation.")}

    @property
    def world_overrides(self) -> dict[str, Any]:
        """Simulation overrides other than the pose information's (those change the world, scans, ...)."""
        from georef_fg.sim.realisation import is_pose_only_key

        return {k: v for k, v in self.simulation_overrides.items() if not is_pose_only_key(k)}

    @property
    def pose_overrides(self) -> dict[str, Any]:
        from georef_fg.sim.realisation import is_pose_only_key

        return {k: v for k, v in self.simulation_overrides.items() if is_pose_only_key(k)}


@dataclass(frozen=True)
class Study:
    """A parsed, validated study: settings, the scenario path (absolute), its raw TOML document, variants."""

    path: Path
    settings: StudySettings
    scenario_path: Path
    scenario_doc: dict[str, Any]
    variants: tuple[Variant, ...]

    def seeds(self, realisations: int | None = None) -> list[int]:
        """Seeds of the realisations: SeedSequence(master_seed).spawn(R)[r] -> one uint32 each."""
        R = self.settings.realisations if realisations is None else int(realisations)
        return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(self.settings.master_seed).spawn(R)]


def _has_path(d: Any, parts: list[str]) -> bool:
    for p in parts:
        if not isinstance(d, dict) or p not in d:
            return False
        d = d[p]
    return True


def set_dotted(doc: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """A deep copy of doc with doc[a][b][c] = value for key "a.b.c" (tables created as needed)."""
    out = copy.deepcopy(doc)
    cur = out
    parts = key.split(".")
    for p in parts[:-1]:
        nxt = cur.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            cur[p] = nxt
        cur = nxt
    cur[parts[-1]] = value
    return out


def apply_overrides(doc: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    for k, v in overrides.items():
        doc = set_dotted(doc, k, v)
    return doc


def _label(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "+".join(_label(x) for x in v) or "none"
    return str(v).replace("/", "_").replace(" ", "")


def scenario_doc_for(study: Study, variant: Variant) -> dict[str, Any]:
    return apply_overrides(study.scenario_doc, variant.overrides)


def validate_scenario_doc(doc: dict[str, Any], source: str):
    from georef_fg.sim.config import ScenarioConfig

    return parse_model(ScenarioConfig, doc, source)


def load_study(path: str | Path) -> Study:
    """Read and validate a study file: every variant must be a valid scenario; unknown dotted keys and
    unknown estimators are ConfigError naming the key and the file."""
    from georef_fg.estimators.registry import ESTIMATORS
    from georef_fg.sim.config import load_scenario

    p = Path(path).resolve()
    sf = parse_model(StudyFile, read_toml(p), p)
    st = sf.study
    for e in st.estimators:
        if e not in ESTIMATORS:
            raise ConfigError(f"study.estimators: unknown estimator '{e}' (known: {', '.join(ESTIMATORS)})", p)
    scen = Path(st.scenario)
    scen = scen if scen.is_absolute() else (p.parent / scen).resolve()
    base = load_scenario(scen)
    full = base.model_dump(mode="json")
    raw = read_toml(scen)
    named = dict(sf.variants) or {"base": {}}
    for key, values in sf.sweeps.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"sweeps.{key}: give a non-empty list of values", p)
    all_keys = {k for ov in named.values() for k in ov} | set(sf.sweeps)
    for key in sorted(all_keys):
        if not _has_path(full, key.split(".")):
            raise ConfigError(f"{key}: unknown key in scenario {scen.name} (dotted keys start with "
                              "'estimation.' or 'simulation.')", p)
    variants = []
    sweep_keys = list(sf.sweeps)
    if not sweep_keys:
        combos: list[dict[str, Any]] = [{}]
    elif st.sweep_mode == "product":
        combos = [dict(zip(sweep_keys, c)) for c in itertools.product(*[sf.sweeps[k] for k in sweep_keys])]
    else:
        combos = [{k: v} for k in sweep_keys for v in sf.sweeps[k]]
    for vname, ov in named.items():
        for swept in combos:
            name = vname if not swept else vname + "".join(
                f"__{k.rsplit('.', 1)[-1]}={_label(v)}" for k, v in swept.items())
            variants.append(Variant(name, {**ov, **swept}, swept))
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise ConfigError("variant names are not unique after expanding the sweeps", p)
    study = Study(p, st, scen, raw, tuple(variants))
    for v in variants:
        cfg = validate_scenario_doc(scenario_doc_for(study, v), f"{p} (variant {v.name})")
        if st.realise == "pose_information" and cfg.simulation.poses.pose_information == "none":
            raise ConfigError(f"variant {v.name}: realise = \"pose_information\" needs pose information "
                              "(simulation.poses.pose_information is 'none'); use realise = \"full\"", p)
    return study


def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def simulation_doc(study: Study, overrides: dict[str, Any]) -> dict[str, Any]:
    """The scenario document a dataset is simulated from: the study's scenario with the given (simulation)
    overrides only, so that estimation overrides (e.g. estimation.initial, which the simulator uses for the
    start-pose perturbation) never make a shared dataset depend on which variant simulated it first."""
    return apply_overrides(study.scenario_doc, overrides)


def _resolved(doc: dict[str, Any], source: str) -> dict[str, Any]:
    return validate_scenario_doc(doc, source).model_dump(mode="json")


def simulation_key(study: Study, variant: Variant, seed: int, epochs: int | None) -> str:
    """realise = "full": one dataset per (resolved simulation document, seed, epochs); variants that differ
    only in estimation settings share it."""
    doc = simulation_doc(study, variant.simulation_overrides)
    return _hash({"doc": _resolved(doc, str(study.path)), "seed": int(seed), "epochs": epochs})


def base_key(study: Study, variant: Variant, epochs: int | None) -> str:
    """realise = "pose_information": the base dataset (world, scans, reference; the scenario's seed) of a
    variant: the resolved scenario with its world overrides (not the pose-only or estimation ones)."""
    doc = simulation_doc(study, variant.world_overrides)
    return "base-" + _hash({"doc": _resolved(doc, str(study.path)), "epochs": epochs})


def realisation_key(study: Study, variant: Variant, seed: int, epochs: int | None) -> str:
    """realise = "pose_information": the realisation dataset: base key + the resolved pose information and
    initial-pose settings + the realisation's seed."""
    full = _resolved(simulation_doc(study, variant.simulation_overrides), str(study.path))
    p = full["simulation"]["poses"]
    return _hash({"base": base_key(study, variant, epochs), "seed": int(seed),
                  "poses": {k: p[k] for k in ("pose_information", "artificial", "riegl", "initial")}})
