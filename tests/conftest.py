"""Shared fixtures: the bundled real sample (samples/), never ../shared."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
YCBV = SAMPLES / "ycbv-real"
LMO = SAMPLES / "lmo-unlabeled"
FOAM_BRICK = 21


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    return YCBV


@pytest.fixture(scope="session")
def ycbv():
    from poserefine.io.bop import BopDataset

    return BopDataset(YCBV, symmetric_obj_ids=(14, 21))


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One torch thread: these small ops gain little from a second one, and two spinning OpenMP threads on a busy
    2-core machine are 30x slower (measured in benchmarks/render.py's notes)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
