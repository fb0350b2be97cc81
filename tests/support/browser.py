"""Headless Chromium with WebGPU (SwiftShader) for browser tests, driven by Playwright.

Design notes section 8: Debian's ``chromium`` runs WebGPU on SwiftShader; Playwright's
Python package drives it with ``executable_path=shutil.which("chromium")`` (it cannot
download a browser here). The flag that matters is ``--enable-unsafe-webgpu``; WebGPU
(``navigator.gpu``) exists only in a secure context, so pages must come from
``http://127.0.0.1:PORT`` (a loopback origin is secure), not ``about:blank`` or ``file://``.
Checked with Chromium 156: ``--enable-unsafe-webgpu`` alone gives the SwiftShader adapter
(vendor "google", architecture "swiftshader", float32-blendable, timestamp-query,
maxStorageBufferBindingSize 1 GiB); ``--enable-features=Vulkan``, ``--use-angle=swiftshader``
and ``--use-webgpu-adapter=swiftshader`` change nothing, so they are not passed.

A WebGPU canvas is not composited in headless mode (screenshots are blank): compare pixels
through the viewer's offscreen capture (copyTextureToBuffer + mapAsync -> PNG data URL),
decoded here with :func:`png_from_data_url`.

Usage in a test module (the fixtures ``browser``, ``static_server``, ``page``, ``gpu_page`` and
``new_page`` are in tests/conftest.py)::

    from tests.support.browser import png_from_data_url, run_js

    def test_something(page, static_server):
        page.goto(static_server.url("/web/index.html"))        # or the default blank page
        n = run_js(page, "return 1 + arg;", 41)                # body of an async function
        url = static_server.add_blob("planes.bin", b"...")     # binary test data, fetch()ed

Skips (with the reason) only when no ``chromium`` binary is on PATH; everything else that
goes wrong (no WebGPU adapter, a page error, a JS exception) fails the test.
"""
from __future__ import annotations

import base64
import io
import mimetypes
import shutil
import threading
from functools import partial
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO_ROOT / "artifacts"

#: Flags passed to Chromium. The first five are the project's standard set (no network
#: chatter, no QUIC); --enable-unsafe-webgpu exposes WebGPU on SwiftShader; the autoplay
#: policy lets a page's AudioContext run without a gesture.
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--enable-unsafe-webgpu",
    # the viewer's sound (web/app/audio.js): an AudioContext that runs without a click, so the
    # media clock runs in tests (the page still starts muted)
    "--autoplay-policy=no-user-gesture-required",
]

#: A page with nothing on it, served from the static server's origin (secure context).
BLANK_PATH = "/__blank__.html"
_BLANK_HTML = b"<!doctype html><html><head><meta charset='utf-8'><title>tele360 test</title></head><body></body></html>"

DEFAULT_TIMEOUT_MS = 120_000  # SwiftShader compiles pipelines slowly: be generous


def chromium_path() -> str | None:
    return shutil.which("chromium")


def require_chromium() -> str:
    """The chromium binary, or skip the test saying why (the only reason to skip)."""
    path = chromium_path()
    if path is None:
        pytest.skip("headless browser tests need Debian's `chromium` on PATH (apt-get install chromium)")
    return path


# ---- static file server ----------------------------------------------------------------
class _Handler(SimpleHTTPRequestHandler):
    """Serves the repository root plus in-memory blobs; ES modules need a JS MIME type."""

    extensions_map = {
        **SimpleHTTPRequestHandler.extensions_map,
        ".js": "text/javascript",
        ".mjs": "text/javascript",
        ".wgsl": "text/plain; charset=utf-8",
        ".glsl": "text/plain; charset=utf-8",
        ".json": "application/json",
        ".html": "text/html; charset=utf-8",
        ".wasm": "application/wasm",
    }

    def __init__(self, *args, blobs=None, **kwargs):
        self._blobs = blobs
        super().__init__(*args, **kwargs)

    def end_headers(self):
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def _blob(self):
        path = self.path.split("?", 1)[0]
        return self._blobs.get(path)

    def do_GET(self):  # noqa: N802 (http.server API)
        blob = self._blob()
        if blob is None:
            return super().do_GET()
        data, ctype = blob
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_HEAD(self):  # noqa: N802
        blob = self._blob()
        if blob is None:
            return super().do_HEAD()
        data, ctype = blob
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()

    def log_message(self, fmt, *args):  # keep pytest output clean
        pass


class StaticServer:
    """A threaded http.server over ``root`` (the repository by default) on 127.0.0.1 and a
    free port, plus in-memory blobs added with :meth:`add_blob`."""

    def __init__(self, root: Path | str = REPO_ROOT):
        self.root = Path(root)
        self._blobs: dict[str, tuple[bytes, str]] = {
            BLANK_PATH: (_BLANK_HTML, "text/html; charset=utf-8"),
            "/favicon.ico": (b"", "image/x-icon"),  # no 404 noise in the page log
        }
        handler = partial(_Handler, directory=str(self.root), blobs=self._blobs)
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="tele360-static", daemon=True)
        self._thread.start()

    @property
    def origin(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def url(self, path: str = BLANK_PATH) -> str:
        return self.origin + (path if path.startswith("/") else "/" + path)

    def add_blob(self, name: str, data: bytes | np.ndarray, content_type: str | None = None) -> str:
        """Serve ``data`` at ``/__blob__/NAME``; returns that path (fetch it from the page)."""
        if isinstance(data, np.ndarray):
            data = np.ascontiguousarray(data).tobytes()
        path = "/__blob__/" + name.lstrip("/")
        ctype = content_type or mimetypes.guess_type(name)[0] or "application/octet-stream"
        self._blobs[path] = (bytes(data), ctype)
        return path

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


# ---- browser -----------------------------------------------------------------------------
class Browser:
    """Playwright + Chromium, launched once; :meth:`new_page` gives a fresh context's page
    that records console messages and page errors (``page.tele360_log``)."""

    def __init__(self, executable: str, headless: bool = True, extra_flags=()):
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(
                executable_path=executable, headless=headless, args=CHROMIUM_FLAGS + list(extra_flags))
        except Exception:
            self._pw.stop()
            raise
        self.contexts = []

    def new_page(self, viewport=(800, 600), **context_options):
        """A page in a new context; ``context_options`` go to Playwright's new_context
        (e.g. device_scale_factor, has_touch)."""
        ctx = self.browser.new_context(viewport={"width": viewport[0], "height": viewport[1]}, **context_options)
        ctx.set_default_timeout(DEFAULT_TIMEOUT_MS)
        self.contexts.append(ctx)
        page = ctx.new_page()
        log: list[str] = []
        page.tele360_log = log
        page.on("console", lambda m: log.append(f"console.{m.type}: {m.text}"))
        page.on("pageerror", lambda e: log.append(f"pageerror: {e}"))
        return page

    def close(self) -> None:
        for c in self.contexts:
            try:
                c.close()
            except Exception:
                pass
        self.browser.close()
        self._pw.stop()


def launch_browser(headless: bool = True, extra_flags=()) -> Browser:
    return Browser(require_chromium(), headless=headless, extra_flags=extra_flags)


# ---- one browser per process ------------------------------------------------------------------
# One Playwright (and one Chromium) per process: a second sync_playwright() while one runs
# fails ("Sync API inside the asyncio loop"), and a running one breaks later asyncio.run()
# calls (the server and WebRTC tests). The module-scoped `browser` fixture (tests/conftest.py)
# shares this one, reference-counted, and the last release stops Playwright.
_SHARED: dict = {"browser": None, "refs": 0}


def acquire_browser() -> Browser:
    b = _SHARED["browser"]
    if b is None or not b.browser.is_connected():
        b = _SHARED["browser"] = launch_browser()
        _SHARED["refs"] = 0
    _SHARED["refs"] += 1
    return b


def release_browser(b: Browser) -> None:
    if _SHARED["browser"] is not b:
        return
    _SHARED["refs"] -= 1
    if _SHARED["refs"] <= 0:
        _SHARED["browser"] = None
        _SHARED["refs"] = 0
        b.close()


# ---- helpers --------------------------------------------------------------------------------
class JSError(AssertionError):
    pass


def run_js(page, code: str, arg=None):
    """Run ``code`` as the body of an ``async (arg) => { ... }`` function in the page and
    return its (JSON-serialisable) result. ``await`` and ``import()`` work; module paths are
    relative to the server root, e.g. ``const m = await import('/web/gpu/pipeline.js')``.
    A JS exception raises :class:`JSError` with the page's console and errors."""
    try:
        return page.evaluate(f"async (arg) => {{\n{code}\n}}", arg)
    except Exception as e:
        log = "\n".join(getattr(page, "tele360_log", [])[-40:])
        raise JSError(f"{e}\n--- page log ---\n{log}") from None


def webgpu_info(page) -> dict:
    return run_js(page, """
        if (!navigator.gpu) return {gpu: false, secure: isSecureContext};
        const a = await navigator.gpu.requestAdapter();
        if (!a) return {gpu: true, adapter: false};
        const i = a.info || {};
        return {gpu: true, adapter: true, vendor: i.vendor, architecture: i.architecture,
                features: [...a.features],
                maxStorageBufferBindingSize: a.limits.maxStorageBufferBindingSize,
                maxBufferSize: a.limits.maxBufferSize};
    """)


def png_bytes_from_data_url(url: str) -> bytes:
    head, _, data = url.partition(",")
    if not head.startswith("data:image/png"):
        raise ValueError(f"not a PNG data URL: {head[:60]!r}")
    return base64.b64decode(data) if head.endswith(";base64") else data.encode()


def png_from_data_url(url: str, mode: str = "RGB") -> np.ndarray:
    """A PNG data URL (e.g. from ``window.tele360.capture()``) -> uint8 (H, W, 3|4) array."""
    from PIL import Image

    with Image.open(io.BytesIO(png_bytes_from_data_url(url))) as im:
        return np.asarray(im.convert(mode)).copy()


def b64(data: bytes | np.ndarray) -> str:
    """Base64 text for small binary arguments to :func:`run_js` (JS: ``b64ToBytes`` below)."""
    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data).tobytes()
    return base64.b64encode(bytes(data)).decode("ascii")


#: JS source of a helper turning :func:`b64` text back into a Uint8Array; prepend it to code.
JS_B64 = "const b64ToBytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0));\n"


def save_artifact(name: str, data: bytes | np.ndarray) -> Path:
    """Write bytes, or an image array as PNG, under artifacts/ (gitignored)."""
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    if isinstance(data, np.ndarray):
        from PIL import Image

        Image.fromarray(data).save(path)
    else:
        path.write_bytes(data)
    return path


__all__ = [
    "ARTIFACTS", "BLANK_PATH", "CHROMIUM_FLAGS", "JSError", "JS_B64", "REPO_ROOT", "StaticServer", "Browser",
    "acquire_browser", "release_browser", "b64", "chromium_path", "launch_browser", "png_bytes_from_data_url",
    "png_from_data_url", "require_chromium", "run_js", "save_artifact", "webgpu_info",
]
