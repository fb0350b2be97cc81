import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Test scenes live in the repository (tests/assets, each with its licence): a fresh clone
# needs nothing outside it.
ASSETS = ROOT / "tests" / "assets"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# The suite's tests and benchmarks write artifacts (PNGs) here; gitignored.
ARTIFACTS = ROOT / "artifacts"


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def test_assets() -> Path:
    """tests/assets: the real 3DGS scene (donut_3dgs.ply, MIT, licence beside it)."""
    return ASSETS
