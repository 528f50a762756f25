"""Shared fixtures: tiny synthetic scenes, and the read-only third-party data in ../shared (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BINSEG_SHARED", REPO.parent / "shared"))

# Keep the 2-core machine responsive when several test processes run.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"third-party test data not found at {SHARED} (a user's clone has none)")
    return SHARED


@pytest.fixture
def phoxi_dir(shared_dir) -> Path:
    folder = shared_dir / "real" / "phoxi"
    if not folder.is_dir():
        pytest.skip(f"PhoXi scans not found at {folder}")
    return folder


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
