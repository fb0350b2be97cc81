"""AV1 encoding through the ``ffmpeg`` command-line tool (libaom-av1), one subprocess per GOP.

Why a subprocess: the PyAV wheel's FFmpeg has only SVT-AV1 (4:2:0, no lossless); Debian's
``ffmpeg`` (``apt-get install ffmpeg``, scripts/install.sh) is built with libaom, which does
4:4:4 and lossless. Raw planes go to ffmpeg's stdin, IVF comes back on its stdout
(``-flush_packets 1``: each frame is written as soon as it is encoded, and its size is in
the 12-byte IVF frame header); the IVF framing is stripped, so records carry plain AV1
temporal units in the low-overhead OBU format (temporal delimiter, sequence header at
keyframes, one frame OBU), as WebCodecs' ``av01`` and FFmpeg's ``obu`` demuxer expect.

Latency: libaom with ``lag-in-frames 0`` (one-pass "good" usage, see Backend.options for
why not "realtime") emits every frame's temporal unit before it reads the next frame
(checked: :meth:`AV1PlaneEncoder.receive` waits for exactly one unit per frame sent and
there is nothing left when a process is closed; tests/test_codec_av1.py).

Keyframes: ffmpeg cannot be told over a pipe that one frame must be a keyframe, so every
keyframe starts a fresh ffmpeg process (each GOP is an independent coded video sequence
whose first frame is a key frame with a sequence header); the encoder's own keyframe
interval is disabled and ffmpeg never forces one (in "good" usage, libaom 3.6 answers a
forced keyframe with two consecutive key frames). A standby process is started one GOP
ahead, so the process start-up (about 65 ms CPU, 0.15-0.2 s wall) is not paid at the
keyframe; what is paid is libaom's initialisation for the frame size, within the 0.3-0.45 s
of CPU that a fresh process takes for one blank keyframe of the default profile's canvases
(2 vCPUs). Keyframe flags are read from the bitstream (frame_type of the frame header), not
assumed, so StreamEncoder's check that both streams have keyframes exactly where it forced
them holds on what was really coded.
"""
from __future__ import annotations

import collections
import functools
import logging
import os
import queue
import shutil
import struct
import subprocess
import threading
import weakref
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

ENCODER = "libaom-av1"
INSTALL_HINT = "apt-get install ffmpeg (Debian's ffmpeg is built with libaom; scripts/install.sh installs it)"
FFMPEG_ENV = "TELE360_FFMPEG"  # path of the ffmpeg executable to use (default: ffmpeg on PATH)
RECEIVE_TIMEOUT_S = 300.0  # no unit within this long after a frame was sent: ffmpeg is stuck

# OBU types (AV1 spec 6.2.2)
OBU_SEQUENCE_HEADER, OBU_TEMPORAL_DELIMITER, OBU_FRAME_HEADER = 1, 2, 3
OBU_TILE_GROUP, OBU_METADATA, OBU_FRAME, OBU_REDUNDANT_FRAME_HEADER, OBU_PADDING = 4, 5, 6, 7, 15
KEY_FRAME = 0
TEMPORAL_DELIMITER = b"\x12\x00"  # header: type 2, has_size_field; size 0

IVF_HEADER_SIZE = 32
IVF_FRAME_HEADER = struct.Struct("<IQ")  # frame size, pts


class AV1FormatError(ValueError):
    """Bytes that are not a well-formed AV1 temporal unit (low-overhead OBU format)."""


# ---- OBU parsing ------------------------------------------------------------------------

def _leb128(data: bytes, pos: int) -> tuple[int, int]:
    value = 0
    for i in range(8):
        if pos >= len(data):
            raise AV1FormatError("truncated leb128")
        b = data[pos]
        pos += 1
        value |= (b & 0x7F) << (7 * i)
        if not b & 0x80:
            return value, pos
    raise AV1FormatError("leb128 longer than 8 bytes")


def split_obus(data: bytes) -> list[tuple[int, memoryview]]:
    """(obu_type, payload) for each OBU of a low-overhead-format temporal unit (payloads are
    views into ``data``, not copies)."""
    out, pos, view = [], 0, memoryview(data)
    while pos < len(data):
        h = data[pos]
        if h & 0x80:
            raise AV1FormatError(f"OBU forbidden bit set at byte {pos}")
        obu_type, has_ext, has_size = (h >> 3) & 0xF, (h >> 2) & 1, (h >> 1) & 1
        pos += 1 + has_ext
        if not has_size:
            raise AV1FormatError("OBU without a size field (not the low-overhead format)")
        size, pos = _leb128(data, pos)
        if pos + size > len(data):
            raise AV1FormatError(f"OBU of {size} bytes overruns the {len(data)}-byte unit")
        out.append((obu_type, view[pos:pos + size]))
        pos += size
    return out


class _Bits:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def f(self, n: int) -> int:
        v = 0
        for _ in range(n):
            byte = self.pos >> 3
            if byte >= len(self.data):
                raise AV1FormatError("sequence header truncated")
            v = (v << 1) | ((self.data[byte] >> (7 - (self.pos & 7))) & 1)
            self.pos += 1
        return v

    def uvlc(self) -> int:
        zeros = 0
        while not self.f(1):
            zeros += 1
            if zeros >= 32:
                return (1 << 32) - 1
        return self.f(zeros) + (1 << zeros) - 1


def parse_sequence_header(payload: bytes) -> dict:
    """The fields of a sequence header OBU that the codec string and the decoders care
    about: profile, level/tier of operating point 0, bit depth, monochrome, subsampling,
    maximum frame size (AV1 spec 5.5)."""
    b = _Bits(payload)
    profile, still, reduced = b.f(3), b.f(1), b.f(1)
    decoder_model = initial_delay = 0
    buffer_delay_len = 0
    if reduced:
        level, tier = b.f(5), 0
    else:
        if b.f(1):  # timing_info_present_flag
            b.f(32), b.f(32)
            if b.f(1):
                b.uvlc()
            decoder_model = b.f(1)
            if decoder_model:
                buffer_delay_len = b.f(5) + 1
                b.f(32), b.f(5), b.f(5)
        initial_delay = b.f(1)
        level = tier = None
        for i in range(b.f(5) + 1):
            b.f(12)
            lv = b.f(5)
            tr = b.f(1) if lv > 7 else 0
            if decoder_model and b.f(1):
                b.f(buffer_delay_len), b.f(buffer_delay_len), b.f(1)
            if initial_delay and b.f(1):
                b.f(4)
            if i == 0:
                level, tier = lv, tr
    wbits, hbits = b.f(4) + 1, b.f(4) + 1
    max_w, max_h = b.f(wbits) + 1, b.f(hbits) + 1
    if not reduced and b.f(1):  # frame_id_numbers_present_flag
        b.f(4), b.f(3)
    b.f(1), b.f(1), b.f(1)  # 128x128 superblock, filter intra, intra edge filter
    if not reduced:
        b.f(1), b.f(1), b.f(1), b.f(1)  # interintra, masked compound, warped motion, dual filter
        order_hint = b.f(1)
        if order_hint:
            b.f(1), b.f(1)  # jnt comp, ref frame mvs
        force_sct = 2 if b.f(1) else b.f(1)
        if force_sct > 0 and not b.f(1):
            b.f(1)
        if order_hint:
            b.f(3)
    b.f(1), b.f(1), b.f(1)  # superres, cdef, restoration
    high = b.f(1)
    bit_depth = (12 if b.f(1) else 10) if profile == 2 and high else (10 if high else 8)
    mono = 0 if profile == 1 else b.f(1)
    cp = tc = mc = 2
    if b.f(1):  # color_description_present_flag
        cp, tc, mc = b.f(8), b.f(8), b.f(8)
    if mono:
        ss = (1, 1)
    elif cp == 1 and tc == 13 and mc == 0:
        ss = (0, 0)
    else:
        b.f(1)  # color_range
        if profile == 0:
            ss = (1, 1)
        elif profile == 1:
            ss = (0, 0)
        elif bit_depth == 12:
            sx = b.f(1)
            ss = (sx, b.f(1) if sx else 0)
        else:
            ss = (1, 0)
    return {"profile": profile, "still_picture": still, "reduced_still_picture_header": reduced,
            "level": level, "tier": tier, "bit_depth": bit_depth, "mono_chrome": mono,
            "subsampling": ss, "max_width": max_w, "max_height": max_h}


@dataclass(frozen=True)
class UnitInfo:
    keyframe: bool  # its frame is a shown KEY_FRAME (a random access point)
    sequence_header: dict | None  # parsed sequence header OBU, if the unit has one
    frames: int  # frame headers (OBU_FRAME / OBU_FRAME_HEADER) in the unit
    shown: int  # of which shown (show_frame or show_existing_frame)


def unit_info(data: bytes) -> UnitInfo:
    """What one temporal unit holds: frame types from the first bits of each frame header
    (show_existing_frame f(1), frame_type f(2), show_frame f(1); spec 5.9.2)."""
    seq = None
    frames = shown = 0
    key = False
    for obu_type, payload in split_obus(data):
        if obu_type == OBU_SEQUENCE_HEADER:
            seq = parse_sequence_header(payload)
        elif obu_type in (OBU_FRAME, OBU_FRAME_HEADER):
            if not payload:
                raise AV1FormatError("empty frame header")
            frames += 1
            h = payload[0]
            if seq is not None and seq["reduced_still_picture_header"]:
                shown += 1
                key = True
            elif h & 0x80:  # show_existing_frame
                shown += 1
            else:
                frame_type, show = (h >> 5) & 3, (h >> 4) & 1
                shown += show
                key = key or (frame_type == KEY_FRAME and bool(show))
    return UnitInfo(key, seq, frames, shown)


# ---- codec strings ----------------------------------------------------------------------

# (seq_level_idx, MaxPicSize, MaxHSize, MaxVSize, MaxDisplayRate, MaxDecodeRate), AV1 Annex A
LEVELS = (
    (0, 147456, 2048, 1152, 4423680, 5529600), (1, 278784, 2816, 1584, 8363520, 10454400),
    (4, 665856, 4352, 2448, 19975680, 24969600), (5, 1065024, 5504, 3096, 31950720, 39938400),
    (8, 2359296, 6144, 3456, 70778880, 77856768), (9, 2359296, 6144, 3456, 141557760, 155713536),
    (12, 8912896, 8192, 4352, 267386880, 273715200), (13, 8912896, 8192, 4352, 534773760, 547430400),
    (14, 8912896, 8192, 4352, 1069547520, 1094860800), (15, 8912896, 8192, 4352, 1069547520, 1176502272),
    (16, 35651584, 16384, 8704, 1069547520, 1176502272), (17, 35651584, 16384, 8704, 2139095040, 2189721600),
    (18, 35651584, 16384, 8704, 4278190080, 4379443200), (19, 35651584, 16384, 8704, 4278190080, 4706009088),
)


def level_for(width: int, height: int, fps: float) -> int:
    """The smallest AV1 level (seq_level_idx) whose picture size and sample rate limits
    hold a width x height stream at fps; 31 ("maximum parameters") beyond level 6.3."""
    for idx, pic, hs, vs, display, decode in LEVELS:
        rate = width * height * fps
        if width * height <= pic and width <= hs and height <= vs and rate <= display and rate <= decode:
            return idx
    return 31


def codec_string(profile: int, width: int, height: int, fps: float) -> str:
    """WebCodecs/ISO-BMFF ``av01.P.LLT.DD``: profile, level + main tier, 8-bit."""
    return f"av01.{profile}.{level_for(width, height, fps):02d}M.08"


# ---- ffmpeg discovery -------------------------------------------------------------------

def _ffmpeg_path() -> str | None:
    name = os.environ.get(FFMPEG_ENV) or "ffmpeg"
    return shutil.which(name)


@functools.lru_cache(maxsize=None)
def _has_libaom(path: str) -> bool:
    try:
        res = subprocess.run([path, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        log.debug("%s -encoders failed: %s", path, e)
        return False
    return any(line.split()[1:2] == [ENCODER] for line in res.stdout.splitlines() if line.strip())


def find_ffmpeg() -> str | None:
    """Path of an ffmpeg executable with the libaom-av1 encoder, or None."""
    path = _ffmpeg_path()
    return path if path and _has_libaom(path) else None


def unavailable_reason() -> str | None:
    """None when AV1 encoding is possible here, else why not (with the fix)."""
    path = _ffmpeg_path()
    if path is None:
        where = f"{FFMPEG_ENV}={os.environ[FFMPEG_ENV]} is not an executable" if os.environ.get(FFMPEG_ENV) \
            else "there is no ffmpeg on PATH"
        return f"AV1 encoding runs the ffmpeg command-line tool with libaom-av1, and {where}: {INSTALL_HINT}"
    if not _has_libaom(path):
        return (f"AV1 encoding needs the libaom-av1 encoder (4:4:4 and lossless), which {path} does not have: "
                f"{INSTALL_HINT}, or point {FFMPEG_ENV} at an ffmpeg built with --enable-libaom")
    return None


# ---- the encoder ------------------------------------------------------------------------

@dataclass
class AV1Unit:
    """One encoded frame, with the attributes StreamEncoder reads from a PyAV packet."""

    data: bytes
    pts: int
    is_keyframe: bool

    def __bytes__(self) -> bytes:
        return self.data


def ffmpeg_command(ffmpeg: str, pix_fmt: str, width: int, height: int, fps: float, options: dict,
                   threads: int = 0) -> list[str]:
    """Raw frames on stdin -> libaom-av1 -> IVF on stdout, nothing buffered on the way."""
    cmd = [ffmpeg, "-hide_banner", "-nostdin", "-nostats", "-loglevel", "error",
           # the input needs no probing: rawvideo with a given size and format, read as it comes
           "-probesize", "32", "-analyzeduration", "0", "-fpsprobesize", "0",
           "-f", "rawvideo", "-pix_fmt", pix_fmt, "-s", f"{width}x{height}", "-framerate", f"{fps:g}",
           "-i", "pipe:0",
           "-map", "0:v", "-fps_mode", "passthrough", "-c:v", ENCODER, "-pix_fmt", pix_fmt,
           "-threads", str(threads)]
    for k, v in options.items():
        cmd += [f"-{k}", str(v)]
    return cmd + ["-flush_packets", "1", "-f", "ivf", "pipe:1"]


class _Process:
    """One ffmpeg encoding one GOP: a reader thread turns its IVF output into frames."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.units: queue.Queue = queue.Queue()
        self.stderr: collections.deque = collections.deque(maxlen=20)
        self.sent = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._errors = threading.Thread(target=self._read_stderr, daemon=True)
        self._reader.start()
        self._errors.start()

    def _read(self) -> None:
        out = self.proc.stdout
        try:
            head = out.read(IVF_HEADER_SIZE)
            if head:
                if len(head) < IVF_HEADER_SIZE or head[:4] != b"DKIF" or head[8:12] != b"AV01":
                    raise AV1FormatError(f"ffmpeg's output is not AV1 IVF: {head[:12]!r}")
                while True:
                    fh = out.read(IVF_FRAME_HEADER.size)
                    if not fh:
                        break
                    if len(fh) < IVF_FRAME_HEADER.size:
                        raise AV1FormatError("ffmpeg's IVF output ends inside a frame header")
                    size, pts = IVF_FRAME_HEADER.unpack(fh)
                    data = out.read(size)
                    if len(data) < size:
                        raise AV1FormatError("ffmpeg's IVF output ends inside a frame")
                    self.units.put((pts, data))
        except Exception as e:  # noqa: BLE001 - handed to the encoding thread
            self.units.put(e)
        self.units.put(None)  # end of output

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line.decode("utf-8", "replace").rstrip())

    def describe(self) -> str:
        rc = self.proc.poll()
        msg = "; ".join(self.stderr) or "no message"
        return f"ffmpeg ({'running' if rc is None else f'exit status {rc}'}): {msg}"

    def write(self, raw) -> None:
        try:
            self.proc.stdin.write(raw)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as e:
            self._errors.join(timeout=5)
            raise RuntimeError(f"AV1 encoder process died: {self.describe()}") from e
        self.sent += 1

    def get(self, timeout: float):
        """The next (ivf pts, unit) or None at end of output."""
        try:
            item = self.units.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError(f"AV1 encoder gave no output within {timeout:.0f} s of a frame: {self.describe()}") from None
        if isinstance(item, Exception):
            self.units.put(item)  # every later call fails the same way
            raise RuntimeError(f"AV1 encoder output unreadable: {item}; {self.describe()}") from item
        if item is None:
            self.units.put(None)  # stays at the end
            self._errors.join(timeout=5)
        return item

    def finish(self, timeout: float) -> list:
        """Close the input; return what was still to come out (nothing, at zero latency)."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        rest = []
        while (item := self.get(timeout)) is not None:
            rest.append(item)
        rc = self.proc.wait(timeout=timeout)
        if rc != 0 and self.sent:
            raise RuntimeError(f"AV1 encoder failed: {self.describe()}")
        return rest

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _kill_all(procs: list) -> None:
    for p in list(procs):
        p.kill()
    procs.clear()


class AV1PlaneEncoder:
    """One AV1 stream (same interface as encoder.PlaneEncoder, plus send/receive so that
    StreamEncoder can run the MSB and LSB processes in parallel).

    ``canvas``: (H, W) luma (chroma planes of a yuv420p/yuv444p carrier are filled with 128)
    or (H, W, 3) channels as the three planes of yuv444p."""

    def __init__(self, backend, pix_fmt: str, width: int, height: int, fps: float,
                 lossless: bool, qp: int, threads: int = 0, settings: dict | None = None,
                 timeout: float = RECEIVE_TIMEOUT_S):
        ffmpeg = find_ffmpeg()
        if ffmpeg is None:
            raise RuntimeError(unavailable_reason())
        self.pix_fmt, self.width, self.height = pix_fmt, width, height
        self.timeout = timeout
        self.cmd = ffmpeg_command(ffmpeg, pix_fmt, width, height, fps, backend.options(lossless, qp, fps, **(settings or {})), threads)
        self._planes = {"gray": 1, "yuv420p": 3, "yuv444p": 3}[pix_fmt]
        n = width * height
        self._frame_bytes = n if pix_fmt == "gray" else (n + n // 2 if pix_fmt == "yuv420p" else 3 * n)
        self._current: _Process | None = None
        self._standby: _Process | None = None
        self._waiting: list[int] = []  # pts of frames sent to the current process, not yet out
        self._ready: list[AV1Unit] = []  # units read (e.g. while closing a process), not yet returned
        self.processes = 0  # GOPs started (tests and benchmarks)
        self._live: list[_Process] = []  # started and not yet finished: ended when garbage collected
        self._finalizer = weakref.finalize(self, _kill_all, self._live)

    def _spawn(self) -> _Process:
        proc = _Process(self.cmd)
        self._live.append(proc)
        return proc

    def _raw(self, canvas: np.ndarray) -> np.ndarray:
        h, w = self.height, self.width
        buf = np.empty(self._frame_bytes, np.uint8)
        if canvas.ndim == 2:
            if canvas.shape != (h, w):
                raise ValueError(f"canvas is {canvas.shape}, the stream is {h}x{w}")
            buf[: h * w].reshape(h, w)[:] = canvas
            buf[h * w:] = 128  # neutral chroma: codes to almost nothing
        else:
            if canvas.shape != (h, w, 3) or self._planes != 3 or self.pix_fmt != "yuv444p":
                raise ValueError(f"canvas is {canvas.shape}, the {self.pix_fmt} stream takes {h}x{w}x3 only as yuv444p")
            buf.reshape(3, h, w)[:] = canvas.transpose(2, 0, 1)
        return buf

    def _new_gop(self) -> _Process:
        """Switch to the standby process (the new GOP); returns the previous one, to be
        finished once the keyframe is on its way (its shutdown then overlaps the encoding)."""
        old = self._current
        self._current = self._standby or self._spawn()
        self._standby = None
        self.processes += 1
        return old

    def _finish(self, proc: _Process | None, waiting: list[int]) -> None:
        """Close ``proc``; every frame sent to it must have its unit (zero latency)."""
        if proc is None:
            return
        try:
            rest = proc.finish(self.timeout)
        finally:
            proc.kill()
            self._live.remove(proc)
        if len(rest) != len(waiting):
            raise RuntimeError(f"AV1 encoder produced {len(rest)} unit(s) for the {len(waiting)} frame(s) "
                               f"still expected: {proc.describe()}")
        self._ready += [self._unit(data, pts) for pts, (_, data) in zip(waiting, rest)]

    @staticmethod
    def _unit(data: bytes, pts: int) -> AV1Unit:
        info = unit_info(data)
        if info.frames != 1 or info.shown != 1:
            raise RuntimeError(f"AV1 unit for pts {pts} holds {info.frames} frames, {info.shown} shown "
                               f"(hidden/alt-ref frames must be off)")
        if not data.startswith(TEMPORAL_DELIMITER):
            data = TEMPORAL_DELIMITER + data
        if info.keyframe and info.sequence_header is None:
            raise RuntimeError(f"AV1 keyframe at pts {pts} has no sequence header")
        return AV1Unit(data, pts, info.keyframe)

    def send(self, canvas: np.ndarray, pts: int, keyframe: bool) -> None:
        """Hand one frame to ffmpeg; its unit comes from :meth:`receive`."""
        raw = self._raw(canvas)
        if not keyframe:
            if self._current is None:
                raise RuntimeError("the first frame of an AV1 stream must be a keyframe")
            self._current.write(memoryview(raw))
            self._waiting.append(pts)
            return
        old, old_waiting = self._new_gop(), self._waiting
        self._waiting = []
        self._current.write(memoryview(raw))
        self._waiting.append(pts)
        self._finish(old, old_waiting)
        # the next GOP's process starts now, so its start-up is not paid at the next keyframe
        self._standby = self._spawn()

    def receive(self) -> list[AV1Unit]:
        """The units of every frame sent so far (waits for them: the encoder has no delay)."""
        out, self._ready = self._ready, []
        proc = self._current
        while self._waiting:
            item = proc.get(self.timeout)
            if item is None:
                raise RuntimeError(f"AV1 encoder stopped before frame pts {self._waiting[0]}: {proc.describe()}")
            out.append(self._unit(item[1], self._waiting.pop(0)))
        return out

    def encode(self, canvas: np.ndarray, pts: int, keyframe: bool) -> list[AV1Unit]:
        self.send(canvas, pts, keyframe)
        return self.receive()

    def flush(self) -> list[AV1Unit]:
        """End the stream: close the processes; returns units not yet returned."""
        self._finish(self._current, self._waiting)
        self._current, self._waiting = None, []
        self.close()
        out, self._ready = self._ready, []
        return out

    def close(self) -> None:
        """Stop every process now (what was not flushed is lost)."""
        _kill_all(self._live)
        self._current = self._standby = None
        self._waiting = []
