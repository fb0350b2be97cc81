import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# The suite's tests and benchmarks write artifacts (PNGs) here; gitignored.
ARTIFACTS = ROOT / "artifacts"


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def shared_assets() -> Path:
    p = Path(os.environ.get("TELE360_SHARED", SHARED)) / "assets"
    if not p.is_dir():
        pytest.fail(f"shared test assets not found at {p}: set TELE360_SHARED to the shared/ folder")
    return p
