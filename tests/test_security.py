"""Server hardening (issue 10): each numbered probe of the issue, against a real uvicorn
server on loopback. Every test here failed before its fix."""
from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
import pytest

from server.config import ServerConfig
from viewer_py.format.recording import INDEX_DTYPE, RecordingReader, index_path
from viewer_py.format.records import parse_record

from .server_fixtures import (
    TOKEN, ServerThread, close_of, frame_index, kind, open_producer, open_viewer, recv_n, recv_until_quiet,
    tiny_sequence, wait_for, write_tiny_recording,
)

pytestmark = pytest.mark.timeout(90)
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_config(tmp_path, **kw) -> ServerConfig:
    base = dict(data_dir=tmp_path, ingest_token=TOKEN, demo=False, progress=False)
    base.update(kw)
    return ServerConfig(**base)


@pytest.fixture
def server(tmp_path):
    servers = []

    def make(**kw) -> ServerThread:
        s = ServerThread(make_config(tmp_path, **kw)).start()
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.stop()


def without_timestamp(data: bytes) -> bytes:
    """A frame record with its timestamp and CRC blanked (the player re-stamps both)."""
    b = bytearray(data)
    b[12:16] = b"\0" * 4
    b[24:32] = b"\0" * 8
    return bytes(b)


def damage(path, position: int, where: str) -> int:
    """Overwrite part of the record at file ``position`` (per its index row): ``payload``
    keeps the envelope, ``envelope`` hits the magic and length. Returns its frame index."""
    with RecordingReader(path) as r:
        row = r.index[position]
    off, n = int(row["offset"]), int(row["length"])
    with open(path, "r+b") as f:
        if where == "payload":
            start = off + 16 + 60
            f.seek(start)
            f.write(np.random.default_rng(1).bytes(min(4096, off + n - start)))
        else:
            f.seek(off)
            f.write(b"XXXX\xff\xff\xff\xff")
    return int(row["frame_index"])


def play_once(srv, name: str, n_frames: int) -> list[bytes]:
    v = open_viewer(f"{srv.ws}/ws/{name}")
    got = recv_until_quiet(v, quiet=1.0)
    v.close()
    return got


# ---- 2, 3: damaged records in an indexed recording ------------------------------------------
@pytest.mark.parametrize("where", ["payload", "envelope"])
def test_damaged_record_is_skipped_and_reported_not_restamped(server, tmp_path, caplog, where):
    path = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    assert index_path(path).exists()
    bad = damage(path, 15, where)
    _, originals = tiny_sequence(40, 10)
    by_index = {frame_index(r): r for r in originals}
    caplog.set_level(logging.WARNING, logger="tele360.server")
    srv = server(recordings=[path], loop_recordings=False)
    got = play_once(srv, "clip", 40)
    frames = [m for m in got if kind(m) == "F"]
    # nothing damaged went out with a fresh CRC: every frame sent is its original, re-stamped
    for m in frames:
        parse_record(m)
        assert without_timestamp(m) == without_timestamp(by_index[frame_index(m)]), frame_index(m)
    sent = [frame_index(m) for m in frames]
    assert bad not in sent
    assert sent[-1] == 39  # playback went on past the damaged record (3: the task did not die)
    assert 20 in sent and not any(bad < i < 20 for i in sent)  # viewers resumed at the next keyframe
    st = srv.get("/api/streams/clip/control")[1]
    assert st["damaged_records"] == 1 and st["state"] == "ended"
    assert st["damaged"][0]["position"] == 15 and "Record" in st["damaged"][0]["error"]
    assert any("damaged record skipped" in r.getMessage() for r in caplog.records)


def test_inspect_lists_damaged_records(tmp_path, capsys):
    from viewer_py.cli import main

    path = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    bad = damage(path, 15, "payload")
    assert main(["inspect", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert [d["frame_index"] for d in s["damaged_records"]] == [bad]
    assert "CorruptRecord" in s["damaged_records"][0]["error"]
    assert main(["inspect", str(path)]) == 0
    assert f"damaged record frame {bad}" in capsys.readouterr().out


# ---- 10: an index whose rows do not describe the file is rebuilt ------------------------------
@pytest.mark.parametrize("row_patch", [
    {"offset": 2 ** 60}, {"length": 2 ** 31}, {"offset": 3}, {"flags": 7}, {"length": 4},
])
def test_bad_index_rows_rebuild_the_index(server, tmp_path, row_patch):
    path = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    ip = index_path(path)
    data = bytearray(ip.read_bytes())
    rows = np.frombuffer(bytes(data[20:]), INDEX_DTYPE).copy()
    for k, v in row_patch.items():
        rows[7][k] = v
    ip.write_bytes(bytes(data[:20]) + rows.tobytes())
    with RecordingReader(path) as r:
        assert len(r) == 20 and all(r.raw_at(i) for i in range(20))
    ip.write_bytes(bytes(data[:20]) + rows.tobytes())  # (the reader above rewrote it)
    srv = server(recordings=[path], loop_recordings=False)
    frames = [m for m in play_once(srv, "clip", 20) if kind(m) == "F"]
    assert [frame_index(m) for m in frames] == list(range(20))
