"""INRIA 3D Gaussian Splatting PLY files (the layout of graphdeco-inria's ``save_ply``),
read into :class:`~viewer_py.format.gaussians.Gaussians` and written back.

Reading (binary little endian; one ``vertex`` element; scalar properties of any PLY type):

* position ``x, y, z``;
* colour = clamp(0.5 + C0 * f_dc, 0, 1), C0 = 0.28209479177387814 (the degree-0 spherical
  harmonic; the stream has no view-dependent colour, so ``f_rest_*`` are ignored with a
  warning);
* opacity = sigmoid(``opacity``) (the file stores the logit);
* scales = exp(``scale_0..2``) (the file stores log standard deviations);
* rotation = (``rot_0``, ``rot_1``, ``rot_2``, ``rot_3``) = (w, x, y, z), normalised (a zero
  quaternion becomes the identity, with a warning);
* ``nx, ny, nz`` (unused normals) and any other extra property are ignored;
* rows holding NaN or Inf in a used property are dropped, with a warning.

Writing produces the same layout: ``x y z [nx ny nz] f_dc_0 f_dc_1 f_dc_2 opacity scale_0
scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``, all float32, binary little endian, with
f_dc = (colour - 0.5) / C0, opacity = logit(clamp(opacity, 1e-6, 1 - 1e-6)),
scale = log(max(scale, 1e-30)). ``f_rest`` is absent (the stream carries none); tools that
read the INRIA layout by property name (the reference's ``load_ply`` with degree 0, gsplat,
SuperSplat, aitviewer...) open it. ``normals=True`` adds zero ``nx ny nz`` as the
reference's ``save_ply`` writes them. The header carries no timestamp: the same Gaussians
give the same bytes.
"""
from __future__ import annotations

import logging
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .gaussians import Gaussians

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
OPACITY_EPS = 1e-6  # logit is clamped to opacities in [eps, 1 - eps] when writing
MIN_SCALE = 1e-30

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}

REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


class PlyError(ValueError):
    """The file is not a binary little-endian 3DGS PLY this reader understands; the message
    says what is wrong."""


@dataclass
class PlyHeader:
    format: str
    elements: list[tuple[str, int, list[tuple[str, str]]]]  # (name, count, [(prop, numpy type)])
    comments: list[str]
    data_offset: int

    def element(self, name: str):
        for e in self.elements:
            if e[0] == name:
                return e
        return None


def read_ply_header(data: bytes, source: str = "PLY") -> PlyHeader:
    if not data.startswith(b"ply"):
        raise PlyError(f"{source}: not a PLY file (it must start with 'ply')")
    m = re.search(rb"end_header\r?\n", data[:1 << 20])
    if m is None:
        raise PlyError(f"{source}: no 'end_header' line in the first MiB")
    lines = data[:m.start()].decode("ascii", errors="replace").splitlines()[1:]
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    comments = []
    for ln in lines:
        parts = ln.split()
        if not parts:
            continue
        key = parts[0]
        if key == "format":
            fmt = parts[1] if len(parts) > 1 else ""
        elif key in ("comment", "obj_info"):
            comments.append(ln[len(key):].strip())
        elif key == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise PlyError(f"{source}: bad element line {ln!r}")
            elements.append((parts[1], int(parts[2]), []))
        elif key == "property":
            if not elements:
                raise PlyError(f"{source}: property before any element: {ln!r}")
            if len(parts) >= 2 and parts[1] == "list":
                raise PlyError(f"{source}: list property {ln!r} in element {elements[-1][0]!r}: "
                               "3DGS files have scalar properties only")
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise PlyError(f"{source}: bad property line {ln!r}")
            elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            raise PlyError(f"{source}: unknown header line {ln!r}")
    if fmt != "binary_little_endian":
        raise PlyError(f"{source}: format {fmt!r} is not supported: only binary_little_endian 1.0 "
                       "(what 3DGS training writes)")
    return PlyHeader(fmt, elements, comments, m.end())


def _element_dtype(props) -> np.dtype:
    return np.dtype([(name, "<" + t) for name, t in props])


def read_ply(path: str | os.PathLike) -> Gaussians:
    """An INRIA 3DGS PLY file -> Gaussians (float32; see the module doc for the mapping)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FileNotFoundError(f"{path}: cannot read ({e.strerror or e})") from e
    head = read_ply_header(data, str(path))
    offset = head.data_offset
    vertex = None
    for name, count, props in head.elements:
        dt = _element_dtype(props)
        if name == "vertex":
            vertex = (count, dt, offset)
            break
        offset += count * dt.itemsize  # a fixed-size element before the vertices: skip it
    if vertex is None:
        raise PlyError(f"{path}: no 'vertex' element")
    count, dt, offset = vertex
    need = offset + count * dt.itemsize
    if len(data) < need:
        raise PlyError(f"{path}: truncated: {count} vertices need {need} bytes, the file has {len(data)}")
    missing = [p for p in REQUIRED if p not in dt.names]
    if missing:
        raise PlyError(f"{path}: not a 3DGS PLY: missing properties {', '.join(missing)} "
                       f"(expected {' '.join(REQUIRED)})")
    rest = [p for p in dt.names if p.startswith("f_rest_")]
    if rest:
        degree = int(round(np.sqrt(len(rest) / 3 + 1))) - 1
        warnings.warn(f"{path.name}: {len(rest)} f_rest_* coefficients (SH degree {degree}) ignored: "
                      "the stream carries one view-independent colour per Gaussian (the f_dc term)",
                      stacklevel=2)
    v = np.frombuffer(data, dtype=dt, count=count, offset=offset)

    def cols(names) -> np.ndarray:
        return np.stack([v[n].astype(np.float64) for n in names], axis=1)

    pos = cols(("x", "y", "z"))
    dc = cols(("f_dc_0", "f_dc_1", "f_dc_2"))
    logit = v["opacity"].astype(np.float64)
    log_s = cols(("scale_0", "scale_1", "scale_2"))
    q = cols(("rot_0", "rot_1", "rot_2", "rot_3"))
    finite = (np.isfinite(pos).all(1) & np.isfinite(dc).all(1) & np.isfinite(logit)
              & np.isfinite(log_s).all(1) & np.isfinite(q).all(1))
    if not finite.all():
        warnings.warn(f"{path.name}: {int((~finite).sum())} Gaussians with NaN/Inf values dropped", stacklevel=2)
        pos, dc, logit, log_s, q = pos[finite], dc[finite], logit[finite], log_s[finite], q[finite]
    return gaussians_from_inria(pos, dc, logit, log_s, q, source=path.name)


def gaussians_from_inria(pos, f_dc, opacity_logit, log_scales, quats_wxyz, source: str = "PLY") -> Gaussians:
    """The INRIA parameterisation (raw arrays) -> Gaussians (float32)."""
    pos = np.asarray(pos, np.float64)
    col = np.clip(0.5 + SH_C0 * np.asarray(f_dc, np.float64), 0.0, 1.0)
    with np.errstate(over="ignore"):
        op = 1.0 / (1.0 + np.exp(-np.asarray(opacity_logit, np.float64)))
        scales = np.exp(np.clip(np.asarray(log_scales, np.float64), -80.0, 80.0))
    q = np.asarray(quats_wxyz, np.float64)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    zero = n[:, 0] == 0
    if zero.any():
        warnings.warn(f"{source}: {int(zero.sum())} zero quaternions replaced by the identity", stacklevel=3)
    q = np.where(zero[:, None], np.array([1.0, 0.0, 0.0, 0.0]), q / np.where(n > 0, n, 1.0))
    return Gaussians(pos.astype(np.float32), np.maximum(scales, MIN_SCALE).astype(np.float32),
                     q.astype(np.float32), col.astype(np.float32), op.astype(np.float32))


def inria_arrays(g: Gaussians) -> dict[str, np.ndarray]:
    """Gaussians -> the INRIA parameterisation (float64 arrays): f_dc, opacity (logit),
    log scales, rotations (normalised wxyz)."""
    col = np.asarray(g.colors, np.float64).reshape(-1, 3)
    op = np.clip(np.asarray(g.opacities, np.float64).reshape(-1), OPACITY_EPS, 1.0 - OPACITY_EPS)
    sc = np.maximum(np.asarray(g.scales, np.float64).reshape(-1, 3), MIN_SCALE)
    q = np.asarray(g.rotations, np.float64).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    return {
        "f_dc": (col - 0.5) / SH_C0,
        "opacity": np.log(op) - np.log1p(-op),
        "log_scales": np.log(sc),
        "rotations": q,
    }


def write_ply(path: str | os.PathLike, g: Gaussians, *, normals: bool = False,
              comment: str | None = None) -> Path:
    """Write Gaussians as a binary little-endian INRIA 3DGS PLY (see the module doc);
    returns the path. Deterministic: the same Gaussians give the same bytes."""
    path = Path(path)
    m = len(g)
    a = inria_arrays(g)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else []) + [
        "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
        "rot_0", "rot_1", "rot_2", "rot_3"]
    rec = np.zeros(m, dtype=np.dtype([(n, "<f4") for n in names]))
    pos = np.asarray(g.positions, np.float32).reshape(-1, 3)
    for i, n in enumerate(("x", "y", "z")):
        rec[n] = pos[:, i]
    for i in range(3):
        rec[f"f_dc_{i}"] = a["f_dc"][:, i]
        rec[f"scale_{i}"] = a["log_scales"][:, i]
    rec["opacity"] = a["opacity"]
    for i in range(4):
        rec[f"rot_{i}"] = a["rotations"][:, i]
    lines = ["ply", "format binary_little_endian 1.0"]
    if comment:
        lines += [f"comment {c}" for c in comment.splitlines() if c.strip()]
    lines.append(f"element vertex {m}")
    lines += [f"property float {n}" for n in names]
    lines.append("end_header")
    data = ("\n".join(lines) + "\n").encode("ascii") + rec.tobytes()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


# ---- static scenes as Gaussian maps (tele360 import-ply) ---------------------------------------
# A trained scene has no input views: its Gaussians are not pixel-aligned. To stream it like
# any frame, each Gaussian gets a *slot* (view v, pixel y, x) in N square tiles of S x S
# (N S^2 >= count); the "pixel" is only a slot. Slots are assigned to keep neighbours in
# space neighbours in the canvas (what the video codec's prediction likes): the Gaussians are
# sorted by the 3D Morton (Z-order) code of their position over the scene's bounding box
# (10 bits per axis), cut into N consecutive, equal runs (one per view: each tile holds one
# compact region of the scene), and run k-th Gaussian goes to the tile pixel with the k-th
# smallest 2D Morton code of (y, x). Unused slots at the end of each tile are empty (mask
# False). The cameras are a ring of N virtual cameras around the scene (see ring_cameras).
UP_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}
RING_ELEVATION_DEG = 20.0
RING_FOV_Y_DEG = 40.0


def _spread_bits(v: np.ndarray, dims: int) -> np.ndarray:
    """Spread the bits of v (< 2^10 for dims 3, < 2^16 for dims 2) apart by dims."""
    v = v.astype(np.uint64)
    out = np.zeros_like(v)
    for b in range(16 if dims == 2 else 10):
        out |= ((v >> np.uint64(b)) & np.uint64(1)) << np.uint64(dims * b)
    return out


def morton3(positions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    ext = np.maximum(hi - lo, 1e-12)
    q = np.clip(((np.asarray(positions, np.float64) - lo) / ext * 1023).astype(np.int64), 0, 1023)
    return _spread_bits(q[:, 0], 3) | (_spread_bits(q[:, 1], 3) << np.uint64(1)) | (_spread_bits(q[:, 2], 3) << np.uint64(2))


def morton2_slots(size: int) -> np.ndarray:
    """Pixel indices y * size + x of a size x size tile in 2D Morton order."""
    y, x = np.mgrid[0:size, 0:size]
    code = _spread_bits(x.reshape(-1), 2) | (_spread_bits(y.reshape(-1), 2) << np.uint64(1))
    return np.argsort(code, kind="stable")


def tile_size_for(count: int, views: int) -> int:
    """The smallest even S with views * S * S >= count."""
    s = max(2, int(np.ceil(np.sqrt(max(count, 1) / views))))
    return s + (s % 2)


def scene_bounds(positions: np.ndarray):
    """(centre, radius) of the scene: the centre of the 0.5th..99.5th percentile box of the
    positions (robust to floaters) and half that box's diagonal."""
    p = np.asarray(positions, np.float64)
    lo, hi = np.percentile(p, [0.5, 99.5], axis=0)
    return (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)


def ring_cameras(views: int, size: int, centre, radius: float, up: str = "y",
                 elevation_deg: float = RING_ELEVATION_DEG, fov_y_deg: float = RING_FOV_Y_DEG) -> np.ndarray:
    """(views, 9) stream camera rows: a ring around ``up`` through ``centre``, elevated
    ``elevation_deg``, far enough for a sphere of ``radius`` to fit the field of view;
    camera 0 at azimuth 0 (from +z for up y, as orbit cameras), then every 360/views degrees
    (towards +x for up y)."""
    from ..render.camera import Camera

    if up not in UP_AXES:
        raise ValueError(f"up axis must be one of {', '.join(UP_AXES)}, got {up!r}")
    u = np.array(UP_AXES[up], np.float64)
    # (e1, e2): azimuth 90 and azimuth 0 directions, right-handed with u (e1 x u = e2)
    e2 = {"y": (0, 0, 1), "-y": (0, 0, 1), "z": (0, -1, 0), "-z": (0, 1, 0), "x": (0, 0, 1), "-x": (0, 0, 1)}[up]
    e2 = np.array(e2, np.float64)
    e1 = np.cross(u, e2)
    fov = np.radians(fov_y_deg)
    dist = radius / np.sin(fov / 2) * 1.05
    el = np.radians(elevation_deg)
    rows = []
    c = np.asarray(centre, np.float64)
    for i in range(views):
        az = 2 * np.pi * i / views
        d = np.cos(el) * (np.sin(az) * e1 + np.cos(az) * e2) + np.sin(el) * u
        cam = Camera.look_at(c + dist * d, c, up=tuple(u), fov_y=fov, width=size, height=size)
        rows.append(np.concatenate([cam.rotation, cam.center, cam.fov]))
    return np.asarray(rows, np.float32)


def gaussians_to_maps(g: Gaussians, views: int = 4, size: int | None = None, up: str = "y",
                      frame_index: int = 0, timestamp: float = 0.0):
    """Lay arbitrary Gaussians into ``views`` tiles of ``size`` x ``size`` (see above) ->
    (GaussianMaps, slot order): ``order[k]`` is the input row held by the k-th valid pixel
    in decode order (view-major, row-major)."""
    from .maps import GaussianMaps

    m = len(g)
    if m == 0:
        raise ValueError("no Gaussians to lay out")
    if views < 1 or views > 64:
        raise ValueError(f"views must be in 1..64, got {views}")
    s = tile_size_for(m, views) if size is None else int(size)
    if s % 2:
        raise ValueError(f"tile size must be even (4:2:0 video carriers), got {s}")
    if views * s * s < m:
        raise ValueError(f"{views} tiles of {s}x{s} hold {views * s * s} Gaussians, the scene has {m}: "
                         f"use --size {tile_size_for(m, views)} or more views")
    pos = np.asarray(g.positions, np.float64)
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    by_space = np.argsort(morton3(pos, lo, hi), kind="stable")
    slots = morton2_slots(s)
    mask = np.zeros((views, s * s), bool)
    src = np.full((views, s * s), -1, np.int64)
    for v, run in enumerate(np.array_split(by_space, views)):
        px = slots[:len(run)]
        mask[v, px] = True
        src[v, px] = run
    flat_src = src.reshape(-1)
    valid = flat_src >= 0
    rows = flat_src[valid]

    def grid(arr, c, fill=0.0):
        out = np.full((views * s * s, c) if c else (views * s * s,), fill, np.float32)
        out[valid] = np.asarray(arr, np.float32)[rows]
        return out.reshape((views, s, s, c) if c else (views, s, s))

    rot = grid(g.rotations, 4)
    rot[~mask.reshape(views, s, s)] = (1, 0, 0, 0)
    sc = grid(g.scales, 3)
    sc[~mask.reshape(views, s, s)] = 1.0
    centre, radius = scene_bounds(pos)
    maps = GaussianMaps(grid(g.positions, 3), sc, rot, grid(g.colors, 3), grid(g.opacities, 0),
                        mask.reshape(views, s, s), ring_cameras(views, s, centre, radius, up),
                        frame_index=frame_index, timestamp=timestamp)
    return maps, rows
