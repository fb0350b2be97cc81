"""The synthetic performer (viewer_py/synth): the embedded default data source."""
from __future__ import annotations

import math

import numpy as np
import pytest

from viewer_py.format.maps import GaussianMaps, iter_maps_folder, list_maps_folder
from viewer_py.render.camera import Camera, quat_to_matrix
from viewer_py.synth.performer import (
    COS_MIN,
    FOOTPRINT,
    SyntheticPerformer,
    matrices_to_quats,
    write_sequence,
)
from viewer_py.synth.profiles import PROFILES, Profile, get_profile


@pytest.fixture(scope="module")
def tiny():
    return SyntheticPerformer("tiny")


@pytest.fixture(scope="module")
def frame0(tiny):
    return tiny.frame(0)


def _quat_rows_to_matrices(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (q[:, i].astype(np.float64) for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


# ---- profiles -------------------------------------------------------------------------
def test_profiles():
    assert PROFILES["tiny"] == Profile(views=2, width=64, height=64, fps=30)
    assert PROFILES["default"] == Profile(4, 512, 512, 30)
    assert PROFILES["paper"] == Profile(6, 1024, 1024, 30)
    assert get_profile("paper") is PROFILES["paper"]
    p = Profile(3, 32, 48, 24)
    assert get_profile(p) is p
    with pytest.raises(Exception):
        PROFILES["tiny"].views = 3  # frozen
    with pytest.raises(ValueError) as e:
        get_profile("huge")
    for name in PROFILES:
        assert name in str(e.value)
    with pytest.raises(ValueError):
        Profile(0, 64, 64, 30)


# ---- frames -----------------------------------------------------------------------------
def test_shapes_dtypes_validate(tiny, frame0):
    p = tiny.profile
    n, h, w = p.views, p.height, p.width
    m = frame0
    assert isinstance(m, GaussianMaps)
    assert m.positions.shape == (n, h, w, 3) and m.positions.dtype == np.float32
    assert m.scales.shape == (n, h, w, 3) and m.scales.dtype == np.float32
    assert m.rotations.shape == (n, h, w, 4) and m.rotations.dtype == np.float32
    assert m.colors.shape == (n, h, w, 3) and m.colors.dtype == np.float32
    assert m.opacities.shape == (n, h, w) and m.opacities.dtype == np.float32
    assert m.mask.shape == (n, h, w) and m.mask.dtype == np.bool_
    assert m.cameras.shape == (n, 9) and m.cameras.dtype == np.float32
    assert m.frame_index == 0 and m.timestamp == 0.0
    m.validate()
    f7 = tiny.frame(7)
    f7.validate()
    assert f7.frame_index == 7 and f7.timestamp == pytest.approx(7 / p.fps)
    np.testing.assert_array_equal(f7.cameras, tiny.cameras())


def test_values(frame0):
    m = frame0.mask
    q = frame0.rotations[m]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    assert (q[:, 0] >= 0).all()
    s = frame0.scales[m]
    assert (s > 0).all()
    assert (s[:, 2] < s[:, 1]).all() and (s[:, 1] <= s[:, 0] + 1e-9).all()  # flat discs
    o = frame0.opacities[m]
    assert (o >= 0.95).all() and (o <= 1.0).all()
    c = frame0.colors[m]
    assert (c >= 0).all() and (c <= 1).all()
    y = frame0.positions[m][:, 1]
    assert y.min() > -1e-3 and y.min() < 0.1  # stands on the floor
    assert 1.65 < y.max() < 1.8  # about 1.75 tall


def test_determinism(tiny):
    first = tiny.frame(0)  # (not the fixture: validate() renormalises its quaternions)
    again = SyntheticPerformer("tiny").frame(0)
    for name in GaussianMaps.ARRAYS:
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name), err_msg=name)
    a = tiny.frame(11)
    b = tiny.frame(11)
    for name in GaussianMaps.ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_mask_coverage(frame0):
    for v in range(frame0.n_views):
        frac = frame0.mask[v].mean()
        assert 0.02 < frac < 0.6, (v, frac)


def test_animation_changes(tiny, frame0):
    quarter = int(round(tiny.cycle_frames / 4))
    other = tiny.frame(quarter)
    assert (other.mask != frame0.mask).mean() > 0.005
    both = other.mask & frame0.mask
    assert np.abs(other.positions[both] - frame0.positions[both]).max() > 0.01
    # the cycle repeats
    period = tiny.cycle_frames
    if float(period).is_integer():
        np.testing.assert_array_equal(tiny.frame(int(period)).mask, frame0.mask)


def test_cameras_on_ring(tiny):
    cams = tiny.cameras()
    n = tiny.n_views
    assert cams.shape == (n, 9) and cams.dtype == np.float32
    c = tiny.center()
    np.testing.assert_allclose(c, (0.0, 0.9, 0.0))
    centres = cams[:, 4:7].astype(np.float64)
    dist = np.linalg.norm(centres - c, axis=1)
    np.testing.assert_allclose(dist, dist[0], rtol=1e-5)
    assert 2.5 < dist[0] < 3.5
    np.testing.assert_allclose(centres[:, 1], centres[0, 1], atol=1e-5)  # one horizontal ring
    ang = np.unwrap(np.arctan2(centres[:, 0], centres[:, 2]))
    steps = np.diff(np.concatenate([ang, ang[:1] + 2 * math.pi]))
    np.testing.assert_allclose(np.abs(steps), 2 * math.pi / n, atol=1e-5)
    for row in cams:
        r = quat_to_matrix(row[:4])
        fwd = r[:, 2]
        to_c = c - row[4:7]
        assert np.dot(fwd, to_c / np.linalg.norm(to_c)) > 0.9999  # looks at the body centre
        assert r[1, 1] < 0  # camera y (down) points down in the world
        assert 0 < row[7] < math.pi and 0 < row[8] < math.pi
    # more views are evenly spaced too
    rows = SyntheticPerformer(Profile(6, 16, 16, 30)).cameras()
    ang6 = np.sort(np.mod(np.arctan2(rows[:, 4], rows[:, 6]), 2 * math.pi))
    np.testing.assert_allclose(np.diff(ang6), 2 * math.pi / 6, atol=1e-5)


def test_ground_truth_matches_mask(tiny, frame0):
    for v in range(tiny.n_views):
        cam = Camera.from_stream_view(frame0.cameras[v], tiny.profile.width, tiny.profile.height)
        gt = tiny.ground_truth(0, cam, background=(0, 0, 0))
        assert gt.dtype == np.uint8 and gt.shape == (tiny.profile.height, tiny.profile.width, 3)
        fg = gt.any(axis=2)
        m = frame0.mask[v]
        iou = (fg & m).sum() / (fg | m).sum()
        assert iou > 0.9, (v, iou)
        # same shaded colours where both see the figure
        both = fg & m
        diff = np.abs(gt[both].astype(np.float64) / 255 - frame0.colors[v][both])
        assert diff.max() < 1 / 255 + 1e-6


def test_ground_truth_any_camera(tiny):
    cam = Camera.orbit(40, 15, 3.5, target=tiny.center(), width=48, height=40)
    gt = tiny.ground_truth(3, cam, background=(255, 255, 255))
    assert gt.shape == (40, 48, 3)
    bg = (gt == 255).all(axis=2)
    assert 0.02 < (~bg).mean() < 0.7
    assert bg[0, 0] and bg[-1, -1]
    aa = tiny.ground_truth(3, cam, background=(1.0, 1.0, 1.0), supersample=2)
    assert aa.shape == gt.shape and (aa == 255).all(axis=2)[0, 0]
    np.testing.assert_array_equal(tiny.ground_truth(3, cam), tiny.ground_truth(3, cam))


def test_normals_face_camera(tiny, frame0):
    for v in range(tiny.n_views):
        m = frame0.mask[v]
        cam = Camera.from_stream_view(frame0.cameras[v], tiny.profile.width, tiny.profile.height)
        p = frame0.positions[v][m].astype(np.float64)
        ray = p - cam.center
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        rot = _quat_rows_to_matrices(frame0.rotations[v][m])
        normal = rot[:, :, 2]
        cos = -np.einsum("ij,ij->i", normal, ray)
        assert (cos > 0).all()
        # scales follow the pixel footprint: y = FOOTPRINT * distance / focal,
        # x the same stretched by 1 / max(cos, COS_MIN)
        dist = np.linalg.norm(p - cam.center, axis=1)
        f = cam.focal[1]
        s = frame0.scales[v][m]
        np.testing.assert_allclose(s[:, 1], FOOTPRINT * dist / f, rtol=1e-3)
        np.testing.assert_allclose(s[:, 0], s[:, 1] / np.maximum(cos, COS_MIN), rtol=2e-2)


def test_positions_on_pixel_rays(tiny, frame0):
    """Each Gaussian lies on the ray through its pixel's centre (integer + 0.5)."""
    v = 0
    cam = Camera.from_stream_view(frame0.cameras[v], tiny.profile.width, tiny.profile.height)
    ys, xs = np.nonzero(frame0.mask[v])
    p = frame0.positions[v][ys, xs].astype(np.float64)
    pc = (p - cam.center) @ cam.cam_to_world  # camera coordinates
    fx, fy = cam.focal
    u = pc[:, 0] / pc[:, 2] * fx + cam.width / 2
    w = pc[:, 1] / pc[:, 2] * fy + cam.height / 2
    np.testing.assert_allclose(u, xs + 0.5, atol=1e-2)
    np.testing.assert_allclose(w, ys + 0.5, atol=1e-2)


def test_matrices_to_quats_roundtrip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    m = _quat_rows_to_matrices(q)
    back = matrices_to_quats(m)
    np.testing.assert_allclose(_quat_rows_to_matrices(back), m, atol=1e-5)
    assert (back[:, 0] >= 0).all()


def test_write_sequence(tmp_path):
    out = write_sequence("tiny", 3, tmp_path / "seq", progress=False)
    files = list_maps_folder(out)
    assert [f.name for f in files] == [f"frame_{i:06d}.npz" for i in range(3)]
    frames = list(iter_maps_folder(out))
    assert [f.frame_index for f in frames] == [0, 1, 2]
    ref = SyntheticPerformer("tiny").frame(2)
    np.testing.assert_array_equal(frames[2].positions, ref.positions)
    assert frames[2].timestamp == pytest.approx(2 / 30)
