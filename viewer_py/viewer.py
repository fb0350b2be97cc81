"""The Python viewer API: open a recording or a live stream, iterate decoded frames, render
them from any camera, save deterministic snapshots (docs/VIEWER.md).

    from viewer_py.viewer import open_source, render, snapshot

    with open_source("show.t360") as src:          # or "ws://127.0.0.1:8360/ws/demo"
        for frame in src:                          # DecodedFrame
            img = render(frame, "orbit:30,10", size=(512, 512), header=src.header)
            ...

    snapshot("show.t360", frame=12, camera="view:0", path="out.png")

Everything the ``tele360 snapshot`` and ``tele360 render`` commands do goes through here.
Rendering uses the headless moderngl renderer (viewer_py/render/gl_renderer.py): one GL
context per output size and background, kept for reuse (:func:`get_renderer`).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Iterator, Union

import numpy as np

from .decode.reassemble import DecodedFrame
from .format.gaussians import Gaussians
from .format.records import StreamHeader
from .render.camera import Camera
from .render.cameras_spec import CameraSpec, orbit_target, parse_camera_spec
from .render.quilt import DEFAULT_CONE_DEG, QuiltLayout, quilt_frame, quilt_layout

FrameLike = Union[DecodedFrame, Gaussians]
CameraLike = Union[Camera, CameraSpec, str]

LIVE_SCHEMES = ("ws://", "wss://", "webrtc+http://", "webrtc+https://", "webrtc://")


class SourceError(ValueError):
    """A source that cannot be opened or does not hold the requested frame."""


# ---- sources ------------------------------------------------------------------------------
class Source:
    """Decoded frames from a recording or a live stream. Iterate it for DecodedFrames;
    use it as a context manager (or call :meth:`close`)."""

    is_live = False
    name = ""

    @property
    def header(self) -> StreamHeader:
        raise NotImplementedError

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[DecodedFrame]:
        """Decoded frames with frame index in [start, stop) (None: unbounded)."""
        raise NotImplementedError

    def __iter__(self) -> Iterator[DecodedFrame]:
        return self.frames()

    def frame(self, index: int | None = None, timeout: float = 30.0) -> DecodedFrame:
        """Frame ``index`` (None: the first available frame)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RecordingSource(Source):
    """A ``.t360`` recording: random access by frame index (decoding starts at the keyframe
    before it), sequential iteration, nothing held in memory but the current frame. A ladder
    recording plays ``rung`` (default 0, the best; docs/FORMAT.md 5.3)."""

    def __init__(self, path: str | os.PathLike, threads: str = "slice", rung: int = 0):
        from .decode.frames import recording_rung_header
        from .format.recording import RecordingError, RecordingReader

        self.path = Path(path)
        self.name = str(path)
        self.threads = threads
        self.rung = rung
        with RecordingReader(self.path) as r:
            try:
                self._header = recording_rung_header(r, rung)
            except RecordingError as e:
                raise SourceError(str(e)) from None
            self.frame_indices = [int(i) for i in r.frame_indices]
        if not self.frame_indices:
            raise SourceError(f"{path}: the recording holds no frames")

    @property
    def header(self) -> StreamHeader:
        return self._header

    def __len__(self) -> int:
        return len(self.frame_indices)

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[DecodedFrame]:
        from .decode.frames import iter_recording

        idx = [i for i in self.frame_indices
               if (start is None or i >= start) and (stop is None or i < stop)]
        if not idx:
            return iter(())
        first, last = idx[0], idx[-1]
        first_arg = None if first == self.frame_indices[0] else first

        def gen():
            for f in iter_recording(self.path, first_arg, last, threads=self.threads, rung=self.rung):
                if f.frame_index < first:
                    continue
                if f.frame_index > last:
                    return
                yield f

        return gen()

    def audio(self, first: int, last: int):
        """The sound of frames ``first`` .. ``last`` (frame indices) decoded: a
        :class:`~viewer_py.codec.audio.Timeline` from frame ``first``'s capture time, as long
        as those frames (at the header's fps), or None when the recording has no audio."""
        from .codec.audio import decode_to_timeline, fit_audio
        from .format.recording import RecordingReader
        from .format.records import parse_record

        with RecordingReader(self.path) as r:
            pos = [i for i, f in enumerate(self.frame_indices) if first <= f <= last]
            if not pos:
                return None
            stop = pos[-1] + 1 if pos[-1] < len(r) - 1 else len(r) + 1  # (the tail belongs to the last frame)
            records = [parse_record(a)[0] for p in range(pos[0], stop) for a in r.audio_before(p)]
            if not records:
                return None
            t0 = r[pos[0]].timestamp
        tl = decode_to_timeline(records, start=t0, channels=records[0].channels)
        tl.pcm = fit_audio(tl.pcm, len(pos) / self.header.fps)[0]
        return tl

    def frame(self, index: int | None = None, timeout: float = 30.0) -> DecodedFrame:
        from .decode.frames import decode_frame

        if index is None:
            index = self.frame_indices[0]
        if index not in self.frame_indices:
            lo, hi = self.frame_indices[0], self.frame_indices[-1]
            raise SourceError(f"{self.path}: no frame {index} (the recording holds frames {lo} .. {hi}, "
                              f"{len(self.frame_indices)} in all)")
        return decode_frame(self.path, index, rung=self.rung)


class LiveSource(Source):
    """A live stream URL (``ws://HOST:PORT/ws/STREAM``, ``wss://``, ``webrtc+http://``)
    through viewer_py.transport.live.open_live. Frames arrive as the server sends them: the
    first is the latest keyframe (a late joiner starts there)."""

    is_live = True

    def __init__(self, url: str, **kwargs):
        try:
            from .transport.live import open_live
        except ImportError as e:
            raise SourceError(f"{url}: live viewing needs viewer_py.transport.live, which is not "
                              f"available in this installation ({e})") from e
        self.name = url
        self._live = open_live(url, **kwargs)
        self._first: DecodedFrame | None = None

    @property
    def header(self) -> StreamHeader:
        if self._live.header is None:
            self._first = self._live.next_frame(30.0)
        return self._live.header

    def _next(self, timeout: float | None) -> DecodedFrame:
        if self._first is not None:
            f, self._first = self._first, None
            return f
        return self._live.next_frame(timeout)

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[DecodedFrame]:
        def gen():
            while True:
                try:
                    f = self._next(None)
                except StopIteration:
                    return
                if start is not None and f.frame_index < start:
                    continue
                if stop is not None and f.frame_index >= stop:
                    return
                yield f

        return gen()

    def frame(self, index: int | None = None, timeout: float = 30.0) -> DecodedFrame:
        """The first frame to arrive (index None) or the first whose frame index is
        ``index``, within ``timeout`` seconds (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.name}: frame {index} did not arrive within {timeout:g} s")
            try:
                f = self._next(left)
            except StopIteration:
                raise SourceError(f"{self.name}: the stream ended before frame {index}") from None
            if index is None or f.frame_index == index:
                return f

    def audio(self, start: float, seconds: float):
        """The sound received so far from capture time ``start`` for ``seconds``, decoded (a
        Timeline; None when the stream sent none)."""
        return self._live.audio(start, seconds)

    def close(self) -> None:
        self._live.close()


def is_live_url(source) -> bool:
    return isinstance(source, str) and source.lower().startswith(LIVE_SCHEMES)


def open_source(source: str | os.PathLike, **kwargs) -> Source:
    """A recording path (``.t360``) or a live stream URL (``ws://``, ``wss://``,
    ``webrtc+http://``) -> a :class:`Source`. Keyword arguments go to the live client
    (decoded, retries, timeout...) or the recording decoder (threads, rung)."""
    if is_live_url(source):
        return LiveSource(str(source), **kwargs)
    s = str(source)
    if "://" in s:
        raise SourceError(f"{s}: unsupported URL scheme (expected ws://, wss:// or webrtc+http://, "
                          "or a recording file path)")
    p = Path(s)
    if not p.exists():
        raise FileNotFoundError(f"{s}: no such recording file")
    if p.is_dir():
        raise SourceError(f"{s}: is a folder; give a .t360 recording (encode Gaussian maps with "
                          "'tele360 encode' first)")
    return RecordingSource(p, **kwargs)


# ---- cameras ------------------------------------------------------------------------------
def frame_gaussians(frame: FrameLike) -> Gaussians:
    if isinstance(frame, Gaussians):
        return frame
    if isinstance(frame, DecodedFrame):
        return frame.gaussians()
    if hasattr(frame, "mask") and hasattr(frame, "positions"):  # GaussianMaps
        return Gaussians.from_maps(frame)
    raise TypeError(f"expected a DecodedFrame, Gaussians or GaussianMaps, got {type(frame).__name__}")


def stream_context(frame: FrameLike, header: StreamHeader | None = None):
    """(stream camera rows (N,9), tile size (w,h), header extra) of a frame."""
    if isinstance(frame, DecodedFrame):
        h = header or frame.header
        return np.asarray(frame.cameras), (h.tile_width, h.tile_height), dict(h.extra or {})
    cams = getattr(frame, "cameras", None)
    if cams is not None and hasattr(frame, "mask"):  # GaussianMaps
        return np.asarray(cams), (frame.width, frame.height), {}
    if header is not None:
        return np.zeros((0, 9)), (header.tile_width, header.tile_height), dict(header.extra or {})
    return np.zeros((0, 9)), (512, 512), {}


def resolve_camera(camera: CameraLike, frame: FrameLike, size: tuple[int, int] | None = None,
                   header: StreamHeader | None = None, gaussians: Gaussians | None = None) -> Camera:
    """A Camera, a CameraSpec or a spec string (``view:I``, ``orbit:AZ,EL[,DIST[,FOVY]]``,
    ``FILE.json``) -> the Camera to render ``frame`` with, at ``size`` (width, height;
    default: the camera's own size, or the stream tile size)."""
    if isinstance(camera, Camera):
        if size is None or tuple(size) == (camera.width, camera.height):
            return camera
        return camera.resized(int(size[0]), int(size[1]))
    spec = parse_camera_spec(camera) if isinstance(camera, str) else camera
    cams, tile, extra = stream_context(frame, header)
    target = None
    if spec.kind == "orbit":
        pos = (gaussians if gaussians is not None else frame_gaussians(frame)).positions
        target = orbit_target(extra, cams, pos)
    return spec.resolve(cams, tile, target, None if size is None else (int(size[0]), int(size[1])))


# ---- rendering ----------------------------------------------------------------------------
_RENDERERS: dict = {}


def get_renderer(width: int, height: int, background=(0.0, 0.0, 0.0)):
    """A SplatRenderer for this size and background, created once and reused."""
    from .render.gl_renderer import SplatRenderer

    key = (int(width), int(height), tuple(float(v) for v in np.asarray(background, np.float64).reshape(3)))
    r = _RENDERERS.get(key)
    if r is None or r.ctx is None:
        r = SplatRenderer(int(width), int(height), background=key[2])
        _RENDERERS[key] = r
    return r


def render_gaussians(renderer, gaussians: Gaussians, camera: Camera) -> np.ndarray:
    """``renderer.render`` with the renderer's GL context made current first: with several
    renderers (contexts) in one process, GL calls go to whichever context is current, so
    a renderer must not rely on being the last one created."""
    with renderer.ctx:
        return renderer.render(gaussians, camera)


def release_renderers() -> None:
    """Release every cached GL context."""
    for r in _RENDERERS.values():
        r.release()
    _RENDERERS.clear()


def render(frame: FrameLike, camera: CameraLike = "view:0", size: tuple[int, int] | None = None,
           background=(0.0, 0.0, 0.0), header: StreamHeader | None = None) -> np.ndarray:
    """Render a decoded frame (or Gaussians / GaussianMaps) from ``camera`` -> uint8 (H, W, 3).

    ``camera``: a Camera, or a spec string (see :func:`resolve_camera`; orbit targets and
    view:I need a DecodedFrame, whose stream cameras they use). ``size``: (width, height).
    ``background``: RGB floats in [0,1]. Deterministic: the same input gives the same bytes."""
    g = frame_gaussians(frame)
    cam = resolve_camera(camera, frame, size, header, g)
    return render_gaussians(get_renderer(cam.width, cam.height, background), g, cam)


def render_frame_quilt(frame: FrameLike, camera: CameraLike, cols: int, rows: int,
                       cone_deg: float = DEFAULT_CONE_DEG, size: tuple[int, int] | None = None,
                       background=(0.0, 0.0, 0.0), header: StreamHeader | None = None,
                       focus=None) -> tuple[np.ndarray, QuiltLayout]:
    """A decoded frame's light-field quilt (viewer_py/render/quilt.py): ``camera`` (a spec
    string, CameraSpec or Camera) is the centre camera, ``size`` the whole quilt's (default:
    tiles of the camera's size), ``focus`` the zero-parallax point (default: the orbit
    target, as orbit cameras'). What ``tele360 snapshot --quilt`` writes."""
    g = frame_gaussians(frame)
    centre = resolve_camera(camera, frame, None, header, g)
    layout = quilt_layout(cols, rows, size, (centre.width, centre.height))
    if focus is None:
        cams, _, extra = stream_context(frame, header)
        focus = orbit_target(extra, cams, g.positions)
    renderer = get_renderer(layout.tile_width, layout.tile_height, background)
    return quilt_frame(renderer, g, centre, focus, layout, cone_deg), layout


def last_timings(width: int, height: int, background=(0.0, 0.0, 0.0)) -> dict:
    """The per-stage timings (ms) of the last :func:`render` at this size and background."""
    return dict(get_renderer(width, height, background).last_timings)


# ---- snapshots ----------------------------------------------------------------------------
def save_png(img: np.ndarray, path: str | os.PathLike) -> Path:
    """Write uint8 (H,W,3) as PNG with fixed settings (zlib level 6, no optimisation, no
    text or time chunks): the same pixels always give the same bytes. Atomic."""
    from PIL import Image

    path = Path(path)
    arr = np.ascontiguousarray(np.asarray(img, dtype=np.uint8))
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) image, got {arr.shape}")
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(arr, "RGB" if arr.shape[2] == 3 else "RGBA").save(
        tmp, format="PNG", compress_level=6, optimize=False)
    os.replace(tmp, path)
    return path


def snapshot(source: str | os.PathLike | Source, frame: int | None = None, camera: CameraLike = "view:0",
             size: tuple[int, int] | None = None, background=(0.0, 0.0, 0.0),
             path: str | os.PathLike | None = None, timeout: float = 30.0) -> np.ndarray:
    """Render one frame of a recording or live stream -> uint8 (H,W,3); also written as a
    PNG to ``path`` when given. ``frame``: the frame index (None: the first frame; for a
    live stream, the first to arrive, or wait up to ``timeout`` s for that index)."""
    own = not isinstance(source, Source)
    src = open_source(source) if own else source
    try:
        fr = src.frame(frame, timeout=timeout)
        img = render(fr, camera, size, background, header=src.header)
    finally:
        if own:
            src.close()
    if path is not None:
        save_png(img, path)
    return img


# ---- playback -----------------------------------------------------------------------------
class SequencePlayer:
    """Decoded frames of a recording by position in a frame list, for playback: positions
    must increase, except that going back (a loop) restarts decoding. Holds one frame."""

    def __init__(self, source: RecordingSource, frame_indices: list[int]):
        if not frame_indices:
            raise SourceError(f"{source.name}: no frames in the requested range")
        self.source = source
        self.indices = list(frame_indices)
        self._it: Iterator[DecodedFrame] | None = None
        self._pos = -1
        self._frame: DecodedFrame | None = None
        self.decode_ms = 0.0  # decoding time of the last get() that decoded

    def get(self, position: int) -> DecodedFrame:
        position = int(position) % len(self.indices)
        if position == self._pos and self._frame is not None:
            return self._frame
        if self._it is None or position < self._pos:
            self._it = self.source.frames(self.indices[0], self.indices[-1] + 1)
            self._pos = -1
        want = self.indices[position]
        t0 = time.perf_counter()
        for f in self._it:
            if f.frame_index == want:
                self._frame, self._pos = f, position
                self.decode_ms = (time.perf_counter() - t0) * 1e3
                return f
        raise SourceError(f"{self.source.name}: frame {want} could not be decoded")


def rotate_about_vertical(camera: Camera, target, degrees: float) -> Camera:
    """The camera turned ``degrees`` about the world's vertical (y) axis through ``target``
    (positive: azimuth grows, from +z towards +x, as orbit cameras)."""
    from .geometry import matrix_to_quat

    a = np.radians(degrees)
    r = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    t = np.asarray(target, np.float64)
    centre = t + r @ (np.asarray(camera.center, np.float64) - t)
    rot = matrix_to_quat(r @ camera.cam_to_world)
    return Camera(rot, centre, tuple(camera.fov), camera.width, camera.height)
