"""Hand-made records, damaged recordings and lying indexes for the format, recording and
security tests (real encoded records come from tests/support/servers.py: tiny_sequence,
write_tiny_recording)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from viewer_py.format.quantize import Ranges
from viewer_py.format.records import FrameRecord, LadderRecord, StreamHeader

#: tests/golden: the golden recordings (tiny_hevc.t360, tiny_vp9.t360, ...) and their expected planes.
GOLDEN = Path(__file__).resolve().parents[1] / "golden"

RANGES = Ranges((-1.0, 0.0, -1.0), (1.0, 2.0, 1.0), -7.0, -2.0)


def header(**kw) -> StreamHeader:
    """A stream header: 2 HEVC views of 64x64 at 30 fps, overridden by ``kw``."""
    d = dict(codec="hevc", views=2, tile_width=64, tile_height=64, fps=30.0)
    d.update(kw)
    return StreamHeader(**d)


def frame(i=5, key=True, msb=b"\x00\x00\x01msb", lsb=b"lsb-bytes") -> FrameRecord:
    """A frame record of two views with the given (not decodable) access units."""
    cams = np.arange(18, dtype=np.float32).reshape(2, 9)
    return FrameRecord(i, 1234.5 + i, key, RANGES, cams, msb, lsb)


def ladder_header(n_rungs=3) -> StreamHeader:
    """A ladder stream's header: 2 HEVC views of 64x64, GOP 4, ``n_rungs`` LSB rungs."""
    return StreamHeader(codec="hevc", views=2, tile_width=64, tile_height=64, fps=30, gop=4,
                        extra={"ladder": [{"lsb_qp": 24 + 8 * r} for r in range(n_rungs)]})


def ladder_record(i: int, n_rungs=3, gop=4) -> bytes:
    """Ladder record ``i``: MSB ``M{i}``, rung r's LSB ``L{i}-rung{r}`` (not decodable: the
    bytes say which rung a viewer got)."""
    cams = np.zeros((2, 9), np.float32)
    cams[:, 0] = 1
    rng = Ranges(np.zeros(3, np.float32), np.ones(3, np.float32), -5.0, 0.0)
    return LadderRecord(i, 1000.0 + i / 30, i % gop == 0, rng, cams, b"M%d" % i,
                        [b"L%d-rung%d" % (i, r) for r in range(n_rungs)]).to_bytes()


def damage(path, position: int, where: str) -> int:
    """Overwrite part of the record at file ``position`` (per its index row): ``payload``
    keeps the envelope, ``envelope`` hits the magic and length. Returns its frame index."""
    from viewer_py.format.recording import RecordingReader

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


#: Frames of the ``tiny_rec`` fixture's recording (tests/conftest.py).
TINY_FRAMES = 4


def encode_tiny_performer(path, frames: int = TINY_FRAMES):
    """The tiny synthetic performer (2 views of 64x64) as an HEVC recording, LSB QP 20, one GOP."""
    from viewer_py.codec.sequence import encode_sequence
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    encode_sequence((perf.frame(i) for i in range(frames)), path, progress=False, qp=20, gop=30,
                    fps=30.0, profile="tiny")
    return path


# ---- indexes that lie plausibly (issue 24): only the records can tell ---------------------------
def lie(path, edit):
    """Rewrite the index of ``path`` with ``edit(rows)`` applied (rows: a copy; the edit may
    return a new array), still claiming to describe the file (its size): only the records
    can tell."""
    from viewer_py.format.recording import INDEX_DTYPE, index_path, write_index

    ip = index_path(path)
    rows = np.frombuffer(ip.read_bytes(), INDEX_DTYPE, offset=20).copy()
    out = edit(rows)
    write_index(path, rows if out is None else out, os.path.getsize(path))


def shift_row(rows):
    rows[7]["offset"] += 8  # starts 8 bytes into its record, ends where it did: no overlap
    rows[7]["length"] -= 8


def renumber(rows):
    rows["frame_index"][10:] += 100


def false_keyframe(rows):
    rows[5]["flags"] = 1


LIES = {
    "shifted_row": shift_row,
    "three_rows_removed": lambda rows: np.delete(rows, [20, 21, 22]),
    "last_rows_removed": lambda rows: rows[:-4],
    "false_keyframe_flag": false_keyframe,
    "renumbered_frames": renumber,
    "swapped_lengths": lambda rows: _swap_lengths(rows),
}


def _swap_lengths(rows):
    """Rows 1 and 2 exchange lengths, and row 2 starts where the new row 1 ends: the rows
    still tile the file, but neither points at a whole record."""
    a, b = int(rows[1]["length"]), int(rows[2]["length"])
    rows[1]["length"], rows[2]["length"] = b, a
    rows[2]["offset"] = rows[1]["offset"] + b
