"""Shared fixtures. Real public files are reached only through `data_dir` (GEOREF_FG_DATA)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The folder of real public test files (../shared/data or $GEOREF_FG_DATA).

    Missing -> skip with the reason, unless GEOREF_FG_REQUIRE_DATA=1 (CI), where it is a failure.
    """
    path = Path(os.environ.get("GEOREF_FG_DATA", str(_DEFAULT)))
    if not (path / "SOURCES.md").is_file():
        msg = f"real test data not found at {path} (set GEOREF_FG_DATA)"
        if os.environ.get("GEOREF_FG_REQUIRE_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20201)
