"""Browser receive side vs the Python SDK, bit for bit (headless Chromium, tests/golden/).

- web/transport/records.js parses every record exactly as viewer_py/format/records.py does,
  and refuses every damaged record with the same typed error;
- web/transport/webrtc.js's ChunkAssembler rebuilds records chunked by the server's
  chunk_record (and drops, never splices, interrupted records);
- WebCodecs (VP9 here; this browser has no HEVC decoder) + VideoFrame.copyTo give exactly
  the decoded planes PyAV gives (tests/golden/*_expected.npz);
- the viewer page, fed by the real server, reassembles on the GPU the same integer codes,
  views and pixels as viewer_py for every golden frame: VP9 on the WebCodecs path, HEVC on the
  server-decoded path (the automatic fallback).
"""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from tests.support.browser import JS_B64, b64, run_js
from tests.support.readback import CODES_JS, assert_readback
from tests.support.webcodecs import JS_DECODE
from viewer_py.codec.decoder import StreamDecoder
from viewer_py.decode.reassemble import planes_to_decoded_record
from viewer_py.format.recording import RecordingReader
from viewer_py.format.records import (
    KIND_DECODED, KIND_FRAME, KIND_HEADER, FrameRecord, RecordError, StreamHeader,
    envelope, parse_record,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

GOLDEN = Path(__file__).resolve().parent / "golden"



def golden(codec: str) -> Path:
    p = GOLDEN / f"tiny_{codec}.t360"
    if not p.exists():
        pytest.fail(f"golden recording {p} is missing (tests/golden/make_golden.py makes it)")
    return p


def expected(codec: str):
    return np.load(GOLDEN / f"tiny_{codec}_expected.npz")


def raw_records(path: Path) -> list[bytes]:
    with RecordingReader(path) as r:
        return [r.header_bytes()] + [r.raw_at(i) for i in range(len(r))]


# ---- records.js vs records.py ------------------------------------------------------------
def _digest(b: bytes) -> str:
    return f"{len(b)}:{zlib.crc32(b):08x}"


def py_summary(data: bytes):
    """What parse_record makes of ``data``: a JSON-able summary or the error class name."""
    try:
        rec, n = parse_record(data)
    except RecordError as e:
        return {"error": type(e).__name__}
    if isinstance(rec, StreamHeader):
        d = rec.to_json()
        return {"kind": "header", "consumed": n, "codec": d["codec"], "views": d["views"], "tile_width": d["tile_width"],
                "tile_height": d["tile_height"], "fps": d["fps"], "gop": d["gop"], "fold": d["fold"],
                "codec_strings": d["codec_strings"], "msb_pix_fmt": d["msb_pix_fmt"], "extra": d["extra"]}
    out = {"kind": "frame" if isinstance(rec, FrameRecord) else "decoded", "consumed": n,
           "frameIndex": rec.frame_index, "keyframe": rec.keyframe, "timestamp": rec.timestamp,
           "nViews": rec.n_views, "ranges": rec.ranges.as_array().tolist(),
           "cameras": rec.cameras.reshape(-1).tolist()}
    if isinstance(rec, FrameRecord):
        out.update(msb=_digest(rec.msb), lsb=_digest(rec.lsb))
    else:
        out.update(count=rec.count, maskBits=_digest(rec.mask_bits), planes=_digest(rec.planes))
    return out


JS_SUMMARY = JS_B64 + """
const R = await import('/web/transport/records.js');
const dig = (u8) => `${u8.length}:${R.crc32(u8).toString(16).padStart(8, '0')}`;
const out = [];
for (const s of arg) {
  const data = b64ToBytes(s);
  try {
    const {record: r, consumed} = await R.parseRecordAsync(data);
    if (r.kind === 'header') {
      const h = r.header;
      out.push({kind: 'header', consumed, codec: h.codec, views: h.views, tile_width: h.tile_width,
                tile_height: h.tile_height, fps: h.fps, gop: h.gop, fold: h.fold, codec_strings: h.codec_strings,
                msb_pix_fmt: h.msb_pix_fmt, extra: h.extra});
      continue;
    }
    const o = {kind: r.kind, consumed, frameIndex: r.frameIndex, keyframe: r.keyframe, timestamp: r.timestamp,
               nViews: r.nViews, ranges: Array.from(r.ranges), cameras: Array.from(r.cameras)};
    if (r.kind === 'frame') { o.msb = dig(r.msb); o.lsb = dig(r.lsb); }
    else { o.count = r.count; o.maskBits = dig(r.maskBits); o.planes = dig(r.planes); }
    out.push(o);
  } catch (e) {
    if (!(e instanceof R.RecordError)) throw e;
    out.push({error: e.name});
  }
}
return out;
"""


def _patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


def _reenvelope(kind: int, payload: bytes) -> bytes:
    return envelope(kind, payload)


def _frame_payload(rec: bytes) -> bytes:
    return rec[16:]


def record_cases() -> list[tuple[str, bytes]]:
    """Every golden record, server-decoded records, and one damaged record per error path."""
    vp9 = raw_records(golden("vp9"))
    hevc_path = golden("hevc")
    cases = [(f"vp9[{i}]", r) for i, r in enumerate(vp9)]
    cases += [(f"hevc[{i}]", r) for i, r in enumerate(raw_records(hevc_path))]
    with RecordingReader(hevc_path) as rd:
        dec = StreamDecoder(rd.header)
        planes = dec.decode(rd[0]) or dec.flush()
        d = planes_to_decoded_record(planes[0], rd.header)
    cases += [("decoded-zlib", d.to_bytes(compress=True)), ("decoded-plain", d.to_bytes(compress=False))]
    hdr, frame = vp9[0], vp9[1]
    fp = _frame_payload(frame)
    dp = d.to_bytes(compress=False)[16:]
    n = 2
    sub = 52 + 36 * n  # offset of the MSB/LSB lengths (frame) or the decoded sub-header
    bad_json = json.loads(hdr[16:])
    cases += [
        ("short-envelope", frame[:10]),
        ("torn-payload", frame[:-5]),
        ("bad-magic", b"T361" + frame[4:]),
        ("bad-crc", frame[:-1] + bytes([frame[-1] ^ 0x55])),
        ("version-2", _patch(frame, 5, "<B", 2)),
        ("too-large", _patch(frame, 8, "<I", 64 * 1024 * 1024 + 1)),
        ("unknown-kind", _patch(frame, 4, "<B", 0x5A)),
        ("reserved", _patch(frame, 6, "<H", 7)),
        ("header-not-json", _reenvelope(KIND_HEADER, b"{not json")),
        ("header-not-utf8", _reenvelope(KIND_HEADER, b"\xff\xfe{}")),
        ("header-not-tele360", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "format": "x"}).encode())),
        ("header-version", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "format_version": 2}).encode())),
        ("header-codec", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "codec": "h264"}).encode())),
        ("header-views", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "views": 0}).encode())),
        ("header-missing", _reenvelope(KIND_HEADER, json.dumps({k: v for k, v in bad_json.items() if k != "tile_width"}).encode())),
        ("header-fps", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "fps": 0}).encode())),
        ("header-range-mode", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "range_mode": "x"}).encode())),
        ("header-unknown-key", _reenvelope(KIND_HEADER, json.dumps({**bad_json, "future": [1, 2]}).encode())),
        *[(f"header-field-{k}", _reenvelope(KIND_HEADER, json.dumps({**bad_json, k: v}).encode())) for k, v in (
            ("gop", 2 ** 64), ("fps", 1e-300), ("profile", "x" * 100), ("extra", [1]), ("extra", "x"),
            ("codec_strings", {"msb": 5}), ("fold", 1), ("lsb_qp", 99), ("format_version", "1"),
            ("extra", {"deep": [[[[[[[[[[[[[[[[[[0]]]]]]]]]]]]]]]]]]}))],
        ("header-huge-number", _reenvelope(KIND_HEADER, json.dumps(bad_json).encode()[:-1] + b', "extra": {"n": 1' + b"0" * 400 + b"}}")),
        ("frame-reserved", _reenvelope(KIND_FRAME, _patch(fp, 18, "<H", 3))),
        ("frame-short", _reenvelope(KIND_FRAME, fp[:40])),
        ("frame-views-0", _reenvelope(KIND_FRAME, _patch(fp, 16, "<H", 0))),
        ("frame-views-65", _reenvelope(KIND_FRAME, _patch(fp, 16, "<H", 65))),
        ("frame-flags", _reenvelope(KIND_FRAME, _patch(fp, 4, "<I", 6))),
        ("frame-lengths", _reenvelope(KIND_FRAME, _patch(fp, sub, "<I", struct.unpack_from("<I", fp, sub)[0] + 1))),
        ("frame-nan-range", _reenvelope(KIND_FRAME, _patch(fp, 20, "<f", float("nan")))),
        ("frame-inf-camera", _reenvelope(KIND_FRAME, _patch(fp, 52 + 16, "<f", float("inf")))),
        ("frame-inverted", _reenvelope(KIND_FRAME, _patch(fp, 32, "<f", -100.0))),
        ("frame-nan-time", _reenvelope(KIND_FRAME, _patch(fp, 8, "<d", float("nan")))),
        ("frame-few-cameras", _reenvelope(KIND_FRAME, _patch(fp, 16, "<H", 40))),
        ("decoded-compression", _reenvelope(KIND_DECODED, _patch(dp, sub + 4, "<I", 2))),
        ("decoded-body-length", _reenvelope(KIND_DECODED, _patch(dp, sub + 8, "<I", 5))),
        ("decoded-count", _reenvelope(KIND_DECODED, _patch(dp, sub, "<I", d.count - 1))),
        ("decoded-too-many", _reenvelope(KIND_DECODED, _patch(dp, sub, "<I", 10 ** 6))),
        ("decoded-not-zlib", _reenvelope(KIND_DECODED, dp[:sub] + struct.pack("<III", d.count, 1, 6) + b"garbag")),
    ]
    return cases


def test_records_js_matches_records_py(page):
    cases = record_cases()
    py = [py_summary(data) for _, data in cases]
    js = run_js(page, JS_SUMMARY, [b64(data) for _, data in cases])
    assert len(js) == len(py)
    for (name, _), p, j in zip(cases, py, js):
        if "error" not in p:
            # float32 values arrive as float64 in both: exact equality
            assert j == p, name
        else:
            assert j == p, f"{name}: Python raises {p['error']}, the browser {j}"
    # the error paths really are exercised (not all parsed fine by accident)
    errors = {p.get("error") for p in py}
    assert {"TruncatedRecord", "CorruptRecord", "UnsupportedVersion", "RecordTooLarge", "MalformedRecord"} <= errors


def test_records_js_crc32_matches_zlib(page):
    rng = np.random.default_rng(7)
    blobs = [b"", b"a", b"123456789", rng.bytes(7), rng.bytes(8), rng.bytes(1000), rng.bytes(65537)]
    js = run_js(page, JS_B64 + """
        const R = await import('/web/transport/records.js');
        return arg.map((s) => R.crc32(b64ToBytes(s)));
    """, [b64(b) for b in blobs])
    assert js == [zlib.crc32(b) for b in blobs]


def test_records_js_iterates_a_whole_recording(page, static_server):
    path = static_server.add_blob("golden_vp9.t360", golden("vp9").read_bytes())
    out = run_js(page, """
        const R = await import('/web/transport/records.js');
        const buf = await (await fetch(arg)).arrayBuffer();
        return [...R.iterRecords(buf)].map((r) => r.kind === 'header' ? 'H' : `${r.frameIndex}${r.keyframe ? 'k' : ''}`);
    """, path)
    with RecordingReader(golden("vp9")) as r:
        want = ["H"] + [f"{rec.frame_index}{'k' if rec.keyframe else ''}" for rec in r]
    assert out == want


# ---- WebRTC chunks ----------------------------------------------------------------------
def test_chunk_assembler_matches_python(page):
    from viewer_py.transport.webrtc_client import ChunkAssembler, chunk_record

    recs = raw_records(golden("vp9"))
    msgs = []
    for i, r in enumerate(recs):
        msgs += chunk_record(r, i, 1000)
    # an interrupted record: the first two chunks of record 99, then the next record whole
    msgs[3:3] = chunk_record(recs[2], 99, 1000)[:2]
    out = run_js(page, JS_B64 + """
        const W = await import('/web/transport/webrtc.js');
        const R = await import('/web/transport/records.js');
        const a = new W.ChunkAssembler();
        const got = [];
        for (const s of arg) {
          const rec = a.push(b64ToBytes(s));
          if (rec) got.push(R.crc32(new Uint8Array(rec)));
        }
        let err = null;
        try { a.push(new Uint8Array(8)); } catch (e) { err = e.name; }
        return {got, discarded: a.discarded, err};
    """, [b64(m) for m in msgs])
    asm = ChunkAssembler()
    want = [zlib.crc32(r) for r in (asm.push(m) for m in msgs) if r is not None]
    assert out["got"] == want and out["discarded"] == asm.discarded
    assert len(want) == len(recs) - 1 and asm.discarded >= 1  # the interrupted record is lost whole
    assert out["err"] == "ChunkError"


# ---- WebCodecs planes ---------------------------------------------------------------------
@pytest.mark.parametrize("worker", [True, False], ids=["worker", "main-thread"])
def test_webcodecs_vp9_planes_identical_to_pyav(page, static_server, worker):
    exp = expected("vp9")
    n = len([k for k in exp.files if k.endswith("_msb")])
    path = static_server.add_blob("planes_vp9.t360", golden("vp9").read_bytes())
    out = run_js(page, JS_DECODE, {"path": path, "worker": worker, "frames": n})
    types = [o["type"] for o in out["other"]]
    assert "fallback" not in types, out["other"]
    assert "probe" in types
    assert [p["i"] for p in out["planes"]] == [int(exp[f"f{i}_frame_index"]) for i in range(n)]
    for i, p in enumerate(out["planes"]):
        msb, lsb = exp[f"f{i}_msb"], exp[f"f{i}_lsb"]
        assert p["len"] == msb.size and p["lsbLen"] == [lsb[c].size for c in range(3)]
        assert p["msb"] == zlib.crc32(msb.tobytes()), f"frame {i}: MSB plane differs"
        assert p["lsb"] == [zlib.crc32(lsb[c].tobytes()) for c in range(3)], f"frame {i}: LSB planes differ"


def test_webcodecs_slow_decoder_drops_whole_frames(page, static_server):
    """A decoder that cannot keep up (here: no lag allowed at all) drops P-frames up to the
    next keyframe; every frame it does emit is complete and exact."""
    exp = expected("vp9")
    n = len([k for k in exp.files if k.endswith("_msb")])
    by_index = {int(exp[f"f{i}_frame_index"]): i for i in range(n)}
    path = static_server.add_blob("drops_vp9.t360", golden("vp9").read_bytes())
    out = run_js(page, JS_DECODE, {"path": path, "worker": True, "frames": n, "gapMs": 0,
                                   "quietAfterGapMs": 1500, "options": {"maxLagMs": -1}})
    gaps = [o for o in out["other"] if o["type"] == "gap"]
    assert gaps and "fell behind" in gaps[0]["reason"], out["other"]
    assert 0 < len(out["planes"]) < n
    assert out["planes"][0]["key"]
    for p in out["planes"]:
        i = by_index[p["i"]]
        assert p["msb"] == zlib.crc32(exp[f"f{i}_msb"].tobytes())
        assert p["lsb"] == [zlib.crc32(exp[f"f{i}_lsb"][c].tobytes()) for c in range(3)]


def test_webcodecs_hevc_falls_back(page, static_server):
    path = static_server.add_blob("planes_hevc.t360", golden("hevc").read_bytes())
    out = run_js(page, JS_DECODE, {"path": path, "worker": True, "frames": 4})
    fb = [o for o in out["other"] if o["type"] == "fallback"]
    if out["planes"] and not fb:
        pytest.skip("this browser decodes HEVC with WebCodecs: no fallback to test here")
    assert fb and fb[0]["reason"] == "codec-missing" and "HEVC" in fb[0]["detail"], out["other"]
    assert out["planes"] == []


# ---- the viewer page: GPU reassembly through the real server ------------------------------
@pytest.fixture(scope="module")
def golden_server(tmp_path_factory):
    from server.config import ServerConfig
    from tests.support.servers import ServerThread

    cfg = ServerConfig(demo=False, recordings=[golden("vp9"), golden("hevc")],
                       data_dir=tmp_path_factory.mktemp("golden_server"), progress=False)
    srv = ServerThread(cfg).start()
    yield srv
    srv.stop()


JS_HOLD_AND_READ = """
const t = window.tele360;
const shown = await t.waitForFrame(arg.frame, {hold: true, timeoutMs: 60000});
const c = await t.readbackCodes();
const mode = t.state.mode;
t.release();
""" + CODES_JS + """
return {shown, mode, ...codesOut(c)};
"""


@pytest.mark.parametrize("codec,mode", [("vp9", "webcodecs"), ("hevc", "server-decoded")])
def test_viewer_gpu_codes_identical_to_viewer_py(browser, golden_server, codec, mode):
    """Every golden frame, held on screen, read back from the GPU: the integer codes, views
    and pixels equal viewer_py's (tests/golden/*_expected.npz)."""
    exp = expected(codec)
    n = len([k for k in exp.files if k.endswith("_msb")])
    page = browser.new_page(viewport=(200, 150))
    try:
        page.goto(f"{golden_server.http}/view/tiny_{codec}")
        page.wait_for_function("() => window.tele360?.state?.framesShown > 0", timeout=120000)
        for i in range(n):
            fi = int(exp[f"f{i}_frame_index"])
            out = run_js(page, JS_HOLD_AND_READ, {"frame": fi})
            assert out["mode"] == mode
            assert out["shown"]["frameIndex"] == fi
            assert_readback(out, {k: exp[f"f{i}_{n}"] for k, n in (
                ("views", "view"), ("pixels", "pixel"), ("positions", "position"), ("scales", "scale"),
                ("rotations", "rotation"), ("colors", "color"), ("opacities", "opacity"))}, what=f"frame {fi}")
        assert not [line for line in page.tele360_log if line.startswith("pageerror")], page.tele360_log
    finally:
        page.context.close()
        browser.contexts.remove(page.context)
