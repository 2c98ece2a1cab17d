"""Shared test fixtures. Real logs live in ``../shared/data`` beside the repository (read-only)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The real driving logs (see ../shared/data/PROVENANCE.md). Override with ANCHORTOOLS_SHARED_DATA.
SHARED_DATA = Path(os.environ.get("ANCHORTOOLS_SHARED_DATA", REPO.parent / "shared" / "data"))

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of the real sample logs; the whole suite needs them."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real sample logs not found at {SHARED_DATA} (set ANCHORTOOLS_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture
def one_torch_thread():
    """Tiny tensors: one torch thread avoids oversubscription on a loaded 2-core machine (the
    thread count is put back afterwards). Modules use it with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
