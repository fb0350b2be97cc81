"""Recording files (``.t360``): the stream header record followed by frame records,
byte for byte what travels over the wire (docs/FORMAT.md section 6). A ladder stream's
recording (its header declares ``extra.ladder``) holds ladder records: the MSB once, every
rung's LSB (docs/FORMAT.md 5.3).

- Append-only; every record carries its own CRC-32.
- A crash mid-write leaves a torn tail: readers stop before it, and a writer reopening the
  file truncates just that partial record, so at most the record being written is lost.
- A damaged record in the middle is skipped by scanning for the next magic; everything
  before (and after) it still reads.
- Audio records (docs/FORMAT.md 5.4) sit between frame records, where they arrived: the
  index lists frame records only, and the audio of frame row ``p`` is the audio records in
  the bytes between row ``p - 1`` and row ``p`` (:meth:`RecordingReader.audio_before`), so
  seeking to a frame finds its sound with no index of its own.
- Seekable by frame index through a sidecar index ``NAME.t360.idx`` that is rebuilt when
  missing, unreadable or out of date (it records the file size it describes), and when it
  lies: every row is checked against the record it points to (envelope, length, frame
  index, keyframe flag: a 24-byte read per row at open, and again on the bytes of each
  record read), and the bytes between rows are scanned, so that the index never leaves a
  record of the file unplayed (see :class:`RecordingReader`).
"""
from __future__ import annotations

import logging
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .ladder import LadderError, half_rungs, rungs_of
from .records import (
    DEFAULT_MAX_PAYLOAD, ENVELOPE_SIZE, FORMAT_VERSION, FRAME_FIXED_SIZE, KIND_AUDIO, KIND_FRAME, KIND_HEADER,
    KIND_LADDER, MAGIC, AudioRecord, FrameRecord, LadderRecord, RecordError, StreamHeader, TruncatedRecord,
    parse_envelope_header, parse_record,
)

log = logging.getLogger(__name__)

INDEX_MAGIC = b"T3IX"
INDEX_VERSION = 1
INDEX_DTYPE = np.dtype([("frame_index", "<u4"), ("flags", "<u4"), ("offset", "<u8"), ("length", "<u4")])
# The first 24 bytes of a frame record: its envelope, then its frame index and flags.
HEAD_DTYPE = np.dtype([("magic", "S4"), ("kind", "u1"), ("version", "u1"), ("reserved", "<u2"), ("length", "<u4"),
                       ("crc", "<u4"), ("frame_index", "<u4"), ("flags", "<u4")])
_HEAD = struct.Struct("<4sBBHIIII")  # HEAD_DTYPE, for one record
MAX_REASONS = 10  # index problems kept in IndexReport.reasons (all are counted)


class RecordingError(RecordError):
    """A recording file cannot be used (no header, wrong file, mismatched header...)."""


@dataclass
class ScanReport:
    """What a scan of a recording found besides good records."""

    damaged: list[tuple[int, str]] = field(default_factory=list)  # (offset, problem)
    torn_tail_bytes: int = 0
    end_of_good_data: int = 0  # offset just past the last good record

    @property
    def clean(self) -> bool:
        return not self.damaged and self.torn_tail_bytes == 0


@dataclass
class IndexReport:
    """What the reader found of its index, for the API (``to_json``)."""

    source: str = "index file"  # "index file" (checked) or "scan" (rebuilt from the records)
    rebuilds: int = 0  # by this reader, at open or while serving
    reasons: list[str] = field(default_factory=list)  # why, the last MAX_REASONS
    damaged_rows: list[int] = field(default_factory=list)  # positions kept: damaged records, rows vouched for
    generation: int = 0  # +1 at every rebuild: positions and frame indices read before are stale

    def to_json(self) -> dict:
        return {"source": self.source, "rebuilds": self.rebuilds, "reasons": list(self.reasons),
                "damaged_rows": list(self.damaged_rows), "generation": self.generation}


def index_path(path: str | os.PathLike) -> Path:
    return Path(str(path) + ".idx")


def _scan(fd: int, start: int, size: int, max_payload: int, report: ScanReport):
    """Yield (offset, length, kind, record) for good records in [start, size); fill report.
    Positional reads only: safe beside other threads reading the same descriptor."""
    off = start
    while off < size:
        head = os.pread(fd, ENVELOPE_SIZE, off)
        try:
            _, length, _ = parse_envelope_header(head, max_payload)
            if off + ENVELOPE_SIZE + length > size:
                raise TruncatedRecord("record runs past the end of the file")
            rec, n = parse_record(os.pread(fd, ENVELOPE_SIZE + length, off), max_payload)
        except TruncatedRecord as e:
            # Torn tail unless a later good record exists (then it is damage in the middle).
            nxt = _find_magic(fd, off + 1, size)
            if nxt is None:
                report.torn_tail_bytes = size - off
                log.warning("recording: torn tail of %d bytes at offset %d (%s)", size - off, off, e)
                return
            report.damaged.append((off, str(e)))
            off = nxt
            continue
        except RecordError as e:
            report.damaged.append((off, str(e)))
            log.warning("recording: damaged record at offset %d: %s", off, e)
            nxt = _find_magic(fd, off + 1, size)
            if nxt is None:
                report.torn_tail_bytes = size - off
                return
            off = nxt
            continue
        kind = (KIND_HEADER if isinstance(rec, StreamHeader) else KIND_LADDER if isinstance(rec, LadderRecord)
                else KIND_AUDIO if isinstance(rec, AudioRecord) else KIND_FRAME)
        yield off, n, kind, rec
        off += n
        report.end_of_good_data = off


def _find_magic(fd: int, start: int, size: int, chunk: int = 1 << 20) -> int | None:
    off = start
    while off < size:
        buf = os.pread(fd, min(chunk + len(MAGIC) - 1, size - off), off)
        i = buf.find(MAGIC)
        if i >= 0:
            return off + i
        if not buf:
            return None
        off += chunk
    return None


def _head_checks(h, r) -> list:
    """[(disagrees, reason)] between a record's head ``h`` and an index row ``r``: columns
    of HEAD_DTYPE and INDEX_DTYPE, as numpy arrays (every row at once) or as scalars (one
    record as it is served)."""
    return [
        (h["magic"] != MAGIC, "no record envelope there"),
        (((h["kind"] != KIND_FRAME) & (h["kind"] != KIND_LADDER)) | (h["version"] != FORMAT_VERSION)
         | (h["reserved"] != 0), "not a frame record envelope"),
        (h["length"] + ENVELOPE_SIZE != r["length"], "the record's length differs"),
        (h["frame_index"] != r["frame_index"], "the record's frame index differs"),
        ((h["flags"] & 1) != (r["flags"] & 1), "the record's keyframe flag differs"),
    ]


def _where(r, position: int) -> str:
    return f"row {position} (frame {int(r['frame_index'])}, offset {int(r['offset'])})"


def _head_problem(row, position: int, data: bytes) -> str | None:
    """Why the record read as ``data`` is not the one index ``row`` describes (None when
    it is)."""
    if len(data) < HEAD_DTYPE.itemsize:
        return f"{_where(row, position)}: {len(data)} bytes there, not a frame record"
    v = _HEAD.unpack_from(data)
    h = dict(zip(HEAD_DTYPE.names, v))
    r = {"length": int(row["length"]), "frame_index": int(row["frame_index"]), "flags": int(row["flags"])}
    for disagrees, reason in _head_checks(h, r):
        if disagrees:
            return f"{_where(row, position)}: {reason}"
    return None


def _head_mismatch(rows: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(mask of the rows whose record heads disagree with them, the reason per row or "")."""
    rows64 = {k: rows[k].astype(np.int64) for k in ("length", "frame_index", "flags")}
    heads_ = {k: heads[k] if k == "magic" else heads[k].astype(np.int64) for k in HEAD_DTYPE.names}
    bad = np.zeros(len(rows), bool)
    why = [""] * len(rows)
    for mask, reason in _head_checks(heads_, rows64):
        for i in np.nonzero(mask & ~bad)[0]:
            why[i] = f"{_where(rows[i], int(i))}: {reason}"
        bad |= mask
    return bad, why


class PositionOutOfRange(RecordingError, IndexError):
    """A file position past the reader's frames (after a rebuild, there may be fewer)."""


class RecordingReader:
    """Random access to a recording. ``len(reader)`` frames; ``reader[i]`` is the i-th
    frame record in file order; :meth:`by_frame_index` and :meth:`keyframe_at_or_before`
    seek by frame index.

    The index is never taken on trust. A loaded one is checked at open: its rows as a whole
    (:func:`index_problem`), each row against its record's first 24 bytes (envelope, length,
    frame index, keyframe flag), and the bytes between rows and after the last are scanned
    for records it omits. Every record read (:meth:`raw_at`, ``reader[i]``) is checked
    against its row again; a mismatch in a file that changed since its check re-checks it.
    A lie rebuilds the index from a scan of the file, in place (``index``, ``report`` and
    ``index_report`` change; ``index_report.generation`` counts rebuilds: positions and frame
    indices taken before are stale), instead of serving intact records as damaged or
    skipping them. A row whose record is damaged is kept when its neighbours vouch for it
    (it starts where the previous row ends, the next starts where it ends with a record
    that matches): the damage is then reported where it is (``index_report.damaged_rows``;
    :func:`~viewer_py.format.records.verify_frame` refuses its bytes). Thread-safe: reads
    are positional (``os.pread``), checks and rebuilds hold a lock.
    """

    def __init__(self, path: str | os.PathLike, max_payload: int = DEFAULT_MAX_PAYLOAD):
        self.path = Path(path)
        self.max_payload = max_payload
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording file")
        self._f = open(self.path, "rb")
        self._fd = self._f.fileno()
        self._lock = threading.Lock()
        self._checked_stat: tuple | None = None  # the file as the index was last checked against
        self.report = ScanReport()
        self.index_report = IndexReport()
        try:
            self.header, self._header_end = self._read_header()
            self.index = self._load_or_build_index()
        except BaseException:
            self._f.close()
            raise

    # ---- index ----------------------------------------------------------------------
    def _read_header(self) -> tuple[StreamHeader, int]:
        head = os.pread(self._fd, ENVELOPE_SIZE, 0)
        if head[:4] != MAGIC:
            raise RecordingError(f"{self.path}: not a tele360 recording (bad magic {head[:4]!r})")
        try:
            _, length, _ = parse_envelope_header(head, self.max_payload)
            rec, n = parse_record(os.pread(self._fd, ENVELOPE_SIZE + length, 0), self.max_payload)
        except RecordError as e:
            raise RecordingError(f"{self.path}: the stream header record is unreadable: {e}") from e
        if not isinstance(rec, StreamHeader):
            raise RecordingError(f"{self.path}: the first record is not a stream header")
        return rec, n

    def _stat(self) -> tuple:
        st = os.fstat(self._fd)
        return st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino

    def _load_or_build_index(self) -> np.ndarray:
        stat = self._stat()
        size = stat[0]
        idx, why = self._try_load_index(size)
        if idx is not None:
            why, damaged_rows, gap_report = self._check_rows(idx, size)
            if why is None:
                gap_report.end_of_good_data = size
                self.report, self.index_report.damaged_rows = gap_report, damaged_rows
                self._checked_stat = stat
                return idx
            log.warning("recording index %s lies (%s): rebuilding it", index_path(self.path), why)
        with self._lock:
            return self._rebuild(why)

    def _try_load_index(self, size: int) -> tuple[np.ndarray | None, str]:
        """(the index file's rows, "") when it claims to describe this file as it is now,
        else (None, why not)."""
        p = index_path(self.path)
        try:
            data = p.read_bytes()
        except OSError:
            return None, "no index file"
        if len(data) < 20 or data[:4] != INDEX_MAGIC:
            log.warning("recording index %s unreadable: rebuilding", p)
            return None, "the index file is unreadable"
        version = int.from_bytes(data[4:8], "little")
        file_size = int.from_bytes(data[8:16], "little")
        count = int.from_bytes(data[16:20], "little")
        if version != INDEX_VERSION or file_size != size or len(data) != 20 + count * INDEX_DTYPE.itemsize:
            log.info("recording index %s is stale or of another version: rebuilding", p)
            return None, f"the index file is stale (it describes {file_size} bytes, the file has {size})"
        idx = np.frombuffer(data, INDEX_DTYPE, count=count, offset=20).copy()
        problem = index_problem(idx, self._header_end, size)
        if problem:
            log.warning("recording index %s does not describe its file (%s): rebuilding", p, problem)
            return None, f"the index does not describe its file: {problem}"
        return idx, ""

    def _check_rows(self, idx: np.ndarray, size: int) -> tuple[str | None, list[int], ScanReport]:
        """Check ``idx`` (structurally sound) against the file's bytes: (why it lies or None,
        positions of vouched-for damaged records, the damage found between rows)."""
        fd, end_of_header = self._fd, self._header_end
        off = idx["offset"].astype(np.int64)
        end = off + idx["length"].astype(np.int64)
        prev_end = np.concatenate([[end_of_header], end[:-1]])
        n = len(idx)
        damaged_rows: list[int] = []
        if n:
            h = HEAD_DTYPE.itemsize
            buf = b"".join(os.pread(fd, h, int(o)) for o in off)
            if len(buf) != h * n:
                return "the file is shorter than its rows say", [], ScanReport()
            bad, why = _head_mismatch(idx, np.frombuffer(buf, HEAD_DTYPE))
            for i in np.nonzero(bad)[0]:
                if self._sound_record_at(int(off[i]), size):
                    return f"{why[i]}, and a sound record is there", [], ScanReport()
                after_ok = end[i] == size if i == n - 1 else (off[i + 1] == end[i] and not bad[i + 1])
                if prev_end[i] != off[i] or not after_ok:
                    return f"{why[i]}, and its neighbours do not vouch for it", [], ScanReport()
                damaged_rows.append(int(i))
        gaps = [(int(a), int(b)) for a, b in zip(prev_end, off) if b > a]
        last_end = int(end[-1]) if n else end_of_header
        if last_end < size:
            gaps.append((last_end, size))
        report = ScanReport()
        for a, b in gaps:
            found = ScanReport()
            scanned = [(o, kind) for o, _, kind, _ in _scan(fd, a, b, self.max_payload, found)]
            records = [o for o, kind in scanned if kind != KIND_AUDIO]  # (audio belongs between rows)
            if records:
                return (f"the index omits {len(records)} record(s) between bytes {a} and {b} "
                        f"(the first at offset {records[0]})"), [], ScanReport()
            report.damaged += found.damaged or ([] if scanned else [(a, f"{b - a} unreadable bytes")])
            if b == size:
                report.torn_tail_bytes = found.torn_tail_bytes
        return None, damaged_rows, report

    def _sound_record_at(self, offset: int, size: int) -> bool:
        """A record that parses and passes its CRC starts at ``offset``."""
        try:
            _, length, _ = parse_envelope_header(os.pread(self._fd, ENVELOPE_SIZE, offset), self.max_payload)
            if offset + ENVELOPE_SIZE + length > size:
                return False
            parse_record(os.pread(self._fd, ENVELOPE_SIZE + length, offset), self.max_payload)
            return True
        except RecordError:
            return False

    def _rebuild(self, reason: str, write: bool = True) -> np.ndarray:
        """Scan the file into a new index and put it in place (caller holds the lock)."""
        stat = self._stat()
        size = stat[0]
        report = ScanReport()
        rows = []
        for off, n, kind, rec in _scan(self._fd, 0, size, self.max_payload, report):
            if isinstance(rec, (FrameRecord, LadderRecord)):
                rows.append((rec.frame_index, 1 if rec.keyframe else 0, off, n))
        idx = np.array(rows, dtype=INDEX_DTYPE)
        if write and report.torn_tail_bytes == 0:
            try:
                write_index(self.path, idx, size)
            except OSError as e:  # a read-only folder: the in-memory index still works
                log.info("could not write the index for %s (%s); using it in memory", self.path, e)
        ir = self.index_report
        ir.source, ir.rebuilds, ir.damaged_rows = "scan", ir.rebuilds + 1, []
        ir.reasons = (ir.reasons + [reason])[-MAX_REASONS:]
        self.report, self.index, self._checked_stat = report, idx, stat
        ir.generation += 1  # last: a reader seeing the new generation sees the new index
        return idx

    def rebuild_index(self, write: bool = True) -> np.ndarray:
        """Rebuild the index from a scan of the file now (in place; also returned)."""
        with self._lock:
            return self._rebuild("rebuild requested", write)

    def _recheck(self, generation: int, problem: str) -> bool:
        """A record read disagreed with its row: True when the index changed since
        ``generation`` (read again), False when the record is damaged in a file whose
        index holds."""
        with self._lock:
            if self.index_report.generation != generation:
                return True  # another thread rebuilt it meanwhile
            stat = self._stat()
            if stat == self._checked_stat:
                return False  # these bytes were checked: a damaged record its neighbours vouch for
            why, damaged_rows, report = self._check_rows(self.index, stat[0])
            if why is None:
                report.end_of_good_data = stat[0]
                self.report, self.index_report.damaged_rows, self._checked_stat = report, damaged_rows, stat
                return False
            log.warning("recording %s changed and its index lies (%s; %s): rebuilding it", self.path, problem, why)
            self._rebuild(f"{problem}; {why}")
            return True

    # ---- access ---------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def read_at(self, offset: int, length: int) -> FrameRecord | LadderRecord:
        rec, _ = parse_record(os.pread(self._fd, length, offset), self.max_payload)
        if not isinstance(rec, (FrameRecord, LadderRecord)):
            raise RecordingError(f"{self.path}: offset {offset} holds a header, not a frame")
        return rec

    def raw_at(self, position: int) -> bytes:
        """The exact bytes of the i-th frame record (what a server sends), checked against
        its row (envelope, length, frame index, keyframe flag: a lying row rebuilds the index
        and ``position`` is read from the new one) but not verified (CRC, payload): see
        :func:`~viewer_py.format.records.verify_frame`. A positional read, so threads
        sharing this reader (per-viewer playback cursors) do not race on the file position.
        A position past the end (fewer frames after a rebuild) is a PositionOutOfRange."""
        for attempt in range(2):
            idx, generation = self.index, self.index_report.generation
            n = len(idx)
            p = position + n if -n <= position < 0 else position
            if not 0 <= p < n:
                raise PositionOutOfRange(f"{self.path}: no frame at position {position} ({n} frames)")
            row = idx[p]
            data = os.pread(self._fd, int(row["length"]), int(row["offset"]))
            problem = _head_problem(row, p, data)
            if problem is None or attempt or not self._recheck(generation, problem):
                return data
        return data

    def header_bytes(self) -> bytes:
        return self.header.to_bytes()

    def __getitem__(self, position: int) -> FrameRecord | LadderRecord:
        rec, _ = parse_record(self.raw_at(position), self.max_payload)
        if not isinstance(rec, (FrameRecord, LadderRecord)):
            raise RecordingError(f"{self.path}: position {position} holds a header, not a frame")
        return rec

    def __iter__(self) -> Iterator[FrameRecord | LadderRecord]:
        for i in range(len(self)):
            yield self[i]

    @property
    def frame_indices(self) -> np.ndarray:
        return self.index["frame_index"]

    @property
    def keyframe_positions(self) -> np.ndarray:
        return np.nonzero(self.index["flags"] & 1)[0]

    def _gap_before(self, position: int) -> tuple[int, int]:
        """The bytes between frame row ``position - 1`` (or the header) and row ``position``
        (``len(self)``: the bytes after the last row)."""
        idx = self.index
        a = self._header_end if position == 0 else int(idx[position - 1]["offset"]) + int(idx[position - 1]["length"])
        b = int(idx[position]["offset"]) if position < len(idx) else self._stat()[0]
        return a, max(a, b)

    @property
    def positions_after_gaps(self) -> np.ndarray:
        """Positions whose record follows damaged bytes that were skipped (a P-frame there
        lacks its reference: resume at a keyframe). Audio records between rows are no gap."""
        idx = self.index
        if len(idx) == 0:
            return np.zeros(0, np.int64)
        ends = np.concatenate([[self._header_end], idx["offset"][:-1].astype(np.int64) + idx["length"][:-1]])
        damaged = np.array(sorted(o for o, _ in self.report.damaged), np.int64)
        p = np.searchsorted(idx["offset"].astype(np.int64), damaged, side="right")  # the row after each
        inside = p < len(idx)
        p, damaged = p[inside], damaged[inside]
        p = p[ends[p] <= damaged]  # (in the gap before that row, not inside the row before it)
        return np.unique(p)

    def audio_before(self, position: int) -> list[bytes]:
        """The audio records (exact bytes, in file order) between frame row ``position - 1``
        and row ``position``: the sound a player sends with frame ``position``
        (``len(self)``: the audio after the last frame). Damaged bytes there are skipped
        (counted in the reader's report only by a scan). Empty for a recording without audio."""
        a, b = self._gap_before(position)
        if b - a < ENVELOPE_SIZE:
            return []
        out = []
        for off, n, kind, _ in _scan(self._fd, a, b, self.max_payload, ScanReport()):
            if kind == KIND_AUDIO:
                out.append(os.pread(self._fd, n, off))
        return out

    def iter_audio(self) -> Iterator[AudioRecord]:
        """Every audio record of the recording, in file order."""
        for p in range(len(self) + 1):
            for data in self.audio_before(p):
                rec, _ = parse_record(data, self.max_payload)
                yield rec

    def position_of(self, frame_index: int) -> int:
        hits = np.nonzero(self.index["frame_index"] == frame_index)[0]
        if len(hits) == 0:
            raise KeyError(f"{self.path}: no frame {frame_index}")
        return int(hits[0])

    def by_frame_index(self, frame_index: int) -> FrameRecord:
        return self[self.position_of(frame_index)]

    def keyframe_at_or_before(self, position: int) -> int:
        """File position of the keyframe a decoder must start from to show ``position``."""
        keys = self.keyframe_positions
        keys = keys[keys <= position]
        if len(keys) == 0:
            raise RecordingError(f"{self.path}: no keyframe at or before position {position}")
        return int(keys[-1])

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def index_problem(idx: np.ndarray, first_offset: int, file_size: int) -> str | None:
    """Why ``idx`` cannot be the index of a file of ``file_size`` bytes whose frame records
    start at ``first_offset`` (None when it can): rows must be in file order, inside the
    file, not overlapping, at least a frame record long, with known flags."""
    if len(idx) == 0:
        return None
    off = idx["offset"].astype(np.int64)
    ln = idx["length"].astype(np.int64)
    if int(off[0]) < first_offset:
        return f"row 0 points at offset {int(off[0])}, inside the stream header"
    if (ln < ENVELOPE_SIZE + FRAME_FIXED_SIZE).any():
        return "a row is shorter than a frame record"
    if (off + ln > file_size).any():
        return "a row points past the end of the file"
    if (off[1:] < off[:-1] + ln[:-1]).any():
        return "rows overlap or are out of order"
    if (idx["flags"] & ~np.uint32(1)).any():
        return "a row has unknown flags"
    return None


def write_index(path: str | os.PathLike, idx: np.ndarray, file_size: int) -> None:
    p = index_path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    head = INDEX_MAGIC + INDEX_VERSION.to_bytes(4, "little") + file_size.to_bytes(8, "little") + len(idx).to_bytes(4, "little")
    tmp.write_bytes(head + np.ascontiguousarray(idx, INDEX_DTYPE).tobytes())
    os.replace(tmp, p)  # atomic: a reader never sees half an index


class RecordingWriter:
    """Append frame records to a recording, crash-safely.

    A new file starts with ``header``. An existing file is reopened for appending: its
    torn tail (if any) is truncated and its header must equal ``header`` (if given)."""

    def __init__(self, path: str | os.PathLike, header: StreamHeader | None = None,
                 fsync_keyframes: bool = True, max_payload: int = DEFAULT_MAX_PAYLOAD):
        self.path = Path(path)
        self.fsync_keyframes = fsync_keyframes
        self._rows: list[tuple[int, int, int, int]] = []
        if self.path.exists() and self.path.stat().st_size > 0:
            with RecordingReader(self.path, max_payload) as r:
                r.index = r.rebuild_index(write=False)
                if header is not None and header.to_json() != r.header.to_json():
                    raise RecordingError(f"{self.path}: exists with a different stream header; choose another file")
                self.header = r.header
                self._rows = [tuple(int(v) for v in row) for row in r.index]
                end = r.report.end_of_good_data or (len(r.header.to_bytes()))
                torn = r.report.torn_tail_bytes
            self._f = open(self.path, "r+b")
            if torn:
                log.warning("%s: truncating a torn tail of %d bytes left by an interrupted write", self.path, torn)
                self._f.truncate(end)
            self._f.seek(0, os.SEEK_END)
        else:
            if header is None:
                raise RecordingError(f"{self.path}: a new recording needs a stream header")
            self.header = header
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
            self._f.write(header.to_bytes())
            self._f.flush()
            os.fsync(self._f.fileno())

    def append(self, record: FrameRecord | LadderRecord | AudioRecord | bytes) -> None:
        """Append one frame record, or a ladder record to a ladder stream's recording, or an
        audio record (object or its exact bytes). Audio goes where it comes: a player sends
        the audio written before frame ``p`` with frame ``p`` (:meth:`RecordingReader.audio_before`)."""
        if isinstance(record, (FrameRecord, LadderRecord, AudioRecord)):
            rec, data = record, record.to_bytes()
        else:
            data = bytes(record)
            rec, _ = parse_record(data)
            if not isinstance(rec, (FrameRecord, LadderRecord, AudioRecord)):
                raise RecordingError("only frame and audio records can be appended (the header is written once)")
        if isinstance(rec, AudioRecord):
            self._f.write(data)  # no index row: audio lies between the frame rows
            self._f.flush()
            return
        self._check_rungs(rec)
        fi, key = rec.frame_index, rec.keyframe
        off = self._f.tell()
        self._f.write(data)  # one write per record: a crash tears at most this one
        self._f.flush()
        if key and self.fsync_keyframes:
            os.fsync(self._f.fileno())
        self._rows.append((fi, 1 if key else 0, off, len(data)))

    def _check_rungs(self, rec: FrameRecord | LadderRecord) -> None:
        """A ladder stream's recording holds ladder records of its rungs, any other frame
        records (a reader plays a rung of every record, docs/FORMAT.md 5.3)."""
        if "ladder" not in (self.header.extra or {}):
            if isinstance(rec, LadderRecord):
                raise RecordingError(f"{self.path}: frame {rec.frame_index} is a ladder record but the stream "
                                     "header declares no extra.ladder")
            return
        try:
            n = len(rungs_of(self.header))
        except LadderError as e:
            raise RecordingError(f"{self.path}: the stream header's {e}") from None
        if not isinstance(rec, LadderRecord) or rec.n_rungs != n:
            got = f"{rec.n_rungs} rungs" if isinstance(rec, LadderRecord) else "a frame record"
            raise RecordingError(f"{self.path}: frame {rec.frame_index} carries {got}, the stream header's "
                                 f"ladder has {n} rungs")
        if rec.n_half != half_rungs(self.header):
            raise RecordingError(f"{self.path}: frame {rec.frame_index} carries {rec.n_half} half-resolution rungs, "
                                 f"the stream header's ladder declares {half_rungs(self.header)}")

    def __len__(self) -> int:
        return len(self._rows)

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self, sync: bool = True) -> None:
        """Flush, fsync (unless ``sync`` is False: the caller syncs, e.g. from another
        thread on a dup of :meth:`fileno`), and write the index."""
        if self._f.closed:
            return
        self._f.flush()
        if sync:
            os.fsync(self._f.fileno())
        size = self._f.tell()
        self._f.close()
        write_index(self.path, np.array(self._rows, dtype=INDEX_DTYPE), size)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
