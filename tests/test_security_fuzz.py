"""A bounded run of benchmarks/fuzz.py (the full run: 100,000 ingest records and 20,000
recording files, docs/SECURITY.md): mutated ingest records against a real server on loopback
and mutated recording files opened and played as the server does. No crash, no hang, no
exception that is not a RecordError, no server traceback, the other stream's viewer keeps
its frame rate."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(180)


def test_bounded_fuzz_run(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import fuzz
    finally:
        sys.path.pop(0)
    res = fuzz.main(["--records", "3000", "--files", "400", "--seed", "1360", "--json", str(tmp_path / "fuzz.json")])
    ing, rec = res["ingest"], res["recordings"]
    assert ing["records"] == 3000 and ing["untyped"] == 0 and ing["hang"] == 0 and ing["closed"] == 0
    assert ing["refused"] > 1000 and ing["accepted"] > 0  # both paths really exercised
    assert ing["server_errors"] == 0, ing["server_error_samples"]
    assert ing["healthz_after"] == 200 and ing["probes"] == 6
    assert ing["steady_viewer_fps"] > 25  # (30 fps; a loaded shared machine adds jitter)
    assert rec["files"] == 400 and rec["untyped"] == 0 and rec["hang"] == 0, rec["untyped_samples"]
    assert rec["played"] > 0 and rec["refused"] > 0 and rec["damaged_records_skipped"] > 0
