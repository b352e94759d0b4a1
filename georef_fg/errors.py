"""The exception family. The CLI turns every GeorefError into one line `error: <file>: <problem>`, exit 1."""
from __future__ import annotations

from pathlib import Path


class GeorefError(Exception):
    """Root of all known errors. `source` names the file (or config key) the problem is in."""

    def __init__(self, message: str, source: str | Path | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.source = None if source is None else str(source)

    def __str__(self) -> str:
        return f"{self.source}: {self.message}" if self.source else self.message


class ConfigError(GeorefError):
    """A scenario/run/study configuration is invalid (unknown key, value out of range)."""


class ModelFileError(GeorefError):
    """A building model or DTM file cannot be read or is not what it claims to be."""


class DataError(GeorefError):
    """Scans, trajectories or a dataset directory are missing, broken or inconsistent."""


class CRSMismatchError(GeorefError):
    """Inputs are in different or unknown coordinate reference systems."""


class EstimationError(GeorefError):
    """An estimator failed (indeterminate system, divergence); names the epoch and variable."""

    def __init__(self, message: str, source: str | Path | None = None, epoch: int | None = None,
                 variable: str | None = None) -> None:
        super().__init__(message, source)
        self.epoch = epoch
        self.variable = variable
