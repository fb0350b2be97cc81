"""Headless Gaussian-splat renderer (moderngl, EGL): the Python viewer's picture.

Pipeline per call, the same split as the browser viewer's:

1. project (CPU, numpy, viewer_py/render/projection.py): means2d, conics, radii, depths;
2. sort (CPU, numpy): far to near by float32 view depth, deterministic ties
   (projection.sort_back_to_front);
3. draw (GPU): one instanced quad of +-(radius + 0.5) px per Gaussian
   (shaders/glsl/splat.vert); the fragment shader (splat.frag) evaluates the reference
   3DGS alpha at the pixel centre, keeps |d| <= radius, and writes premultiplied colour;
   blending ONE, ONE_MINUS_SRC_ALPHA into an RGBA32F target cleared to (0,0,0,0);
4. composite over the background (CPU): out = C + (1 - A) bg, as the reference's
   C + T bg; quantise with round-half-up: clip(floor(v * 255 + 0.5), 0, 255).

Orientation: image coordinates are x right, y down, pixel centres at integer + 0.5; image
row j is GL framebuffer row j (no flip anywhere, see splat.vert), so the read-back rows
are already top to bottom. Output is deterministic: the same input gives the same bytes.
"""
from __future__ import annotations

import ctypes.util
import os
import time
from pathlib import Path

import numpy as np

from .projection import project, sort_back_to_front

ALPHA_MIN = np.float32(1.0 / 255.0)

_INSTALL_HINT = (
    "install the EGL loader and Mesa's drivers: apt-get install libegl1 libegl-mesa0 "
    "libgl1-mesa-dri (Debian/Ubuntu); moderngl then runs headless on llvmpipe"
)


class RendererUnavailable(RuntimeError):
    """No OpenGL context could be created (missing EGL / Mesa libraries, or no GL >= 3.3)."""


def _missing_library_report() -> str:
    missing = []
    if ctypes.util.find_library("EGL") is None:
        missing.append("libEGL.so.1 (Debian package libegl1)")
    if ctypes.util.find_library("GL") is None and ctypes.util.find_library("OpenGL") is None:
        missing.append("libGL.so.1 / libOpenGL.so.0 (Debian packages libgl1, libopengl0)")
    dri_dirs = [Path("/usr/lib/x86_64-linux-gnu/dri"), Path("/usr/lib/aarch64-linux-gnu/dri"),
                Path("/usr/lib/dri"), Path("/usr/lib64/dri")]
    if not any(d.is_dir() and any(d.glob("*swrast*")) for d in dri_dirs):
        missing.append("Mesa's software driver swrast_dri.so / llvmpipe (Debian package libgl1-mesa-dri)")
    if not any(Path(p).exists() for p in ("/usr/share/glvnd/egl_vendor.d/50_mesa.json",
                                          "/etc/glvnd/egl_vendor.d/50_mesa.json")):
        missing.append("Mesa's EGL vendor library libEGL_mesa.so.0 (Debian package libegl-mesa0)")
    if missing:
        return "Missing: " + "; ".join(missing)
    return ("The libraries look present, but EGL found no usable device: check that Mesa's EGL "
            "vendor file (/usr/share/glvnd/egl_vendor.d/50_mesa.json, package libegl-mesa0) is "
            "installed and that __EGL_VENDOR_LIBRARY_FILENAMES / EGL_PLATFORM are not overriding it")


def shader_dir() -> Path:
    """Folder holding splat.vert / splat.frag: $TELE360_SHADER_DIR, then shaders/glsl
    (the repository's, or the installed package's copy: viewer_py/assets.py)."""
    from ..assets import shaders_dir

    candidates = []
    if os.environ.get("TELE360_SHADER_DIR"):
        candidates.append(Path(os.environ["TELE360_SHADER_DIR"]))
    try:
        candidates.append(shaders_dir() / "glsl")
    except FileNotFoundError:
        pass
    for c in candidates:
        if (c / "splat.vert").is_file() and (c / "splat.frag").is_file():
            return c
    raise FileNotFoundError("splat.vert / splat.frag not found in any of: "
                            + ", ".join(str(c) for c in candidates))


def create_context():
    """A headless moderngl context (EGL, GL >= 3.3), or RendererUnavailable saying why."""
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover - moderngl is a hard dependency
        raise RendererUnavailable(f"moderngl is not installed ({e}); pip install moderngl") from e
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:  # glcontext raises plain Exceptions with the loader's text
        raise RendererUnavailable(
            f"cannot create a headless OpenGL context with EGL ({type(e).__name__}: {e}). "
            f"{_missing_library_report()}. To fix: {_INSTALL_HINT}."
        ) from e


class SplatRenderer:
    """Renders Gaussians to width x height images, headless.

    >>> r = SplatRenderer(256, 256, background=(1, 1, 1))
    >>> img = r.render(gaussians, camera)        # uint8 (H, W, 3)
    >>> rgba = r.render_float(gaussians, camera) # float32 (H, W, 4)
    >>> r.last_timings                           # {'project': ms, 'sort': ms, 'draw': ms, ...}
    """

    def __init__(self, width: int, height: int, background=(0.0, 0.0, 0.0),
                 projection_dtype=np.float32):
        self.width, self.height = int(width), int(height)
        if not (1 <= self.width <= 16384 and 1 <= self.height <= 16384):
            raise ValueError("width and height must be in 1..16384")
        self.background = np.asarray(background, dtype=np.float32).reshape(3)
        self._background4 = np.append(self.background, np.float32(0))
        self.projection_dtype = projection_dtype
        self.last_timings: dict[str, float] = {}
        self.last_count = 0  # Gaussians drawn by the last call

        import moderngl
        self._mgl = moderngl
        self.ctx = create_context()
        sd = shader_dir()
        self.prog = self.ctx.program(vertex_shader=(sd / "splat.vert").read_text(),
                                     fragment_shader=(sd / "splat.frag").read_text())
        self.prog["u_viewport"].value = (float(self.width), float(self.height))
        self.color_rb = self.ctx.renderbuffer((self.width, self.height), components=4, dtype="f4")
        self.fbo = self.ctx.framebuffer(color_attachments=[self.color_rb])
        corners = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]], dtype=np.float32)
        self.quad = self.ctx.buffer(corners.tobytes())
        self._capacity = 1024
        self.instances = self.ctx.buffer(reserve=self._capacity * 40)
        self.vao = self.ctx.vertex_array(self.prog, [
            (self.quad, "2f", "a_corner"),
            (self.instances, "2f 3f 4f 1f/i", "i_mean", "i_conic", "i_color", "i_radius"),
        ])

    # ---- lifecycle ----------------------------------------------------------------
    def release(self) -> None:
        for obj in ("vao", "instances", "quad", "fbo", "color_rb", "prog"):
            o = getattr(self, obj, None)
            if o is not None:
                o.release()
                setattr(self, obj, None)
        if getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # ---- rendering ----------------------------------------------------------------
    def render(self, gaussians, camera) -> np.ndarray:
        """uint8 (H, W, 3): the picture over the background, round-half-up quantised."""
        rgba = self.render_float(gaussians, camera)
        t0 = time.perf_counter()
        v = rgba.astype(np.float64)  # clip(floor(v * 255 + 0.5), 0, 255), in place
        v *= 255.0
        v += 0.5
        np.floor(v, out=v)
        np.clip(v, 0, 255, out=v)
        out = np.ascontiguousarray(v[..., :3].astype(np.uint8))
        self.last_timings["quantize"] = (time.perf_counter() - t0) * 1e3
        self.last_timings["total"] += self.last_timings["quantize"]
        return out

    def render_float(self, gaussians, camera) -> np.ndarray:
        """float32 (H, W, 4): rgb composited over the background (C + (1 - A) bg), and
        A = 1 - prod(1 - alpha_i), the splats' coverage (0 where only background shows)."""
        if self.ctx is None:
            raise RuntimeError("renderer released")
        if (int(camera.width), int(camera.height)) != (self.width, self.height):
            raise ValueError(f"camera is {camera.width}x{camera.height} but the renderer is "
                             f"{self.width}x{self.height}: use camera.resized({self.width}, {self.height})")
        # Each renderer owns a standalone context: make it current, or a second renderer in
        # the same process would leave its own context current and this one draws garbage.
        with self.ctx:
            return self._render_float(gaussians, camera)

    def _render_float(self, gaussians, camera) -> np.ndarray:
        tm = {}
        t_start = time.perf_counter()
        n = len(gaussians)
        if n:
            proj = project(gaussians, camera, dtype=self.projection_dtype)
            op = np.asarray(gaussians.opacities, dtype=np.float32).reshape(-1)
            # alpha <= opacity, so opacity < 1/255 never passes the shader's test: skip early
            keep = np.nonzero(proj.valid & (op >= ALPHA_MIN))[0]
        else:
            keep = np.zeros(0, dtype=np.int64)
        t1 = time.perf_counter()
        tm["project"] = (t1 - t_start) * 1e3

        if keep.size:
            order = keep[sort_back_to_front(proj.depths[keep])]
        else:
            order = keep
        t2 = time.perf_counter()
        tm["sort"] = (t2 - t1) * 1e3

        m = int(order.size)
        if m:
            # interleaved per-instance rows in draw order (np.take: much faster than a[idx]
            # on 2-D arrays)
            inst = np.empty((m, 10), dtype=np.float32)
            inst[:, 0:2] = np.take(proj.means2d, order, axis=0)
            inst[:, 2:5] = np.take(proj.conics, order, axis=0)
            inst[:, 5:8] = np.take(np.asarray(gaussians.colors).reshape(-1, 3), order, axis=0)
            inst[:, 8] = np.take(op, order)
            inst[:, 9] = np.take(proj.radii, order)
            if m > self._capacity:
                self._capacity = max(m, 2 * self._capacity)
                self.instances.orphan(self._capacity * 40)
            self.instances.write(inst)
        t3 = time.perf_counter()
        tm["upload"] = (t3 - t2) * 1e3

        ctx = self.ctx
        self.fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.disable(self._mgl.DEPTH_TEST | self._mgl.CULL_FACE)
        ctx.enable(self._mgl.BLEND)
        ctx.blend_func = (self._mgl.ONE, self._mgl.ONE_MINUS_SRC_ALPHA)
        ctx.blend_equation = self._mgl.FUNC_ADD
        self.fbo.clear(0.0, 0.0, 0.0, 0.0)
        if m:
            self.vao.render(self._mgl.TRIANGLE_STRIP, vertices=4, instances=m)
        ctx.finish()
        t4 = time.perf_counter()
        tm["draw"] = (t4 - t3) * 1e3

        raw = self.fbo.read(components=4, dtype="f4")
        buf = np.frombuffer(raw, dtype=np.float32).reshape(self.height, self.width, 4)
        t5 = time.perf_counter()
        tm["readback"] = (t5 - t4) * 1e3

        out = (1.0 - buf[..., 3:4]) * self._background4  # C + (1 - A) bg; A stays A
        out += buf
        t6 = time.perf_counter()
        tm["composite"] = (t6 - t5) * 1e3
        tm["total"] = (t6 - t_start) * 1e3
        self.last_timings = tm
        self.last_count = m
        return out
