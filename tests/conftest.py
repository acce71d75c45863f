import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = ROOT.parent / "shared" / "data" / "real"
FIXTURES = Path(__file__).resolve().parent / "fixtures"

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def real_data() -> Path:
    """The third-party real data folder (../shared/data/real); skips when absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real data not found at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture
def toy_hand_folder() -> Path:
    return FIXTURES / "dhm_toy" / "hand_model"
