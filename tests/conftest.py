"""Shared test fixtures.  Tests may read ../shared (development data); the product may not."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CITRUSMAP_SHARED", REPO.parent / "shared")) / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared development data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def canopy_root(tmp_path_factory) -> Path:
    """A two-view simulated canopy session (seed 3), simulated once for every test that maps or
    detects on it (none writes into it)."""
    sim = pytest.importorskip("pipeline.sim")
    root = tmp_path_factory.mktemp("sim") / "canopy"
    sim.simulate_session("canopy", 3, root, n_views=2)
    return root
