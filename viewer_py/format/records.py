"""Stream header and frame records: one byte format for WebSocket, WebRTC and files.

Mirrors web/transport/records.js (the browser's parser); docs/FORMAT.md section 5 is the
specification and tests/test_records.py + the browser parity test check both parsers.

Every record is an envelope (little-endian)::

    offset size
    0      4    magic b"T360"
    4      1    kind: 0x48 'H' stream header, 0x46 'F' frame, 0x44 'D' decoded frame,
                0x4C 'L' ladder frame, 0x41 'A' audio packet (docs/FORMAT.md 5.4)
    5      1    format version (1)
    6      2    reserved, 0
    8      4    payload length in bytes
    12     4    CRC-32 (zlib/IEEE) of the payload
    16     ...  payload

Header payload: UTF-8 JSON (see StreamHeader). Frame payload::

    0   u32  frame index
    4   u32  flags (bit 0: keyframe)
    8   f64  capture timestamp, seconds
    16  u16  number of views N
    18  u16  reserved, 0
    20  f32 x8  ranges: pos_min xyz, pos_max xyz, log_scale_min, log_scale_max
    52  f32 x 9N cameras (per view: quat wxyz cam->world, centre xyz, fov x, fov y)
    ..  u32  MSB access-unit length, u32 LSB access-unit length
    ..  MSB access unit, LSB access unit
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np

from .quantize import Ranges

MAGIC = b"T360"
FORMAT_VERSION = 1
KIND_HEADER = 0x48
KIND_FRAME = 0x46
KIND_DECODED = 0x44  # server-side decoded frame (docs/FORMAT.md section 5.1)
KIND_LADDER = 0x4C  # one frame of every rung of a bitrate ladder: MSB once (docs/FORMAT.md section 5.3)
KIND_AUDIO = 0x41  # one Opus packet on the frames' capture clock (docs/FORMAT.md section 5.4)
FRAME_KINDS = (KIND_FRAME, KIND_DECODED, KIND_LADDER)
RECORD_KINDS = (KIND_HEADER, *FRAME_KINDS, KIND_AUDIO)
MAX_RUNGS = 8
ENVELOPE = struct.Struct("<4sBBHII")
ENVELOPE_SIZE = ENVELOPE.size  # 16
FRAME_FIXED = struct.Struct("<IIdHH8f")
FRAME_FIXED_SIZE = FRAME_FIXED.size  # 52
CAMERA_SIZE = 36  # one camera row: 9 float32
FLAG_KEYFRAME = 1
# Paper profile: a lossless MSB keyframe of 6144 x 3072 is a few MB; 64 MiB leaves room
# while refusing absurd lengths before allocating anything.
DEFAULT_MAX_PAYLOAD = 64 * 1024 * 1024
MAX_VIEWS = 64


class RecordError(ValueError):
    """Base class: a record could not be read. Subclasses say why."""


class TruncatedRecord(RecordError):
    """The bytes end before the record does (a torn tail or a short read)."""


class CorruptRecord(RecordError):
    """Bad magic or checksum mismatch: the bytes are not the record they claim to be."""


class UnsupportedVersion(RecordError):
    """The record was written by a format version this reader does not know."""


class RecordTooLarge(RecordError):
    """The declared payload length exceeds the configured limit."""


class MalformedRecord(RecordError):
    """The envelope is sound but the payload does not parse (bad JSON, wrong lengths...)."""


MAX_GOP = 1000  # frames between keyframes (33 s at 30 fps)
MAX_HEADER_PAYLOAD = 64 * 1024  # a header is a few hundred bytes of JSON
MAX_JSON_DEPTH = 16  # nesting of objects/arrays in a header (inside "extra", say)

# One row per header field: (kind, *limits). web/transport/records.js holds the same table
# (HEADER_FIELDS); a new field is one line in each. Kinds: "int" lo hi, "num" lo hi,
# "enum" choices, "str" max length, "bool", "strmap" max entries max value length, "object".
HEADER_REQUIRED = ("codec", "views", "tile_width", "tile_height", "fps")
HEADER_FIELDS: dict[str, tuple] = {
    "codec": ("enum", ("hevc", "vp9", "av1")),
    "views": ("int", 1, MAX_VIEWS),
    "tile_width": ("int", 1, 4096),
    "tile_height": ("int", 1, 4096),
    "fps": ("num", 0.1, 240),
    "gop": ("int", 1, MAX_GOP),
    "fold": ("bool",),
    "range_mode": ("enum", ("keyframe", "frame")),
    "lsb_qp": ("int", 0, 63),
    "encoder": ("str", 64),
    "msb_pix_fmt": ("str", 32),
    "lsb_pix_fmt": ("str", 32),
    "codec_strings": ("strmap", 16, 128),
    "profile": ("str", 64),
    "extra": ("object",),
}


def check_field(name: str, v, spec: tuple):
    """``v`` checked against one HEADER_FIELDS row; returns it (JSON 4.0 becomes 4, as in
    the browser, where they are the same number). Raises MalformedRecord."""
    kind = spec[0]

    def bad(what: str):
        shown = repr(v)
        raise MalformedRecord(f"stream header: {name} must be {what}, got {shown[:60] + '...' if len(shown) > 60 else shown}")

    is_num = isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind == "int":
        if is_num and isinstance(v, float) and v.is_integer():
            v = int(v)
        if not is_num or not isinstance(v, int) or not spec[1] <= v <= spec[2]:
            bad(f"an integer in {spec[1]}..{spec[2]}")
    elif kind == "num":
        if not is_num or not spec[1] <= v <= spec[2]:
            bad(f"a number in [{spec[1]}, {spec[2]}]")
    elif kind == "enum":
        if v not in spec[1] or not isinstance(v, str):
            bad("one of " + ", ".join(spec[1]))
    elif kind == "str":
        if not isinstance(v, str) or len(v) > spec[1]:
            bad(f"a string of at most {spec[1]} characters")
    elif kind == "bool":
        if not isinstance(v, bool):
            bad("true or false")
    elif kind == "strmap":
        if (not isinstance(v, dict) or len(v) > spec[1]
                or not all(isinstance(k, str) and isinstance(x, str) and len(k) <= spec[2] and len(x) <= spec[2]
                           for k, x in v.items())):
            bad(f"an object of at most {spec[1]} string values of at most {spec[2]} characters")
    elif kind == "object":
        if not isinstance(v, dict):
            bad("a JSON object")
    return v


def _check_json_shape(v, depth: int = 0) -> None:
    """Nesting and numbers the browser reads alike: depth <= MAX_JSON_DEPTH, and every number
    a finite double (JSON.parse turns 1e999 into Infinity; Python would make a huge int)."""
    if depth > MAX_JSON_DEPTH:
        raise MalformedRecord(f"stream header: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    if isinstance(v, dict):
        for x in v.values():
            _check_json_shape(x, depth + 1)
    elif isinstance(v, list):
        for x in v:
            _check_json_shape(x, depth + 1)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            ok = math.isfinite(float(v))
        except OverflowError:
            ok = False
        if not ok:
            raise MalformedRecord("stream header: a number is not a finite double")


def parse_header_json(payload: bytes) -> "StreamHeader":
    """A header record's payload (UTF-8 JSON) -> StreamHeader. Raises RecordError only."""
    if len(payload) > MAX_HEADER_PAYLOAD:
        raise MalformedRecord(f"stream header of {len(payload)} bytes exceeds {MAX_HEADER_PAYLOAD} bytes")
    try:
        d = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MalformedRecord(f"stream header is not valid UTF-8 JSON: {e}") from e
    except RecursionError as e:
        raise MalformedRecord(f"stream header: JSON nested deeper than {MAX_JSON_DEPTH} levels") from e
    except ValueError as e:  # an integer of thousands of digits (Python's int limit)
        raise MalformedRecord("stream header: a number is not a finite double") from e
    _check_json_shape(d)
    return StreamHeader.from_json(d)


@dataclass
class StreamHeader:
    """Everything a viewer needs before the first frame. Repeated where viewers may join."""

    codec: str  # "hevc" | "vp9" | "av1"
    views: int
    tile_width: int
    tile_height: int
    fps: float
    gop: int = 30
    fold: bool = True
    range_mode: str = "keyframe"  # "keyframe" | "frame"
    lsb_qp: int = 28
    encoder: str = ""  # e.g. "libx265", "hevc_nvenc", "libvpx-vp9"
    msb_pix_fmt: str = "gray"
    lsb_pix_fmt: str = "yuv444p"
    codec_strings: dict = field(default_factory=dict)  # WebCodecs strings {"msb": ..., "lsb": ...}
    profile: str = ""
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        d["format"] = "tele360"
        return d

    @classmethod
    def from_json(cls, d: dict) -> "StreamHeader":
        if not isinstance(d, dict) or d.get("format") != "tele360":
            raise MalformedRecord("stream header: not a tele360 header (missing 'format': 'tele360')")
        missing = [k for k in HEADER_REQUIRED if k not in d]
        if missing:
            raise MalformedRecord(f"stream header: missing required key {missing[0]!r}")
        h = cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})
        h.check()
        return h

    def check(self) -> None:
        """Every field against HEADER_FIELDS (type and range); the same table as
        web/transport/records.js. Raises MalformedRecord / UnsupportedVersion."""
        v = self.format_version
        if isinstance(v, float) and v.is_integer():
            v = self.format_version = int(v)
        if not isinstance(v, int) or isinstance(v, bool):
            raise MalformedRecord(f"stream header: format_version must be an integer, got {v!r}")
        if v != FORMAT_VERSION:
            raise UnsupportedVersion(f"stream header: format version {v}, this reader knows {FORMAT_VERSION}")
        for name, spec in HEADER_FIELDS.items():
            setattr(self, name, check_field(name, getattr(self, name), spec))

    def to_bytes(self) -> bytes:
        return envelope(KIND_HEADER, json.dumps(self.to_json(), separators=(",", ":")).encode())


@dataclass
class FrameRecord:
    frame_index: int
    timestamp: float
    keyframe: bool
    ranges: Ranges
    cameras: np.ndarray  # float32 (N,9)
    msb: bytes
    lsb: bytes

    @property
    def n_views(self) -> int:
        return int(self.cameras.shape[0])

    def to_bytes(self) -> bytes:
        cams = np.ascontiguousarray(self.cameras, dtype="<f4")
        if cams.ndim != 2 or cams.shape[1] != 9:
            raise ValueError(f"cameras must be (N,9), got {cams.shape}")
        fixed = FRAME_FIXED.pack(
            self.frame_index, FLAG_KEYFRAME if self.keyframe else 0, float(self.timestamp),
            cams.shape[0], 0, *self.ranges.as_array().tolist(),
        )
        payload = b"".join([fixed, cams.tobytes(), struct.pack("<II", len(self.msb), len(self.lsb)), self.msb, self.lsb])
        return envelope(KIND_FRAME, payload)


DECODED_PLANES = 17  # MSB X,Y,Z + LSB rows 0..4 x channels 0..2, minus the padding channel
DECODED_SUB = struct.Struct("<III")  # valid count M, compression (0 none, 1 zlib), body length
MAX_DECODED_BODY = 512 * 1024 * 1024


@dataclass
class DecodedRecord:
    """A frame decoded by the server, for viewers without a decoder for the codec.

    Body (zlib-compressed when ``compression == 1``): the mask as a bitset of N*H*W bits
    (view-major, row-major, least significant bit first), then 17 planes of M bytes each,
    one byte per valid Gaussian in compaction order: MSB X, MSB Y, MSB Z, then LSB
    (row 0 ch 0, row 0 ch 1, row 0 ch 2, row 1 ch 0, ..., row 4 ch 0, row 4 ch 1).
    These are the decoded canvas bytes themselves (still folded), so the browser's
    reassembly reads them with unchanged meaning."""

    frame_index: int
    timestamp: float
    keyframe: bool
    ranges: Ranges
    cameras: np.ndarray
    count: int
    mask_bits: bytes
    planes: bytes  # 17 * count bytes

    @property
    def n_views(self) -> int:
        return int(self.cameras.shape[0])

    def to_bytes(self, compress: bool = True, level: int = 1) -> bytes:
        cams = np.ascontiguousarray(self.cameras, dtype="<f4")
        fixed = FRAME_FIXED.pack(self.frame_index, FLAG_KEYFRAME if self.keyframe else 0, float(self.timestamp),
                                 cams.shape[0], 0, *self.ranges.as_array().tolist())
        body = self.mask_bits + self.planes
        if compress:
            body = zlib.compress(body, level)
        sub = DECODED_SUB.pack(self.count, 1 if compress else 0, len(body))
        return envelope(KIND_DECODED, b"".join([fixed, cams.tobytes(), sub, body]))

    def plane_array(self) -> np.ndarray:
        """(17, M) uint8 view of the planes."""
        return np.frombuffer(self.planes, np.uint8).reshape(DECODED_PLANES, self.count)

    def mask(self, views: int, height: int, width: int) -> np.ndarray:
        """The (views, height, width) mask. Raises MalformedRecord unless the bitset is
        exactly ceil(views*height*width / 8) bytes with ``count`` bits set, none of them in
        the padding (as web/decode/core.js and web/gpu/reassemble.js check): a longer mask
        or a set padding bit would shift every later view and code."""
        pixels = views * height * width
        need = (pixels + 7) // 8
        if len(self.mask_bits) != need:
            raise MalformedRecord(f"decoded frame {self.frame_index}: mask of {len(self.mask_bits)} bytes, "
                                  f"the stream needs {need}")
        bits = np.unpackbits(np.frombuffer(self.mask_bits, np.uint8), bitorder="little")[:pixels]
        if int(bits.sum()) != self.count:
            raise MalformedRecord(f"decoded frame {self.frame_index}: mask bits beyond {views}x{height}x{width} are set")
        return bits.astype(bool).reshape(views, height, width)


def parse_decoded_payload(payload: bytes) -> DecodedRecord:
    index, flags, ts, ranges, cams, off = _parse_frame_prefix(payload)
    if len(payload) < off + DECODED_SUB.size:
        raise MalformedRecord(f"decoded frame {index}: payload too short")
    count, compression, body_len = DECODED_SUB.unpack_from(payload, off)
    off += DECODED_SUB.size
    if off + body_len != len(payload):
        raise MalformedRecord(f"decoded frame {index}: body length {body_len} does not match the payload")
    body = payload[off:]
    if compression == 1:
        try:
            d = zlib.decompressobj()
            body = d.decompress(body, MAX_DECODED_BODY)
            if d.unconsumed_tail:
                raise MalformedRecord(f"decoded frame {index}: body inflates beyond {MAX_DECODED_BODY} bytes")
        except zlib.error as e:
            raise MalformedRecord(f"decoded frame {index}: body does not inflate: {e}") from e
    elif compression != 0:
        raise MalformedRecord(f"decoded frame {index}: unknown compression {compression}")
    planes_len = DECODED_PLANES * count
    mask_len = len(body) - planes_len
    if mask_len < 0:
        raise MalformedRecord(f"decoded frame {index}: body of {len(body)} bytes cannot hold {count} Gaussians")
    mask_bits = body[:mask_len]
    if int(np.unpackbits(np.frombuffer(mask_bits, np.uint8)).sum()) != count:
        raise MalformedRecord(f"decoded frame {index}: mask has a different number of set bits than the count {count}")
    return DecodedRecord(index, ts, bool(flags & FLAG_KEYFRAME), ranges, cams, count, mask_bits, body[mask_len:])


def envelope(kind: int, payload: bytes) -> bytes:
    return ENVELOPE.pack(MAGIC, kind, FORMAT_VERSION, 0, len(payload), zlib.crc32(payload)) + payload


def _envelope_fields(buf: bytes | memoryview) -> tuple[int, int, int, int]:
    """(kind, reserved, payload length, crc) of the envelope at the start of ``buf``, after
    the checks every reader makes (enough bytes, magic, format version). Raises RecordError."""
    if len(buf) < ENVELOPE_SIZE:
        raise TruncatedRecord(f"record envelope needs {ENVELOPE_SIZE} bytes, got {len(buf)}")
    magic, kind, version, reserved, length, crc = ENVELOPE.unpack_from(buf, 0)
    if magic != MAGIC:
        raise CorruptRecord(f"bad magic {bytes(magic)!r} (expected {MAGIC!r}): not a tele360 record")
    if version != FORMAT_VERSION:
        raise UnsupportedVersion(f"record format version {version}; this reader knows {FORMAT_VERSION} (upgrade tele360)")
    return kind, reserved, length, crc


def parse_envelope_header(buf: bytes | memoryview, max_payload: int = DEFAULT_MAX_PAYLOAD) -> tuple[int, int, int]:
    """Check the first 16 bytes; return (kind, payload_length, crc). Raises RecordError."""
    kind, reserved, length, crc = _envelope_fields(buf)
    if kind not in RECORD_KINDS:
        raise MalformedRecord(f"unknown record kind 0x{kind:02x}")
    if reserved != 0:
        raise MalformedRecord(f"reserved envelope field is {reserved}, expected 0")
    if length > max_payload:
        raise RecordTooLarge(f"record payload of {length} bytes exceeds the limit of {max_payload} bytes")
    return kind, length, crc


def parse_record(buf: bytes | memoryview, max_payload: int = DEFAULT_MAX_PAYLOAD
                 ) -> tuple["StreamHeader | FrameRecord | DecodedRecord | LadderRecord | AudioRecord", int]:
    """Parse one record at the start of ``buf``; return (record, bytes consumed)."""
    kind, length, crc = parse_envelope_header(buf, max_payload)
    end = ENVELOPE_SIZE + length
    if len(buf) < end:
        raise TruncatedRecord(f"record payload declares {length} bytes, only {len(buf) - ENVELOPE_SIZE} present")
    payload = bytes(buf[ENVELOPE_SIZE:end])
    if zlib.crc32(payload) != crc:
        raise CorruptRecord("record checksum mismatch: the payload was damaged")
    if kind == KIND_HEADER:
        return parse_header_json(payload), end
    if kind == KIND_DECODED:
        return parse_decoded_payload(payload), end
    if kind == KIND_LADDER:
        return parse_ladder_payload(payload), end
    if kind == KIND_AUDIO:
        return parse_audio_payload(payload), end
    return parse_frame_payload(payload), end


def _parse_frame_prefix(payload: bytes):
    """The fixed part and cameras shared by frame and decoded records; returns
    (index, flags, ts, ranges, cameras, offset after cameras)."""
    if len(payload) < FRAME_FIXED_SIZE:
        raise MalformedRecord(f"frame payload of {len(payload)} bytes is shorter than its fixed part ({FRAME_FIXED_SIZE})")
    index, flags, ts, n, reserved, *rng = FRAME_FIXED.unpack_from(payload, 0)
    if n < 1 or n > MAX_VIEWS:
        raise MalformedRecord(f"frame {index}: view count {n} outside 1..{MAX_VIEWS}")
    if flags & ~FLAG_KEYFRAME:
        raise MalformedRecord(f"frame {index}: unknown flags 0x{flags:x}")
    if reserved != 0:
        raise MalformedRecord(f"frame {index}: reserved field is {reserved}, expected 0")
    off = FRAME_FIXED_SIZE
    cam_bytes = CAMERA_SIZE * n
    if len(payload) < off + cam_bytes + 8:
        raise MalformedRecord(f"frame {index}: payload too short for {n} cameras")
    cams = np.frombuffer(payload, dtype="<f4", count=9 * n, offset=off).reshape(n, 9).astype(np.float32)
    off += cam_bytes
    ranges = Ranges.from_array(rng)
    if not (np.isfinite(ranges.as_array()).all() and np.isfinite(cams).all() and np.isfinite(ts)):
        raise MalformedRecord(f"frame {index}: NaN or Inf in ranges, cameras or timestamp")
    try:
        ranges.validate()
    except ValueError as e:
        raise MalformedRecord(f"frame {index}: {e}") from e
    return index, flags, ts, ranges, cams, off


def parse_frame_payload(payload: bytes) -> FrameRecord:
    index, flags, ts, ranges, cams, off = _parse_frame_prefix(payload)
    msb_len, lsb_len = struct.unpack_from("<II", payload, off)
    off += 8
    if off + msb_len + lsb_len != len(payload):
        raise MalformedRecord(
            f"frame {index}: access-unit lengths {msb_len} + {lsb_len} do not match the payload ({len(payload) - off} bytes left)"
        )
    msb = payload[off:off + msb_len]
    lsb = payload[off + msb_len:]
    return FrameRecord(index, ts, bool(flags & FLAG_KEYFRAME), ranges, cams, msb, lsb)


@dataclass
class LadderRecord:
    """One frame of every rung of a bitrate ladder (docs/FORMAT.md 5.3): the frame record's
    fixed part and cameras once, the lossless MSB access unit once, and one LSB access unit
    per rung (rung 0 is the best). The last ``n_half`` rungs (revision 1.3) are at half
    resolution: they share their own MSB access unit, ``half_msb``. What producers send and
    recordings store; viewers get the frame record of their rung (:meth:`rung_record`,
    :func:`split_ladder`)."""

    frame_index: int
    timestamp: float
    keyframe: bool
    ranges: Ranges
    cameras: np.ndarray
    msb: bytes
    lsbs: list[bytes]
    half_msb: bytes = b""  # the half-resolution rungs' MSB access unit (n_half > 0)
    n_half: int = 0  # the last n_half rungs are at half resolution

    @property
    def n_views(self) -> int:
        return int(self.cameras.shape[0])

    @property
    def n_rungs(self) -> int:
        return len(self.lsbs)

    def msb_of(self, rung: int) -> bytes:
        return self.half_msb if rung >= self.n_rungs - self.n_half else self.msb

    def rung_record(self, rung: int) -> FrameRecord:
        return FrameRecord(self.frame_index, self.timestamp, self.keyframe, self.ranges, self.cameras,
                           self.msb_of(rung), self.lsbs[rung])

    def to_bytes(self) -> bytes:
        if not 1 <= len(self.lsbs) <= MAX_RUNGS:
            raise ValueError(f"a ladder has 1..{MAX_RUNGS} rungs, got {len(self.lsbs)}")
        if not 0 <= self.n_half < len(self.lsbs) or bool(self.n_half) != bool(self.half_msb):
            raise ValueError(f"{self.n_half} half-resolution rungs of {len(self.lsbs)} (rung 0 is full resolution; "
                             f"half rungs need their MSB access unit, {len(self.half_msb)} bytes given)")
        cams = np.ascontiguousarray(self.cameras, dtype="<f4")
        fixed = FRAME_FIXED.pack(self.frame_index, FLAG_KEYFRAME if self.keyframe else 0, float(self.timestamp),
                                 cams.shape[0], 0, *self.ranges.as_array().tolist())
        lengths = struct.pack(f"<HHI{len(self.lsbs)}I", len(self.lsbs), self.n_half, len(self.msb), *map(len, self.lsbs))
        half = [struct.pack("<I", len(self.half_msb))] if self.n_half else []
        return envelope(KIND_LADDER, b"".join([fixed, cams.tobytes(), lengths, *half, self.msb, *self.lsbs,
                                               self.half_msb if self.n_half else b""]))


@dataclass(frozen=True)
class _LadderLayout:
    """Where the parts of a ladder payload are (checked against its size)."""

    index: int
    head: int  # the fixed part and cameras end here (what every rung's frame record starts with)
    msb_len: int
    lsb_lens: list[int]
    au: int  # the MSB access unit starts here; the LSB access units follow it, then the half MSB
    n_half: int = 0
    half_msb_len: int = 0

    def lsb_offsets(self) -> list[int]:
        out, p = [], self.au + self.msb_len
        for n in self.lsb_lens:
            out.append(p)
            p += n
        return out

    @property
    def half_msb_at(self) -> int:
        return self.au + self.msb_len + sum(self.lsb_lens)


def _ladder_layout(payload: bytes) -> _LadderLayout:
    index, flags, ts, ranges, cams, off = _parse_frame_prefix(payload)
    if len(payload) < off + 8:
        raise MalformedRecord(f"ladder frame {index}: payload too short for its rung count")
    k, n_half, msb_len = struct.unpack_from("<HHI", payload, off)
    if not 1 <= k <= MAX_RUNGS:
        raise MalformedRecord(f"ladder frame {index}: {k} rungs (1..{MAX_RUNGS})")
    if n_half >= k:
        raise MalformedRecord(f"ladder frame {index}: {n_half} half-resolution rungs of {k} "
                              "(rung 0 is at full resolution)")
    extra = 4 if n_half else 0  # the half MSB's length (revision 1.3)
    if len(payload) < off + 8 + 4 * k + extra:
        raise MalformedRecord(f"ladder frame {index}: payload too short for {k} rung lengths")
    lsb_lens = list(struct.unpack_from(f"<{k}I", payload, off + 8))
    half_len = struct.unpack_from("<I", payload, off + 8 + 4 * k)[0] if n_half else 0
    au = off + 8 + 4 * k + extra
    if au + msb_len + sum(lsb_lens) + half_len != len(payload):
        raise MalformedRecord(f"ladder frame {index}: access-unit lengths {msb_len} + {lsb_lens}"
                              + (f" + half MSB {half_len}" if n_half else "")
                              + f" do not match the payload ({len(payload) - au} bytes left)")
    if any(n == 0 for n in lsb_lens) or msb_len == 0 or (n_half and half_len == 0):
        raise MalformedRecord(f"ladder frame {index}: an empty access unit (MSB {msb_len}, LSB {lsb_lens}"
                              + (f", half MSB {half_len})" if n_half else ")"))
    return _LadderLayout(index, off, msb_len, lsb_lens, au, n_half, half_len)


def parse_ladder_payload(payload: bytes) -> LadderRecord:
    index, flags, ts, ranges, cams, off = _parse_frame_prefix(payload)
    lay = _ladder_layout(payload)
    msb = payload[lay.au:lay.au + lay.msb_len]
    lsbs = [payload[p:p + n] for p, n in zip(lay.lsb_offsets(), lay.lsb_lens)]
    half = payload[lay.half_msb_at:lay.half_msb_at + lay.half_msb_len]
    return LadderRecord(index, ts, bool(flags & FLAG_KEYFRAME), ranges, cams, msb, lsbs, half, lay.n_half)


def split_ladder(data: bytes, n_half: int | None = None) -> tuple[bytes, ...]:
    """The frame record of every rung of one ladder record (rung 0 first), each exactly the
    bytes a single-rung encoder of that rung would have written (a half-resolution rung's
    with the half MSB); a frame record is its own only rung. ``n_half``: the half-resolution
    rungs the stream header declares (the record must carry as many). Raises RecordError."""
    kind, length, crc = parse_envelope_header(data, 1 << 62)
    if kind == KIND_FRAME:
        return (data,)
    if kind != KIND_LADDER:
        raise MalformedRecord(f"split_ladder: a record of kind 0x{kind:02x} is not a frame")
    if len(data) != ENVELOPE_SIZE + length:
        raise TruncatedRecord(f"ladder record declares {length} payload bytes, {len(data) - ENVELOPE_SIZE} present")
    payload = memoryview(data)[ENVELOPE_SIZE:]
    if zlib.crc32(payload) != crc:
        raise CorruptRecord("ladder record checksum mismatch: the payload was damaged")
    payload = bytes(payload)
    lay = _ladder_layout(payload)
    if n_half is not None and lay.n_half != n_half:
        raise MalformedRecord(f"ladder frame {lay.index} carries {lay.n_half} half-resolution rungs, the stream "
                              f"header's ladder declares {n_half}")
    head = payload[:lay.head]  # fixed part + cameras, shared by every rung
    msb = payload[lay.au:lay.au + lay.msb_len]
    half = payload[lay.half_msb_at:lay.half_msb_at + lay.half_msb_len]
    k = len(lay.lsb_lens)
    out = []
    for r, (p, n) in enumerate(zip(lay.lsb_offsets(), lay.lsb_lens)):
        m = half if r >= k - lay.n_half else msb
        out.append(envelope(KIND_FRAME, b"".join([head, struct.pack("<II", len(m), n), m, payload[p:p + n]])))
    return tuple(out)


def verify_frame(data: bytes, max_payload: int = DEFAULT_MAX_PAYLOAD) -> "FrameRecord | LadderRecord":
    """``data`` must be exactly one sound frame (or ladder) record (envelope, CRC, payload):
    the parsed record, or the RecordError saying what is wrong. What a server checks before it
    re-stamps a stored record (re-stamping recomputes the CRC: damage would pass as valid)."""
    rec, used = parse_record(data, max_payload)
    if used != len(data):
        raise MalformedRecord(f"{len(data) - used} bytes after the record")
    if not isinstance(rec, (FrameRecord, LadderRecord)):
        raise MalformedRecord("expected a frame record")
    return rec


_TIMESTAMP = struct.Struct("<d")


# ---- audio (docs/FORMAT.md section 5.4) ----------------------------------------------------
AUDIO_FIXED = struct.Struct("<IIdHHI")  # packet index, flags, capture timestamp, channels, reserved, samples
AUDIO_FIXED_SIZE = AUDIO_FIXED.size  # 24
AUDIO_SAMPLE_RATE = 48000  # Opus always decodes at 48 kHz; ``samples`` counts at this rate
MAX_AUDIO_CHANNELS = 2
MAX_AUDIO_SAMPLES = 5760  # 120 ms, Opus's longest packet
MAX_AUDIO_PACKET = 8 * 1275  # RFC 6716: at most 1275 bytes per Opus frame, 48 frames of 2.5 ms at most 120 ms


@dataclass
class AudioRecord:
    """One Opus packet (RFC 6716, as an Ogg page or WebCodecs' EncodedAudioChunk carries it)
    whose first sample was captured at ``timestamp``: the same clock, in the same seconds, as
    frame records' capture timestamps, so a viewer plays the sample captured with a frame
    when it shows that frame. ``samples`` is the packet's duration at 48 kHz (per channel)."""

    packet_index: int
    timestamp: float
    channels: int
    samples: int
    packet: bytes

    @property
    def duration(self) -> float:
        return self.samples / AUDIO_SAMPLE_RATE

    def to_bytes(self) -> bytes:
        check_audio_fields(self.packet_index, self.timestamp, self.channels, self.samples, len(self.packet))
        fixed = AUDIO_FIXED.pack(self.packet_index, 0, float(self.timestamp), self.channels, 0, self.samples)
        return envelope(KIND_AUDIO, fixed + self.packet)


def check_audio_fields(index: int, ts: float, channels: int, samples: int, packet_len: int) -> None:
    """The limits of section 5.4 (MalformedRecord naming the field)."""
    if not math.isfinite(ts):
        raise MalformedRecord(f"audio packet {index}: timestamp {ts} is not finite")
    if not 1 <= channels <= MAX_AUDIO_CHANNELS:
        raise MalformedRecord(f"audio packet {index}: {channels} channels, outside 1..{MAX_AUDIO_CHANNELS}")
    if not 1 <= samples <= MAX_AUDIO_SAMPLES:
        raise MalformedRecord(f"audio packet {index}: {samples} samples, outside 1..{MAX_AUDIO_SAMPLES} (120 ms)")
    if not 1 <= packet_len <= MAX_AUDIO_PACKET:
        raise MalformedRecord(f"audio packet {index}: {packet_len} bytes of Opus, outside 1..{MAX_AUDIO_PACKET}")


def parse_audio_payload(payload: bytes) -> AudioRecord:
    if len(payload) < AUDIO_FIXED_SIZE:
        raise MalformedRecord(f"audio payload of {len(payload)} bytes is shorter than its fixed part ({AUDIO_FIXED_SIZE})")
    index, flags, ts, channels, reserved, samples = AUDIO_FIXED.unpack_from(payload, 0)
    if flags or reserved:
        raise MalformedRecord(f"audio packet {index}: flags 0x{flags:x} and reserved {reserved} must be 0")
    check_audio_fields(index, ts, channels, samples, len(payload) - AUDIO_FIXED_SIZE)
    return AudioRecord(index, ts, channels, samples, payload[AUDIO_FIXED_SIZE:])


def shift_timestamp(data: bytes, delta: float) -> bytes:
    """An audio (or frame) record with ``delta`` seconds added to its capture timestamp, CRC
    redone: a player that re-stamps frames to the send time moves their audio by the same
    amount, so the two stay on one clock."""
    if len(data) < ENVELOPE_SIZE + 16:
        raise TruncatedRecord("shift_timestamp: not a complete record")
    (ts,) = _TIMESTAMP.unpack_from(data, ENVELOPE_SIZE + 8)
    return _restamp(data, ts + delta, verify=True, kinds=(KIND_FRAME, KIND_LADDER, KIND_AUDIO))


def retimestamp(data: bytes, ts: float, verify: bool = True) -> bytes:
    """The frame (or ladder) record ``data`` with its capture timestamp set to ``ts`` (CRC redone);
    everything else byte for byte the same. Replaying a recording "live" uses the send time.
    ``verify`` (default): the record's own CRC is checked first (CorruptRecord), so damaged
    bytes never leave with a fresh, valid checksum."""
    return _restamp(data, ts, verify, (KIND_FRAME, KIND_LADDER))


def _restamp(data: bytes, ts: float, verify: bool, kinds: tuple[int, ...]) -> bytes:
    if len(data) < ENVELOPE_SIZE:
        raise TruncatedRecord("retimestamp: not a complete frame record")
    magic, kind, version, reserved, length, crc = ENVELOPE.unpack_from(data, 0)
    fixed = AUDIO_FIXED_SIZE if kind == KIND_AUDIO else FRAME_FIXED_SIZE
    if magic != MAGIC or kind not in kinds or len(data) != ENVELOPE_SIZE + length or length < fixed:
        raise MalformedRecord("retimestamp: not a complete frame record")
    payload = bytearray(memoryview(data)[ENVELOPE_SIZE:])
    if verify and zlib.crc32(payload) != crc:
        raise CorruptRecord("record checksum mismatch: the payload was damaged")
    _TIMESTAMP.pack_into(payload, 8, ts)
    return ENVELOPE.pack(magic, kind, version, reserved, length, zlib.crc32(payload)) + payload


# ---- peeking: what a relay needs, without parsing ----------------------------------------
_FRAME_HEAD = struct.Struct("<IIdH")  # frame index, flags, capture timestamp, views: FRAME_FIXED's prefix


@dataclass(frozen=True)
class RecordMeta:
    """A record's envelope and, for frame and decoded records, the head of its fixed part:
    what routing and queueing need (duck-types FrameRecord's ``frame_index``, ``keyframe``,
    ``timestamp`` and ``n_views``). A header record has no frame fields (None / False)."""

    kind: int  # KIND_HEADER, KIND_FRAME, KIND_DECODED, KIND_LADDER or KIND_AUDIO
    length: int  # payload bytes the envelope declares
    frame_index: int | None = None
    keyframe: bool = False
    timestamp: float | None = None
    n_views: int | None = None

    @property
    def is_header(self) -> bool:
        return self.kind == KIND_HEADER

    @property
    def is_audio(self) -> bool:
        """An audio packet (``frame_index`` is then its packet index, ``n_views`` its
        channel count): what a picture-only consumer skips."""
        return self.kind == KIND_AUDIO

    @property
    def is_frame(self) -> bool:
        return self.kind in FRAME_KINDS


def peek(data: bytes | memoryview) -> RecordMeta:
    """The kind and frame head of the record at the start of ``data``, read from its fixed
    prefix alone: no CRC, no payload check, no copy (cheap enough for every record a relay
    forwards). Raises RecordError when the bytes are too short for that prefix or are not a
    record of this format version; use :func:`parse_record` to trust a record's contents."""
    kind, _, length, _ = _envelope_fields(data)
    if kind == KIND_HEADER:
        return RecordMeta(kind, length)
    if kind not in FRAME_KINDS and kind != KIND_AUDIO:
        raise MalformedRecord(f"unknown record kind 0x{kind:02x}")
    if len(data) < ENVELOPE_SIZE + _FRAME_HEAD.size:  # (an audio record's head has the same layout)
        raise TruncatedRecord(f"frame record of {len(data)} bytes ends inside its fixed part")
    index, flags, ts, views = _FRAME_HEAD.unpack_from(data, ENVELOPE_SIZE)
    return RecordMeta(kind, length, index, bool(flags & FLAG_KEYFRAME), ts, views)


def frame_prefix(data: bytes) -> bytes:
    """A frame record's payload up to the access-unit lengths (fixed part and cameras):
    the bytes every rendition of one frame shares (docs/FORMAT.md 6.1)."""
    meta = peek(data)
    if not meta.is_frame:
        raise MalformedRecord("expected a frame record, got a stream header" if meta.is_header
                              else "expected a frame record, got an audio record")
    end = ENVELOPE_SIZE + FRAME_FIXED_SIZE + CAMERA_SIZE * meta.n_views
    if len(data) < end:
        raise TruncatedRecord(f"frame {meta.frame_index}: record ends before its {meta.n_views} cameras")
    return bytes(data[ENVELOPE_SIZE:end])


def iter_records(buf: bytes, max_payload: int = DEFAULT_MAX_PAYLOAD):
    """Parse a concatenation of records; stops with the error of the first bad one."""
    off = 0
    mv = memoryview(buf)
    while off < len(buf):
        rec, n = parse_record(mv[off:], max_payload)
        yield rec
        off += n
