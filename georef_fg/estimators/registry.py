"""Estimator names -> classes (lazy imports, no `if name == ...` chains)."""
from __future__ import annotations

import importlib

from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Estimator

#: name -> "module:Class"; every class is constructed without arguments and reads ctx.config in run().
ESTIMATORS: dict[str, str] = {
    "lkf": "georef_fg.estimators.lkf:LKF",
    "iekf": "georef_fg.estimators.iekf:IEKF",
    "isam2": "georef_fg.estimators.isam2_filter:ISAM2Filter",
    "smoother": "georef_fg.estimators.smoother:BatchSmoother",
    "fixed-lag": "georef_fg.estimators.fixed_lag:FixedLagSmoother",
}


def get_estimator(name: str) -> Estimator:
    """A new estimator instance by registry name; an unknown name is a ConfigError listing the known ones."""
    try:
        target = ESTIMATORS[name]
    except KeyError:
        raise ConfigError(f"unknown estimator '{name}' (known: {', '.join(ESTIMATORS)})", "estimators") from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)()
