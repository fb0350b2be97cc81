"""Splat rendering: projection (hand-computed cases, gsplat's pure-torch oracle), the numpy
reference rasterizer, and the moderngl renderer against it (PSNR), orientation,
determinism and edge cases. Images are 64..192 px so the file runs in seconds on 2 cores."""
from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from viewer_py.format.gaussians import Gaussians
from viewer_py.format.ply import read_ply
from viewer_py.render.camera import Camera
from viewer_py.render.projection import (
    NEAR_PLANE, argsort_u32_stable, covariance_3d, depth_keys, project, sort_back_to_front,
)
from viewer_py.render.reference import psnr, quantize, render_reference

# ---------------------------------------------------------------------------------------
# helpers


def ident_camera(width=100, height=80, fov_x=math.radians(60), fov_y=None):
    """Camera at the origin looking down +z, camera axes = world axes."""
    if fov_y is None:
        fov_y = 2 * math.atan(math.tan(fov_x / 2) * height / width)
    return Camera(np.array([1.0, 0, 0, 0]), np.zeros(3), (fov_x, fov_y), width, height)


def make(pos, scales, rots=None, colors=None, opac=None, dtype=np.float32) -> Gaussians:
    """Gaussians from broadcastable arrays; dtype float64 for the hand-computed cases (the
    stream's arrays are float32, whose rounding would blur exact expectations)."""
    pos = np.asarray(pos, dtype=dtype).reshape(-1, 3)
    m = pos.shape[0]
    scales = np.broadcast_to(np.asarray(scales, dtype=dtype), (m, 3)).copy()
    if rots is None:
        rots = np.tile(np.array([1, 0, 0, 0], dtype=dtype), (m, 1))
    if colors is None:
        colors = np.ones((m, 3), dtype=dtype)
    if opac is None:
        opac = np.full(m, 0.9, dtype=dtype)
    return Gaussians(pos, scales, np.asarray(rots, dtype=dtype).reshape(m, 4),
                     np.broadcast_to(np.asarray(colors, dtype=dtype), (m, 3)).copy(),
                     np.broadcast_to(np.asarray(opac, dtype=dtype), (m,)).copy())


def random_quats(rng, m):
    q = rng.normal(size=(m, 4))
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def scene_random(rng, m=2500):
    return make(rng.normal(size=(m, 3)) * 0.8, np.exp(rng.uniform(-4.5, -2.0, size=(m, 3))),
                random_quats(rng, m), rng.uniform(size=(m, 3)), rng.uniform(0.05, 1.0, size=m))


def scene_thin(rng, m=1500):
    """Needles (one long axis) and flakes (one tiny axis), seen from all angles."""
    s = np.exp(rng.uniform(-7, -5, size=(m, 3)))
    long_axis = rng.integers(0, 3, size=m)
    s[np.arange(m), long_axis] = np.exp(rng.uniform(-2.5, -1.2, size=m))
    flakes = rng.uniform(size=m) < 0.5
    other = (long_axis + 1) % 3
    s[flakes, other[flakes]] = np.exp(rng.uniform(-2.5, -1.2, size=flakes.sum()))
    return make(rng.normal(size=(m, 3)) * 0.7, s, random_quats(rng, m),
                rng.uniform(size=(m, 3)), rng.uniform(0.3, 1.0, size=m))


def scene_near(rng, cam: Camera, m=600):
    """Gaussians close to the camera: some straddle the near plane (centre z in 0.1..0.35),
    some sit outside the 1.3 tan(fov/2) clamp but reach into the picture."""
    z = np.concatenate([rng.uniform(0.1, 0.35, m // 3), rng.uniform(0.35, 2.0, m - m // 3)])
    tx, ty = math.tan(cam.fov[0] / 2), math.tan(cam.fov[1] / 2)
    sx = rng.uniform(-1.8, 1.8, m) * tx  # up to 1.8 tan: beyond the 1.3 clamp
    sy = rng.uniform(-1.8, 1.8, m) * ty
    p_cam = np.stack([sx * z, sy * z, z], axis=1)
    r = cam.cam_to_world
    pos = p_cam @ r.T + cam.center
    scales = np.exp(rng.uniform(-4.0, -2.0, size=(m, 3))) * z[:, None] * 2
    return make(pos, scales, random_quats(rng, m), rng.uniform(size=(m, 3)), rng.uniform(0.2, 1.0, size=m))


def scene_disc(rng, m=12000):
    """A dense surface: flat, opaque Gaussians tangent to a tilted disc of radius 1."""
    r = np.sqrt(rng.uniform(size=m))
    th = rng.uniform(0, 2 * np.pi, m)
    p = np.stack([r * np.cos(th), r * np.sin(th), rng.normal(scale=0.002, size=m)], axis=1)
    tilt = math.radians(35)
    rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    pos = p @ rx.T
    # rotation taking local z (the thin axis) to the disc normal, plus a random spin in-plane
    spin = rng.uniform(0, np.pi, m)
    half = tilt / 2
    # q = q_tilt(x axis) * q_spin(z axis)
    qt = np.array([math.cos(half), math.sin(half), 0, 0])
    qs = np.stack([np.cos(spin / 2), np.zeros(m), np.zeros(m), np.sin(spin / 2)], axis=1)
    w1, x1, y1, z1 = qt
    w2, x2, y2, z2 = qs.T
    q = np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)
    s = np.stack([rng.uniform(0.01, 0.03, m), rng.uniform(0.005, 0.02, m), np.full(m, 1e-4)], axis=1)
    col = np.stack([0.5 + 0.5 * np.cos(3 * th), 0.5 + 0.5 * r, 0.3 + 0.2 * np.sin(5 * r)], axis=1)
    return make(pos, s, q, np.clip(col, 0, 1), rng.uniform(0.6, 1.0, size=m))


@pytest.fixture(scope="module")
def gl():
    """SplatRenderer factory; fails (not skips) when no GL context can be made: this
    machine kind has Mesa's EGL (libegl1, libegl-mesa0, libgl1-mesa-dri)."""
    from viewer_py.render.gl_renderer import RendererUnavailable, SplatRenderer

    made = []

    def factory(w, h, background=(0.0, 0.0, 0.0)):
        try:
            r = SplatRenderer(w, h, background=background)
        except RendererUnavailable as e:
            pytest.fail(f"GL renderer unavailable: {e}")
        made.append(r)
        return r

    yield factory
    for r in made:
        r.release()


# ---------------------------------------------------------------------------------------
# projection: hand-computed cases


def test_projection_isotropic_on_axis():
    cam = ident_camera(100, 80, fov_x=math.radians(90))  # fx = 50
    fx, fy = cam.focal
    assert fx == pytest.approx(50.0)
    s, z = 0.1, 5.0
    p = project(make([[0, 0, z]], [s, s, s], dtype=np.float64), cam)
    assert p.valid[0]
    np.testing.assert_allclose(p.means2d[0], [50.0, 40.0])  # the image centre (W/2, H/2)
    assert p.depths[0] == pytest.approx(z)
    var = (fx * s / z) ** 2 + 0.3
    vary = (fy * s / z) ** 2 + 0.3
    np.testing.assert_allclose(p.cov2d[0], [var, 0.0, vary], atol=1e-12)
    np.testing.assert_allclose(p.conics[0], [1 / var, 0.0, 1 / vary], rtol=1e-12)
    mid = 0.5 * (var + vary)
    lam = mid + math.sqrt(max(0.1, mid * mid - var * vary))  # the reference's 0.1 floor
    assert p.radii[0] == math.ceil(3 * math.sqrt(lam))


def test_projection_off_axis_mean_and_jacobian():
    cam = ident_camera(100, 100, fov_x=math.radians(90))  # fx = fy = 50, tan = 1
    # depth-only extent: cov2d_xx = (fx x / z^2)^2 sz^2 + 0.3
    x, y, z, sz = 0.6, -0.4, 2.0, 0.2
    p = project(make([[x, y, z]], [1e-9, 1e-9, sz], dtype=np.float64), cam)
    np.testing.assert_allclose(p.means2d[0], [50 * x / z + 50, 50 * y / z + 50])
    jx, jy = -50 * x / z**2, -50 * y / z**2
    np.testing.assert_allclose(p.cov2d[0], [jx * jx * sz * sz + 0.3, jx * jy * sz * sz, jy * jy * sz * sz + 0.3],
                               rtol=1e-9)
    a, b, c = p.cov2d[0]
    det = a * c - b * b
    np.testing.assert_allclose(p.conics[0], [c / det, -b / det, a / det], rtol=1e-9)


def test_projection_jacobian_clamp():
    cam = ident_camera(100, 100, fov_x=math.radians(90))  # tan = 1, clamp at |x/z| = 1.3
    x, z, sz = 2.0 * 3.0, 3.0, 0.2  # x/z = 2 > 1.3
    p = project(make([[x, 0, z]], [1e-9, 1e-9, sz], dtype=np.float64), cam)
    # the mean is NOT clamped (it is off-screen), only J's tx is
    assert p.means2d[0, 0] == pytest.approx(50 * 2.0 + 50)
    jx = -50 * (1.3 * z) / z**2
    assert p.cov2d[0, 0] == pytest.approx(jx * jx * sz * sz + 0.3, rel=1e-9)
    # y inside the clamp is untouched; y beyond it (negative side) clamps to -1.3
    p2 = project(make([[0, -1.5 * z, z]], [1e-9, 1e-9, sz], dtype=np.float64), cam)
    jy = -50 * (-1.3 * z) / z**2
    assert p2.cov2d[0, 2] == pytest.approx(jy * jy * sz * sz + 0.3, rel=1e-9)
    assert p2.cov2d[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_projection_rotation_swaps_axes():
    cam = ident_camera(100, 100, fov_x=math.radians(90))
    a, b, z = 0.3, 0.05, 4.0
    h = math.sqrt(0.5)
    rot90z = [h, 0, 0, h]  # 90 degrees about z: local x -> camera y
    p = project(make([[0, 0, z]], [a, b, 1e-6], rots=[rot90z], dtype=np.float64), cam)
    np.testing.assert_allclose(p.cov2d[0], [(50 * b / z) ** 2 + 0.3, 0.0, (50 * a / z) ** 2 + 0.3], atol=1e-9)
    # 45 degrees about z gives the off-diagonal term (a^2 - b^2)/2 scaled
    q45 = [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)]
    p = project(make([[0, 0, z]], [a, b, 1e-6], rots=[q45], dtype=np.float64), cam)
    k = (50 / z) ** 2
    np.testing.assert_allclose(p.cov2d[0], [k * (a * a + b * b) / 2 + 0.3, k * (a * a - b * b) / 2,
                                            k * (a * a + b * b) / 2 + 0.3], rtol=1e-9)


def test_covariance_3d_is_r_s_st_rt():
    rng = np.random.default_rng(1)
    q = random_quats(rng, 5).astype(np.float64)
    s = rng.uniform(0.1, 2, size=(5, 3))
    cov = covariance_3d(s, q)
    from viewer_py.render.camera import quat_to_matrix
    for i in range(5):
        r = quat_to_matrix(q[i])
        np.testing.assert_allclose(cov[i], r @ np.diag(s[i] ** 2) @ r.T, atol=1e-12)
    # an unnormalised quaternion is normalised first
    np.testing.assert_allclose(covariance_3d(s[:1], 3 * q[:1]), cov[:1], atol=1e-12)


def test_projection_near_plane_and_behind():
    cam = ident_camera(64, 64)
    g = make([[0, 0, NEAR_PLANE], [0, 0, NEAR_PLANE + 1e-4], [0, 0, -1.0], [0, 0, 0.0]], [0.01] * 3,
             dtype=np.float64)
    p = project(g, cam)
    assert list(p.valid) == [False, True, False, False]
    assert list(p.radii[~p.valid]) == [0, 0, 0]
    assert NEAR_PLANE == 0.2


def test_projection_general_camera():
    cam = Camera.look_at(eye=(0, 1, 4), target=(0, 1, 0), width=96, height=64)
    g = make([[0, 1, 0], [1, 1, 0], [0, 2, 0]], [0.05] * 3)
    p = project(g, cam)
    np.testing.assert_allclose(p.means_view[0], [0, 0, 4], atol=1e-9)
    np.testing.assert_allclose(p.means_view[1], [1, 0, 4], atol=1e-9)   # world +x: camera right
    np.testing.assert_allclose(p.means_view[2], [0, -1, 4], atol=1e-9)  # world up: camera -y
    np.testing.assert_allclose(p.means2d[0], [48, 32], atol=1e-9)
    fx, fy = cam.focal
    np.testing.assert_allclose(p.means2d[1], [48 + fx / 4, 32], atol=1e-9)
    np.testing.assert_allclose(p.means2d[2], [48, 32 - fy / 4], atol=1e-9)


def test_projection_screen_cull_and_float32():
    cam = ident_camera(64, 64, fov_x=math.radians(90))  # fx = 32
    # tiny splats (radius 3 px) left of the image: u = -2.4 still reaches the first pixel
    # centre (0.5), u = -2.6 does not
    g = make([[(-2.4 - 32) / 32, 0, 1.0], [(-2.6 - 32) / 32, 0, 1.0]], [0.001] * 3)
    p = project(g, cam)
    assert list(p.radii) == [3, 0] and list(p.valid) == [True, False]
    rng = np.random.default_rng(2)
    g = scene_random(rng, 500)
    cam = Camera.orbit(20, 10, 4, width=128, height=96)
    p64 = project(g, cam)
    p32 = project(g, cam, dtype=np.float32)
    assert p32.means2d.dtype == np.float32
    v = p64.valid & p32.valid
    assert v.sum() > 400
    np.testing.assert_allclose(p32.means2d[v], p64.means2d[v], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(p32.conics[v], p64.conics[v], rtol=2e-3, atol=1e-5)


def test_sort_back_to_front_keys_and_ties():
    d = np.array([1.0, 3.0, 2.0, 3.0, -1.0, 0.0, 1.0, 1e-30, 5e5], dtype=np.float64)
    k = depth_keys(d)
    assert k.dtype == np.uint32
    # keys order exactly as the float32 values
    f = d.astype(np.float32)
    for i in range(len(d)):
        for j in range(len(d)):
            assert (k[i] < k[j]) == (f[i] < f[j])
    order = sort_back_to_front(d)
    assert list(order) == [8, 3, 1, 2, 6, 0, 7, 5, 4]  # ties: higher index first (drawn behind)
    # reverse of a stable ascending sort = the reference's front-to-back order reversed
    assert list(order[::-1]) == list(np.argsort(f, kind="stable"))
    assert sort_back_to_front(np.zeros(0)).shape == (0,)
    # the two-digit radix argsort equals numpy's stable argsort on many ties
    rng = np.random.default_rng(5)
    keys = rng.integers(0, 2**32, size=20000, dtype=np.uint64).astype(np.uint32)
    keys[::3] = keys[1::3][: len(keys[::3])]  # plenty of equal keys
    keys[:100] = np.uint32(0x12340000) + rng.integers(0, 3, 100).astype(np.uint32)
    np.testing.assert_array_equal(argsort_u32_stable(keys), np.argsort(keys, kind="stable"))


def test_draw_keys_contract():
    """docs/VIEWER.md "Draw order": 16-bit keys over the drawn depth range, ties (closer than
    a key step) in descending index; exact float32 order while the range fits the key."""
    from viewer_py.render.projection import DRAW_KEY_MAX, draw_key_shift, draw_keys
    assert draw_key_shift(DRAW_KEY_MAX) == 0 and draw_key_shift(DRAW_KEY_MAX + 1) == 1
    assert all((r >> draw_key_shift(r)) <= DRAW_KEY_MAX for r in (65535, 131069, 131070, 2**31, 2**32 - 1))
    d = np.array([1.0, np.nextafter(np.float32(1), np.float32(0)), 100.0, 50.0], np.float32)
    q = draw_keys(d)
    assert q.dtype == np.uint16 and q[2] == 0 and q.max() <= DRAW_KEY_MAX
    assert q[0] == q[1]  # 1.0 and the float below it: far closer than a key step (1/65535 of the range)
    assert list(sort_back_to_front(d)) == [2, 3, 1, 0]  # the tie: higher index first (drawn behind)
    # a narrow range: shift 0, keys = the float32 bit distance to the farthest splat
    near = np.float32(3.0) + np.arange(5, dtype=np.float32) * np.float32(2.4e-7)
    qn = draw_keys(near)
    assert list(qn.astype(int)) == list((depth_keys(near).max() - depth_keys(near)).astype(int))
    assert list(sort_back_to_front(near)) == [4, 3, 2, 1, 0]


# ---------------------------------------------------------------------------------------
# the reference rasterizer itself


def test_reference_single_gaussian_exact_value():
    cam = ident_camera(32, 32, fov_x=math.radians(90))  # fx = 16
    g = make([[0, 0, 2.0]], [0.25, 0.25, 0.25], colors=[[1.0, 0.5, 0.25]], opac=[0.8], dtype=np.float64)
    rgb, alpha, _ = render_reference(g, cam, background=(0, 0, 1))
    p = project(g, cam)
    var = p.cov2d[0, 0]
    for (i, j) in [(16, 16), (18, 15), (10, 20)]:
        d2 = (i + 0.5 - 16) ** 2 + (j + 0.5 - 16) ** 2
        a = min(0.99, 0.8 * math.exp(-0.5 * d2 / var))
        if a < 1 / 255 or max(abs(i + 0.5 - 16), abs(j + 0.5 - 16)) > p.radii[0]:
            a = 0.0
        np.testing.assert_allclose(rgb[j, i], [a, 0.5 * a, 0.25 * a + (1 - a)], atol=1e-12)
        assert alpha[j, i] == pytest.approx(a, abs=1e-12)


def test_reference_modes_agree_and_termination_small():
    rng = np.random.default_rng(3)
    g = scene_disc(rng, 3000)
    cam = Camera.orbit(0, 10, 2.6, width=64, height=64)
    a, _, a8 = render_reference(g, cam, background=(1, 1, 1))
    b, _, b8 = render_reference(g, cam, background=(1, 1, 1), mode="front_to_back")
    assert np.abs(a - b).max() < 0.01  # bounded by the transmittance at termination
    assert psnr(a8, b8) > 50


# ---------------------------------------------------------------------------------------
# GL renderer vs reference


def _compare(gl, g, cam, background, min_psnr=40.0):
    r = gl(cam.width, cam.height, background)
    img = r.render(g, cam)
    rgba = r.render_float(g, cam)
    ref_rgb, ref_a, ref8 = render_reference(g, cam, background=background)
    p8 = psnr(img, ref8)
    pf = psnr(rgba[..., :3], ref_rgb)
    pa = psnr(rgba[..., 3], ref_a)
    assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
    assert rgba.shape == (cam.height, cam.width, 4) and rgba.dtype == np.float32
    assert p8 >= min_psnr and pf >= min_psnr and pa >= min_psnr, (p8, pf, pa)
    # the picture is not trivially empty
    assert (ref_a > 0.1).mean() > 0.02
    return p8


def test_gl_matches_reference_random(gl):
    rng = np.random.default_rng(10)
    _compare(gl, scene_random(rng), Camera.orbit(30, 15, 4.5, width=128, height=96), (0.1, 0.2, 0.3))


def test_gl_matches_reference_thin(gl):
    rng = np.random.default_rng(11)
    _compare(gl, scene_thin(rng), Camera.orbit(-60, 40, 4.0, width=112, height=128), (0.0, 0.0, 0.0))


def test_gl_matches_reference_near(gl):
    rng = np.random.default_rng(12)
    cam = Camera.orbit(70, -20, 3.0, width=96, height=96)
    g = scene_near(rng, cam)
    p = project(g, cam)
    z = p.depths
    assert ((z > 0.1) & (z <= NEAR_PLANE)).any() and ((z > NEAR_PLANE) & (z < 0.35)).any()
    lim = 1.3 * math.tan(cam.fov[0] / 2)
    assert (p.valid & (np.abs(p.means_view[:, 0] / z) > lim)).any()  # clamped ones are drawn
    _compare(gl, g, cam, (1.0, 1.0, 1.0))


def test_gl_matches_reference_dense_disc(gl):
    rng = np.random.default_rng(13)
    _compare(gl, scene_disc(rng), Camera.orbit(15, 25, 2.6, width=160, height=144), (0.2, 0.2, 0.2))


def test_gl_matches_reference_trained_donut(gl, test_assets):
    """A real trained 3DGS scene (45,624 Gaussians, tests/assets)."""
    g = read_ply(test_assets / "donut_3dgs.ply")
    assert len(g) == 45624
    ctr = np.median(g.positions, axis=0)
    cam = Camera.look_at(ctr + np.array([0.0, -0.3, 0.2]), ctr, up=(0, 0, 1), width=128, height=128)
    _compare(gl, g, cam, (1.0, 1.0, 1.0))


def test_gl_performer_matches_ground_truth(gl):
    """The synthetic performer's Gaussian maps, rendered from its own camera, look like its
    independent ray caster's picture (checks camera, pixel and orientation conventions
    end to end); upside down they clearly do not."""
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    g = Gaussians.from_maps(perf.frame(0))
    cam = perf.camera(0)
    img = gl(cam.width, cam.height).render(g, cam)
    gt = np.asarray(perf.ground_truth(0, cam))[..., :3]
    good, flipped = psnr(img, gt), psnr(img[::-1], gt)
    assert good > 20 and good > flipped + 3, (good, flipped)
    _, _, ref8 = render_reference(g, cam)
    assert psnr(img, ref8) >= 40


def test_gl_single_gaussian_centroid_is_pixel_centre_convention(gl):
    """A splat whose mean sits at (40.5, 21.5), the centre of pixel (column 40, row 21),
    must peak in that pixel, be point-symmetric about it, and have its alpha-weighted
    centroid (over pixel centres i + 0.5) at the mean; one at (20, 30), a pixel corner,
    must be point-symmetric about that corner."""
    cam = ident_camera(64, 48, fov_x=math.radians(90))  # fx = fy = 32
    fx, fy = cam.focal
    z = 3.0
    r = gl(64, 48)
    ys, xs = np.mgrid[0:48, 0:64] + 0.5
    for (u, v) in [(40.5, 21.5), (20.0, 30.0)]:
        g = make([[(u - 32) * z / fx, (v - 24) * z / fy, z]], [0.15] * 3, opac=[0.9])
        a = r.render_float(g, cam)[..., 3].astype(np.float64)
        assert (a * xs).sum() / a.sum() == pytest.approx(u, abs=1e-3)
        assert (a * ys).sum() / a.sum() == pytest.approx(v, abs=1e-3)
        # point symmetry: pixel centre c <-> 2 mean - c, i.e. column i <-> 2u - 1 - i
        i0, j0 = int(2 * u - 1), int(2 * v - 1)
        js = np.arange(max(0, j0 - 47), min(48, j0 + 1))
        is_ = np.arange(max(0, i0 - 63), min(64, i0 + 1))
        sub = a[np.ix_(js, is_)]
        mirror = a[np.ix_(j0 - js, i0 - is_)]
        np.testing.assert_allclose(sub, mirror, atol=2e-6)
    # the first splat peaks in its own pixel
    g = make([[(40.5 - 32) * z / fx, (21.5 - 24) * z / fy, z]], [0.15] * 3, opac=[0.9])
    a = r.render_float(g, cam)[..., 3]
    assert np.unravel_index(np.argmax(a), a.shape) == (21, 40)


def test_gl_orientation(gl):
    """Camera +x appears to the right, camera +y (down) appears below; with a y-up world
    orbit camera, world +y appears at the top."""
    cam = ident_camera(64, 64)
    r = gl(64, 64)
    right = r.render(make([[0.5, 0, 3]], [0.1] * 3, colors=[[1, 0, 0]]), cam)
    cols = np.nonzero(right[..., 0].max(axis=0) > 128)[0]
    assert cols.min() > 32
    below = r.render(make([[0, 0.5, 3]], [0.1] * 3, colors=[[0, 1, 0]]), cam)
    rows = np.nonzero(below[..., 1].max(axis=1) > 128)[0]
    assert rows.min() > 32
    top = r.render(make([[0, 0.6, 0]], [0.1] * 3), Camera.orbit(0, 0, 3, width=64, height=64))
    rows = np.nonzero(top[..., 0].max(axis=1) > 128)[0]
    assert rows.max() < 32


def test_gl_depth_order(gl):
    """A red splat in front of a blue one covers it, whatever the input order."""
    cam = ident_camera(64, 64)
    r = gl(64, 64)
    front = make([[0, 0, 2]], [0.2] * 3, colors=[[1, 0, 0]], opac=[0.99])
    back = make([[0, 0, 4]], [0.4] * 3, colors=[[0, 0, 1]], opac=[0.99])
    for parts in ([front, back], [back, front]):
        img = r.render(Gaussians.concat(parts), cam)
        assert img[32, 32, 0] > 240 and img[32, 32, 2] < 10
    # equal depths: the lower index is in front (the reference's stable front-to-back order)
    tie = make([[0, 0, 3], [0, 0, 3]], [0.3] * 3, colors=[[1, 0, 0], [0, 0, 1]], opac=[0.99, 0.99])
    img = r.render(tie, cam)
    assert img[32, 32, 0] > 240 and img[32, 32, 2] < 10
    _, _, ref8 = render_reference(tie, cam)
    assert img.tobytes() == ref8.tobytes()


def test_gl_deterministic(gl):
    rng = np.random.default_rng(14)
    g = scene_random(rng, 4000)
    cam = Camera.orbit(-20, 5, 4, width=128, height=128)
    r = gl(128, 128, (0.5, 0.5, 0.5))
    a = r.render(g, cam)
    b = r.render(g, cam)
    c = gl(128, 128, (0.5, 0.5, 0.5)).render(g, cam)
    assert a.tobytes() == b.tobytes() == c.tobytes()
    assert r.render_float(g, cam).tobytes() == r.render_float(g, cam).tobytes()
    assert set(r.last_timings) >= {"project", "sort", "draw"}
    assert all(v >= 0 for v in r.last_timings.values())


def test_gl_empty_and_culled_render_background(gl):
    bg = (0.25, 0.5, 1.0)
    r = gl(64, 48, bg)
    cam = ident_camera(64, 48)
    expect = quantize(np.broadcast_to(np.asarray(bg), (48, 64, 3)))
    empty = make(np.zeros((0, 3)), [0.1] * 3)
    assert len(empty) == 0
    assert r.render(empty, cam).tobytes() == expect.tobytes()
    assert r.last_count == 0
    rgba = r.render_float(empty, cam)
    assert (rgba[..., 3] == 0).all()
    behind = make([[0, 0, -2], [0, 0, 0.1]], [0.5] * 3)
    assert r.render(behind, cam).tobytes() == expect.tobytes()
    faint = make([[0, 0, 2]], [0.5] * 3, opac=[0.5 / 255])  # alpha < 1/255 everywhere
    assert r.render(faint, cam).tobytes() == expect.tobytes()


def test_gl_camera_size_mismatch(gl):
    r = gl(64, 64)
    with pytest.raises(ValueError, match="resized"):
        r.render(make([[0, 0, 2]], [0.1] * 3), ident_camera(32, 32))


def test_renderer_unavailable_message(monkeypatch):
    import moderngl

    from viewer_py.render import gl_renderer

    def boom(*a, **k):
        raise Exception("libEGL.so: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(moderngl, "create_standalone_context", boom)
    with pytest.raises(gl_renderer.RendererUnavailable) as ei:
        gl_renderer.SplatRenderer(16, 16)
    msg = str(ei.value)
    for word in ("libEGL", "libegl1", "libgl1-mesa-dri", "libegl-mesa0"):
        assert word in msg


def test_shader_files_found():
    from viewer_py.render.gl_renderer import shader_dir
    d = shader_dir()
    for name in ("splat.vert", "splat.frag"):
        text = (d / name).read_text()
        assert "shaders/wgsl" in text and "projection.py" in text


# ---------------------------------------------------------------------------------------
# independent oracle: gsplat's pure-torch projection (CPU)


def _load_gsplat_torch_impl():
    """gsplat.cuda._torch_impl without running gsplat/__init__ (which imports the CUDA
    wrappers): load that one file, which needs only torch and typing_extensions."""
    pytest.importorskip("torch", reason="torch not installed (pip install torch==2.13.0 gsplat==1.5.3)")
    spec = importlib.util.find_spec("gsplat")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("gsplat not installed (pip install torch==2.13.0 gsplat==1.5.3)")
    import pathlib
    path = pathlib.Path(spec.submodule_search_locations[0]) / "cuda" / "_torch_impl.py"
    if not path.is_file():
        pytest.skip(f"gsplat has no {path}")
    mspec = importlib.util.spec_from_file_location("_gsplat_torch_impl", path)
    mod = importlib.util.module_from_spec(mspec)
    mspec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("seed", [0, 1])
def test_projection_matches_gsplat_torch(seed):
    ti = _load_gsplat_torch_impl()
    import torch

    rng = np.random.default_rng(100 + seed)
    cam = Camera.orbit(25 + 40 * seed, 10, 3.0, width=160, height=120)
    g = Gaussians.concat([scene_random(rng, 3000), scene_near(rng, cam, 600), scene_thin(rng, 500)])
    ours = project(g, cam, dtype=np.float64)

    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64))
    fx, fy = cam.focal
    ks = t([[[fx, 0, cam.width / 2], [0, fy, cam.height / 2], [0, 0, 1]]])
    covars, _ = ti._quat_scale_to_covar_preci(t(g.rotations), t(g.scales), compute_covar=True,
                                              compute_preci=False)
    radii, means2d, depths, conics, _ = ti._fully_fused_projection(
        t(g.positions), covars, t(cam.world_to_cam[None]), ks, cam.width, cam.height,
        eps2d=0.3, near_plane=NEAR_PLANE)
    radii, means2d, depths, conics = (x[0].numpy() for x in (radii, means2d, depths, conics))

    np.testing.assert_allclose(ours.depths, depths, rtol=1e-12, atol=1e-12)
    front = ours.depths > NEAR_PLANE
    gs_valid = (radii > 0).any(axis=1)
    assert not (gs_valid & ~front).any()  # same near plane
    v = ours.valid
    assert v.sum() > 3000
    np.testing.assert_allclose(ours.means2d[v], means2d[v], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(ours.conics[v], conics[v], rtol=1e-8, atol=1e-10)
    # gsplat's radii are per axis, 3.33 sigma of the marginal variance: convert ours
    both = v & gs_valid
    assert both.sum() > 0.9 * v.sum()
    rx = np.ceil(3.33 * np.sqrt(ours.cov2d[both, 0]))
    ry = np.ceil(3.33 * np.sqrt(ours.cov2d[both, 2]))
    np.testing.assert_array_equal(np.stack([rx, ry], 1), radii[both])
    # the clamp (1.3 tan) was exercised: some valid Gaussians lie outside it
    lim = 1.3 * math.tan(cam.fov[0] / 2)
    assert (v & (np.abs(ours.means_view[:, 0] / ours.depths) > lim)).any()


def test_two_renderers_in_one_process_do_not_disturb_each_other():
    """Each SplatRenderer makes its own GL context current while it draws."""
    from viewer_py.render.gl_renderer import SplatRenderer
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    g = Gaussians.from_maps(perf.frame(0))
    cam = Camera.orbit(30, 10, 3.0, target=perf.center(), width=96, height=96)
    a = SplatRenderer(96, 96)
    b = SplatRenderer(128, 128)  # created last: its context is the current one
    from_a = a.render(g, cam)
    b.render(g, cam.resized(128, 128))
    _, _, want = render_reference(g, cam, (0, 0, 0))
    assert psnr(from_a, want) >= 40
    assert np.array_equal(a.render(g, cam), from_a)
    a.release()
    b.release()
