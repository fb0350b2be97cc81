"""Python <-> JavaScript mirrors (docs/BROWSER.md "Mirrors"): what both sides define must agree.

- TABLE: every constant defined once in Python and once in JS (WGSL takes its constants from
  the JS modules, web/gpu/constants.js, so it needs no row of its own), read in ONE headless
  Chromium page that imports the JS modules, compared value for value;
- the stream header's field table, required keys and defaults (records.py / records.js);
- the reconnect policy (viewer_py/transport/reconnect.py / web/transport/reconnect.js): the
  backoff numbers, the delay formula on a grid, the close-code table, and that the table holds
  every close code server/routers/ws.py documents; the browser's transports act on it;
- the literals the shaders must not hold any more, the GLSL's hand copies of reference.py;
- (no browser) every "Mirrors PATH" comment in viewer_py/, server/, web/, shaders/ names a
  file that exists.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import re
from pathlib import Path

import pytest

from tests.support.browser import REPO_ROOT, run_js

# (Python "module:expression", JS "file:export[.key]"). The expression is evaluated in the
# module's namespace (plus HELPERS); values are compared after a JSON round trip (tuples ->
# lists, int keys -> strings).
TABLE = [
    # draw order (docs/VIEWER.md "Draw order")
    ("viewer_py.render.projection:DRAW_KEY_BITS", "web/gpu/constants.js:DRAW_KEY_BITS"),
    ("viewer_py.render.projection:DRAW_KEY_MAX", "web/gpu/constants.js:DRAW_KEY_MAX"),
    # projection and alpha rules (preprocess.wgsl, render.wgsl)
    ("viewer_py.render.projection:NEAR_PLANE", "web/gpu/constants.js:NEAR_PLANE"),
    ("viewer_py.render.projection:CLAMP_FOV", "web/gpu/constants.js:CLAMP_FOV"),
    ("viewer_py.render.projection:LOW_PASS", "web/gpu/constants.js:LOW_PASS"),
    ("viewer_py.render.projection:EXTENT_SIGMA", "web/gpu/constants.js:EXTENT_SIGMA"),
    ("viewer_py.render.projection:EIGEN_FLOOR", "web/gpu/constants.js:EIGEN_FLOOR"),
    ("viewer_py.render.reference:ALPHA_MIN", "web/gpu/constants.js:ALPHA_MIN"),
    ("viewer_py.render.reference:ALPHA_MAX", "web/gpu/constants.js:ALPHA_MAX"),
    # quantization and canvases (reassemble.wgsl, reassemble.js)
    ("viewer_py.format.quantize:X_CODE_MIN", "web/gpu/constants.js:X_CODE_MIN"),
    ("viewer_py.format.quantize:CODE_MAX", "web/gpu/constants.js:CODE_MAX"),
    ("viewer_py.format.quantize:X_SPAN", "web/gpu/constants.js:X_SPAN"),
    ("viewer_py.format.quantize:YZ_SPAN", "web/gpu/constants.js:YZ_SPAN"),
    ("viewer_py.format.canvas:MSB_ROWS", "web/gpu/constants.js:MSB_ROWS"),
    ("viewer_py.format.canvas:LSB_ROWS", "web/gpu/constants.js:LSB_ROWS"),
    # records (docs/FORMAT.md section 5)
    ("viewer_py.format.records:int.from_bytes(MAGIC, 'little')", "web/transport/records.js:MAGIC"),
    ("viewer_py.format.records:FORMAT_VERSION", "web/transport/records.js:FORMAT_VERSION"),
    ("viewer_py.format.records:KIND_HEADER", "web/transport/records.js:KIND_HEADER"),
    ("viewer_py.format.records:KIND_FRAME", "web/transport/records.js:KIND_FRAME"),
    ("viewer_py.format.records:KIND_DECODED", "web/transport/records.js:KIND_DECODED"),
    ("viewer_py.format.records:KIND_AUDIO", "web/transport/records.js:KIND_AUDIO"),
    ("viewer_py.format.records:AUDIO_FIXED_SIZE", "web/transport/records.js:AUDIO_FIXED_SIZE"),
    ("viewer_py.format.records:AUDIO_SAMPLE_RATE", "web/transport/records.js:AUDIO_SAMPLE_RATE"),
    ("viewer_py.format.records:MAX_AUDIO_CHANNELS", "web/transport/records.js:MAX_AUDIO_CHANNELS"),
    ("viewer_py.format.records:MAX_AUDIO_SAMPLES", "web/transport/records.js:MAX_AUDIO_SAMPLES"),
    ("viewer_py.format.records:MAX_AUDIO_PACKET", "web/transport/records.js:MAX_AUDIO_PACKET"),
    ("viewer_py.format.records:ENVELOPE_SIZE", "web/transport/records.js:ENVELOPE_SIZE"),
    ("viewer_py.format.records:FRAME_FIXED_SIZE", "web/transport/records.js:FRAME_FIXED_SIZE"),
    ("viewer_py.format.records:FLAG_KEYFRAME", "web/transport/records.js:FLAG_KEYFRAME"),
    ("viewer_py.format.records:DEFAULT_MAX_PAYLOAD", "web/transport/records.js:DEFAULT_MAX_PAYLOAD"),
    ("viewer_py.format.records:MAX_VIEWS", "web/transport/records.js:MAX_VIEWS"),
    ("viewer_py.format.records:DECODED_PLANES", "web/transport/records.js:DECODED_PLANES"),
    ("viewer_py.format.records:DECODED_SUB.size", "web/transport/records.js:DECODED_SUB_SIZE"),
    ("viewer_py.format.records:MAX_DECODED_BODY", "web/transport/records.js:MAX_DECODED_BODY"),
    ("viewer_py.format.records:MAX_GOP", "web/transport/records.js:MAX_GOP"),
    ("viewer_py.format.records:MAX_HEADER_PAYLOAD", "web/transport/records.js:MAX_HEADER_PAYLOAD"),
    ("viewer_py.format.records:MAX_JSON_DEPTH", "web/transport/records.js:MAX_JSON_DEPTH"),
    ("viewer_py.format.records:HEADER_FIELDS", "web/transport/records.js:HEADER_FIELDS"),
    ("viewer_py.format.records:HEADER_REQUIRED", "web/transport/records.js:HEADER_REQUIRED"),
    ("viewer_py.format.records:header_defaults(StreamHeader)", "web/transport/records.js:HEADER_DEFAULTS"),
    # data-channel chunks (docs/FORMAT.md section 5.2)
    ("viewer_py.format.manifest:MANIFEST_FORMAT", "web/transport/static_recording.js:MANIFEST_FORMAT"),
    ("viewer_py.format.manifest:MANIFEST_VERSION", "web/transport/static_recording.js:MANIFEST_VERSION"),
    ("viewer_py.format.chunks:CHUNK_HEADER_SIZE", "web/transport/webrtc.js:CHUNK_HEADER_SIZE"),
    ("viewer_py.format.chunks:ChunkAssembler().max_record_bytes", "web/transport/webrtc.js:MAX_RECORD_BYTES"),
    # light-field quilts (docs/VIEWER.md "Light-field quilts")
    ("viewer_py.render.quilt:DEFAULT_CONE_DEG", "web/quilt_camera.js:DEFAULT_CONE_DEG"),
    ("viewer_py.render.quilt:MAX_VIEWS", "web/quilt_camera.js:MAX_VIEWS"),
    # reconnect policy (seconds in Python, milliseconds in JS)
    ("viewer_py.transport.reconnect:BACKOFF.initial * 1000", "web/transport/reconnect.js:BACKOFF.initialMs"),
    ("viewer_py.transport.reconnect:BACKOFF.factor", "web/transport/reconnect.js:BACKOFF.factor"),
    ("viewer_py.transport.reconnect:BACKOFF.maximum * 1000", "web/transport/reconnect.js:BACKOFF.maxMs"),
    ("viewer_py.transport.reconnect:BACKOFF.jitter", "web/transport/reconnect.js:BACKOFF.jitter"),
    ("viewer_py.transport.reconnect:BACKOFF.wait * 1000", "web/transport/reconnect.js:BACKOFF.waitMs"),
    ("viewer_py.transport.reconnect:CLOSE_CODES", "web/transport/reconnect.js:CLOSE_CODES"),
    ("viewer_py.transport.reconnect:OFFER_STATUS_CODES", "web/transport/reconnect.js:OFFER_STATUS_CODES"),
    # the viewer's live figures and its report to the server (docs/BROWSER.md "Latency and rungs")
    ("viewer_py.transport.live_stats:REPORT_FIELDS", "web/app/report.js:REPORT_FIELDS"),
    ("viewer_py.transport.live_stats:REPORT_INTERVAL_S * 1000", "web/app/report.js:REPORT_INTERVAL_MS"),
    ("viewer_py.transport.live_stats:LIVE_MS", "web/app/stats.js:LIVE_MS"),
    ("viewer_py.transport.live_stats:LATENCY_WINDOW_S * 1000", "web/app/stats.js:LATENCY_WINDOW_MS"),
    ("viewer_py.transport.live_stats:FPS_WINDOW_S * 1000", "web/app/stats.js:FPS_WINDOW_MS"),
]


def header_defaults(cls) -> dict:
    """The defaults of a dataclass's fields that have one."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


HELPERS = {"header_defaults": header_defaults}


def python_value(spec: str):
    module, expr = spec.split(":", 1)
    return eval(expr, {**vars(importlib.import_module(module)), **HELPERS})  # noqa: S307 (the table above)


def json_normal(v):
    return json.loads(json.dumps(v))


# Delays of the reconnect policy on a grid: attempts in a row x retry kind x random().
DELAY_GRID = [(a, kind, r) for a in range(1, 9) for kind in ("backoff", "wait", "slow") for r in (0.0, 0.5, 0.999)]
# Codes the transports' handlers are given: every close code the server documents, two it does
# not (connection lost, server restart); for WebRTC, the signaling refusals as close codes,
# 0 (the connection broke) and an HTTP status with no close code (500).
WS_CODES = [1001, 1008, 1009, 1013, 4400, 4404, 4406, 4415, 4500, 1006, 1012]
OFFER_CODES = [0, 4404, 4406, 1013, 500]
# Percentiles of the latency windows (live_stats.percentile / stats.js percentile): values x q.
PERCENTILE_CASES = [([], 50), ([7.5], 95), ([3, 1, 2], 50), ([1, 2, 3, 4, 10], 95), ([5, 1, 9, 2, 8, 3], 50),
                    (list(range(100)), 95), ([0.25, 1e4, 3.5, 3.5], 5)]

JS_VALUES = """
const out = { table: {}, errors: [] };
for (const [file, path] of arg.exports) {
  const m = await import('/' + file);
  let v = m;
  for (const key of path.split('.')) {
    if (v === undefined || v === null || !(key in v)) { out.errors.push(`${file} has no export ${path}`); v = undefined; break; }
    v = v[key];
  }
  out.table[`${file}:${path}`] = v === undefined ? null : v;
}
const rc = await import('/web/transport/reconnect.js');
out.delays = arg.grid.map(([a, kind, r]) => rc.retryDelayMs(a, kind, rc.BACKOFF, () => r));

// What the transports do with each close code (their own handlers, no server).
const { WsTransport } = await import('/web/transport/ws.js');
const { WebRTCTransport } = await import('/web/transport/webrtc.js');
out.ws = {};
for (const code of arg.wsCodes) {
  const states = [];
  const t = new WsTransport({ url: 'ws://127.0.0.1:9/ws/x', onRecord() {}, onState: (s, info) => states.push([s, info]) });
  t.attempt = 1;
  t.handleClose(code, 'reason ' + code, false);
  t.close(); // clears the retry timer
  out.ws[code] = states[0];
}
out.webrtc = {};
for (const code of arg.offerCodes) {
  const states = [];
  const t = new WebRTCTransport({ stream: 'x', onRecord() {}, onState: (s, info) => states.push([s, info]) });
  t.attempt = 1;
  t.retry(code, 'reason ' + code);
  t.close();
  out.webrtc[code] = states[0];
}
const stats = await import('/web/app/stats.js');
out.percentiles = arg.percentiles.map(([v, q]) => stats.percentile(v, q));
const { wgslConstants } = await import('/web/gpu/constants.js');
out.wgsl = wgslConstants();
return out;
"""


@pytest.fixture(scope="module")
def js(browser, static_server):  # noqa: F811
    """Everything the tests below read from the JS side, from one page."""
    page = browser.new_page()
    try:
        page.goto(static_server.url())
        exports = [js_spec.split(":", 1) for _, js_spec in TABLE]
        out = run_js(page, JS_VALUES, {"exports": exports, "grid": DELAY_GRID, "wsCodes": WS_CODES, "offerCodes": OFFER_CODES,
                                       "percentiles": PERCENTILE_CASES})
    finally:
        page.context.close()
        browser.contexts.remove(page.context)
    assert not out["errors"], out["errors"]
    return out


@pytest.mark.parametrize("py_spec,js_spec", TABLE, ids=[j.split(":", 1)[1] for _, j in TABLE])
def test_constant_is_the_same_in_python_and_js(js, py_spec, js_spec):
    assert json_normal(python_value(py_spec)) == js["table"][js_spec], f"{py_spec} != {js_spec}"


def test_every_mirrored_module_names_its_twin_at_the_top():
    """Each file of the TABLE says what it mirrors in its first lines."""
    for py_spec, js_spec in TABLE:
        py_file = REPO_ROOT / (py_spec.split(":", 1)[0].replace(".", "/") + ".py")
        js_file = REPO_ROOT / js_spec.split(":", 1)[0]
        for f in (py_file, js_file):
            head = "\n".join(f.read_text().splitlines()[:12])
            assert re.search(r"\bmirror", head, re.I), f"{f.relative_to(REPO_ROOT)}: no 'Mirrors ...' line at the top"


def test_reconnect_delays_are_the_same_in_python_and_js(js):
    from viewer_py.transport.reconnect import retry_delay

    for (a, kind, r), ms in zip(DELAY_GRID, js["delays"]):
        assert abs(retry_delay(a, kind, random=lambda: r) * 1000 - ms) <= 0.5, (a, kind, r, ms)  # JS rounds to ms
    # the policy itself: doubling from 0.5 s up to 5 s, "wait" at least 3 s, "slow" the longest
    assert [retry_delay(a, "backoff", random=lambda: 0.5) for a in (1, 2, 3, 4, 5, 6)] == [0.5, 1, 2, 4, 5, 5]
    assert retry_delay(1, "wait", random=lambda: 0.5) == 3.0 and retry_delay(1, "slow", random=lambda: 0.5) == 5.0
    assert 0.375 <= retry_delay(1, random=lambda: 0.0) < retry_delay(1, random=lambda: 0.999) <= 0.625
    with pytest.raises(ValueError, match="final"):
        retry_delay(1, "final")


def test_latency_percentiles_are_the_same_in_python_and_js(js):
    """The viewers' latency p50/p95 rule (linear between ranks, numpy's default) on both sides."""
    import numpy as np

    from viewer_py.transport.live_stats import percentile

    for (values, q), got in zip(PERCENTILE_CASES, js["percentiles"]):
        want = percentile(values, q)
        if not values:
            assert want is None and got is None
            continue
        assert abs(want - float(np.percentile(values, q))) < 1e-9, (values, q)
        assert abs(got - want) < 1e-9, (values, q, got, want)


def server_close_codes() -> dict[int, str]:
    """The close codes server/routers/ws.py's docstring lists ("Close codes ..." block)."""
    import server.routers.ws as ws

    doc = ws.__doc__
    block = doc[doc.index("Close codes"):]
    codes = {int(m.group(1)): m.group(2).strip() for m in re.finditer(r"^\s+(\d{4})\s+(.+)$", block, re.M)}
    assert len(codes) >= 8, f"server/routers/ws.py docstring: cannot read its close codes: {codes}"
    # every code a viewer WebSocket can be closed with (server/routers/closing.py) is documented
    from server.routers import closing

    consts = set(closing.REFUSAL_CODES.values()) | {closing.CLOSE_GOING_AWAY, closing.CLOSE_POLICY, closing.CLOSE_TOO_BIG}
    assert consts <= set(codes), f"undocumented close codes in server/routers/ws.py: {consts - set(codes)}"
    return codes


def test_close_code_tables_hold_every_server_close_code(js):
    from viewer_py.transport.reconnect import CLOSE_CODES

    server = server_close_codes()
    assert set(CLOSE_CODES) == set(server), "viewer_py/transport/reconnect.py CLOSE_CODES vs server/routers/ws.py"
    assert {int(c) for c in js["table"]["web/transport/reconnect.js:CLOSE_CODES"]} == set(server), \
        "web/transport/reconnect.js CLOSE_CODES vs server/routers/ws.py"
    docs = (REPO_ROOT / "docs" / "SERVER.md").read_text()
    table = docs[docs.index("Close codes"):]
    for code in server:
        assert re.search(rf"^\| [^|]*\b{code}\b", table, re.M), f"docs/SERVER.md close codes: no row for {code}"
    # the refusals retrying cannot fix, by the server's own words
    finals = {c for c, (_, retry) in CLOSE_CODES.items() if retry == "final"}
    assert finals == {1008, 1009, 4400, 4406, 4415}


def test_transports_act_on_the_close_code_table(js):
    """ws.js and webrtc.js: a final code is "failed" (never retried), any other is "retrying"
    after the policy's delay; a code the table does not list is "server-gone"."""
    from viewer_py.transport.reconnect import BACKOFF, OFFER_STATUS_CODES, close_action

    def check(code, got, what):
        state, info = got
        why, retry = close_action(code)
        assert info["why"] == why and info["code"] == code, (what, code, got)
        if retry == "final":
            assert state == "failed", (what, code, got)
            return
        assert state == "retrying", (what, code, got)
        lo = {"backoff": BACKOFF.initial, "wait": BACKOFF.wait, "slow": BACKOFF.maximum}[retry] * 1000
        assert lo * (1 - BACKOFF.jitter) - 1 <= info["delayMs"] <= lo * (1 + BACKOFF.jitter) + 1, (what, code, got)

    assert set(WS_CODES) >= set(server_close_codes()) and set(OFFER_CODES) >= set(OFFER_STATUS_CODES.values())
    for code in WS_CODES:
        check(code, js["ws"][str(code)], "ws.js")
    assert js["ws"]["4406"][0] == "failed" and js["ws"]["4406"][1]["why"] == "no-rendition"
    for code in OFFER_CODES:
        check(code, js["webrtc"][str(code)], "webrtc.js")


# The hand copies the shaders held before their constants came from web/gpu/constants.js.
FORMER_LITERALS = {
    "ALPHA_MAX": r"\b0\.99\b",
    "ALPHA_MIN": r"\b1\.0\s*/\s*255\.0\b",
    "X_CODE_MIN": r"\b256\.0\b",
    "X_SPAN": r"\b65279u?\b",
    "DRAW_KEY_MAX": r"\b6553[45]u\b",
}


def test_shaders_take_their_constants_from_constants_js(js):
    wgsl = js["wgsl"]
    for name in ("DRAW_KEY_BITS", "DRAW_KEY_MAX", "X_CODE_MIN", "LOW_PASS", "EXTENT_SIGMA", "EIGEN_FLOOR",
                 "ALPHA_MIN", "ALPHA_MAX"):
        assert re.search(rf"^const {name}: (u32|f32) = ", wgsl, re.M), f"constants.js wgslConstants() lacks {name}"
    assert "const ALPHA_MIN: f32 = 0.00392156862745098;" in wgsl and "const EXTENT_SIGMA: f32 = 3.0;" in wgsl
    for f in sorted((REPO_ROOT / "shaders" / "wgsl").rglob("*.wgsl")):
        code = re.sub(r"//.*", "", f.read_text())
        for name, pattern in FORMER_LITERALS.items():
            assert not re.search(pattern, code), f"{f.name} writes {name}'s value by hand: use the constant"
        for m in re.finditer(r"^\s*const (\w+)", code, re.M):
            assert f"const {m.group(1)}:" not in wgsl, f"{f.name} defines {m.group(1)}, which constants.js provides"


def test_glsl_literals_equal_reference_py():
    """The Python viewer's GLSL has the alpha rule as literals (gl_renderer.py reads the files
    as they are): they must be reference.py's ALPHA_MIN and ALPHA_MAX."""
    from viewer_py.render.reference import ALPHA_MAX, ALPHA_MIN

    frag = (REPO_ROOT / "shaders" / "glsl" / "splat.frag").read_text()
    cap = re.search(r"alpha = min\(([\d.]+),", frag)
    lo = re.search(r"alpha < ([\d.]+) / ([\d.]+)\)", frag)
    assert cap and lo, "shaders/glsl/splat.frag: the alpha rule is not where this test looks"
    assert float(cap.group(1)) == ALPHA_MAX and float(lo.group(1)) / float(lo.group(2)) == ALPHA_MIN


# ---- "Mirrors PATH" comments name files that exist (no browser) ---------------------------
MIRROR_WORD = re.compile(r"\bmirror(?:s|ed|ing)?\b", re.I)
PATH_TOKEN = re.compile(r"[A-Za-z0-9_.*/-]+/[A-Za-z0-9_.*/-]*")
PLUS_NAME = re.compile(r"([A-Za-z0-9_.*/-]+/[A-Za-z0-9_.-]+)\s*\+\s*([A-Za-z0-9_-]+\.[a-z]+)\b")
SCANNED = ("viewer_py", "server", "web", "shaders")
SUFFIXES = {".py", ".js", ".wgsl", ".vert", ".frag", ".md", ".html"}
COMMENT_LEAD = re.compile(r'^\s*(//+|#+|/?\*+|"""|\|)?\s*')


def mirror_paragraphs(text: str):
    """(line number, text) of each mention of "mirror": the rest of its line and the lines
    after it up to the end of the paragraph (a blank comment line), at most 5 more."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = MIRROR_WORD.search(line)
        if not m:
            continue
        para = [line[m.end():]]
        for nxt in lines[i + 1:i + 6]:
            if not COMMENT_LEAD.sub("", nxt).strip():
                break
            para.append(nxt)
        yield i + 1, " ".join(para)


def named_paths(text: str, top: set[str]):
    """Repository paths named in ``text``: tokens with a slash whose first part is a top-level
    entry of the repository, and bare names joined to one by "+" (``a/b.vert + b.frag``)."""
    for t in PATH_TOKEN.findall(text):
        t = t.rstrip(".,;:")
        if t.split("/", 1)[0] in top:
            yield t
    for base, name in PLUS_NAME.findall(text):
        yield str(Path(base.rstrip(".,;:")).parent / name)


def test_mirror_comments_name_files_that_exist():
    top = {p.name for p in REPO_ROOT.iterdir() if not p.name.startswith(".")}
    checked, missing = 0, []
    for d in SCANNED:
        for f in sorted((REPO_ROOT / d).rglob("*")):
            if not f.is_file() or f.suffix not in SUFFIXES:
                continue
            for line, para in mirror_paragraphs(f.read_text(errors="replace")):
                for p in named_paths(para, top):
                    checked += 1
                    if not list(REPO_ROOT.glob(p.rstrip("/"))):
                        missing.append(f"{f.relative_to(REPO_ROOT)}:{line}: {p}")
    assert not missing, "mirror comments naming files that do not exist:\n" + "\n".join(missing)
    assert checked >= 30, f"only {checked} paths found in mirror comments: is the parser still reading them?"


def test_the_path_parser_reads_the_forms_used():
    """named_paths on the forms the comments use (so the test above cannot pass by reading nothing)."""
    top = {"web", "shaders", "viewer_py"}
    got = list(named_paths(" web/decode/reassemble.js: the integer code, shaders/glsl/splat.vert + splat.frag,"
                           " viewer_py/render/projection.py sort_back_to_front and x/z, shaders/glsl/splat.*.", top))
    assert got == ["web/decode/reassemble.js", "shaders/glsl/splat.vert", "viewer_py/render/projection.py",
                   "shaders/glsl/splat.*", "shaders/glsl/splat.frag"]
    assert not list(REPO_ROOT.glob("web/decode/reassemble.js"))  # the old, wrong name in quantize.py
