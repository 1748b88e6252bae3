"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.world.mrclam import default_dataset_path as dataset_path


@pytest.fixture(scope="module")
def real_path() -> Path:
    """MR.CLAM dataset 6 (``GBP_SWARM_DATA`` or the shared data folder); skips without it."""
    p = dataset_path()
    if not (p / "Barcodes.dat").exists():
        pytest.skip(f"MR.CLAM dataset 6 not found at {p}")
    return p
