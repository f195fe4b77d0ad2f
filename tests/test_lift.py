"""Lifting image landmarks onto scans: a plane, a sphere, a gap between 'lips', and several views."""
import numpy as np
import pytest

from warpface.cameras import Camera, look_at
from warpface.lift import LiftSettings, lift_landmarks, lift_view

K = np.array([[800.0, 0, 255.5], [0, 800.0, 255.5], [0, 0, 1]])


def _cam(eye, target=(0, 0, 0)):
    R, t = look_at(eye, target)
    return Camera(K=K, image_size=(512, 512), R=R, t=t)


def _plane(rng, n=60000, z=0.0, half=6.0):
    xy = rng.uniform(-half, half, (n, 2))
    return np.c_[xy, np.full(n, z)].astype(np.float32)


def _sphere(rng, n=60000, r=5.0):
    v = rng.normal(size=(n, 3))
    return (r * v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def test_plane_lift_is_the_ray_intersection(device):
    rng = np.random.default_rng(0)
    scan = _plane(rng)
    cam = _cam((3.0, 2.0, 40.0))
    truth = np.c_[rng.uniform(-4, 4, (30, 2)), np.zeros(30)]
    uv, _ = cam.project(truth)
    lf = lift_view(scan, cam, uv, mm_per_unit=10.0, device=device)
    assert lf.on_ray.all()
    # a plane: the front surface along the ray is exact up to sampling (~0.05 cm spacing)
    assert np.abs(lf.points - truth).max() < 0.02
    assert (lf.confidence > 0.9).all()


def test_sphere_lift_hits_the_front_not_the_back(device):
    rng = np.random.default_rng(1)
    scan = _sphere(rng)                       # both hemispheres: the back must not win
    cam = _cam((0.0, 0.0, 40.0))
    d = rng.normal(size=(40, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.0            # visible (front) hemisphere, away from the silhouette
    truth = 5.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    uv, _ = cam.project(truth)
    lf = lift_view(scan, cam, uv, mm_per_unit=10.0, device=device)
    err = np.linalg.norm(lf.points - truth, axis=1)
    assert np.median(err) < 0.03 and err.max() < 0.1
    assert (lf.points[:, 2] > 0).all()


def test_ray_through_a_gap_snaps_to_the_near_edge_with_low_confidence(device):
    """Parted lips: a slot in the front plane, a back plane 3 cm behind. Naive ray casting hits the back plane."""
    rng = np.random.default_rng(2)
    front = _plane(rng, 80000)
    front = front[np.abs(front[:, 1]) > 0.25]          # a 0.5 cm slot along x
    back = _plane(rng, 20000, z=-3.0)
    scan = np.concatenate([front, back])
    cam = _cam((0.0, 0.0, 40.0))
    edge = np.array([[1.0, 0.26, 0.0], [-2.0, -0.26, 0.0]])
    inside = np.array([[1.0, 0.1, 0.0], [-2.0, -0.1, 0.0]])
    lf = lift_view(scan, cam, cam.project(np.concatenate([edge, inside]))[0], mm_per_unit=10.0, device=device,
                   settings=LiftSettings(radius_px=2.0, search_px=24.0, tolerance_mm=4.0))
    assert np.abs(lf.points[:2, 2]).max() < 0.05            # on the lip edge, not 3 cm behind
    assert (lf.points[2:, 2] > -0.5).all()                   # in the slot: snapped to the front, not the back plane
    assert np.abs(np.abs(lf.points[2:, 1]) - 0.25).max() < 0.1
    assert (lf.confidence[2:] < lf.confidence[:2]).all() and not lf.on_ray[2:].any()


def test_outside_the_search_window_is_missing(device):
    rng = np.random.default_rng(3)
    scan = _plane(rng, 20000, half=2.0)
    cam = _cam((0.0, 0.0, 40.0))
    lf = lift_view(scan, cam, np.array([[5.0, 5.0], [np.nan, np.nan]]), mm_per_unit=10.0, device=device)
    assert np.isnan(lf.points).all() and (lf.confidence == 0).all()


@pytest.mark.parametrize("combine", ["triangulate", "mean", "best"])
def test_views_combine_and_noise_shrinks(device, combine):
    rng = np.random.default_rng(4)
    scan = _sphere(rng, 80000)
    cams = [_cam((40 * np.sin(a), 0.0, 40 * np.cos(a))) for a in np.radians([-30, 0, 30])]
    d = rng.normal(size=(30, 3))
    d[:, 2] = np.abs(d[:, 2]) + 2.0
    truth = 5.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    noise = rng.normal(0, 1.5, (3, 30, 2))
    px = np.stack([c.project(truth)[0] for c in cams]) + noise
    P, conf = lift_landmarks(scan, cams, px, mm_per_unit=10.0, device=device, settings=LiftSettings(combine=combine))
    err = np.linalg.norm(P - truth, axis=1)
    single = np.linalg.norm(lift_view(scan, cams[1], px[1], mm_per_unit=10.0, device=device).points - truth, axis=1)
    assert np.isfinite(P).all() and (conf > 0).all()
    assert np.median(err) < 0.1                                 # 1 mm on a 5 cm sphere with 1.5 px noise
    if combine != "best":
        assert np.mean(err) < np.mean(single)                   # several views beat the frontal one alone
    # every result lies on the sphere (the surface), not on a ray's midpoint
    assert np.abs(np.linalg.norm(P, axis=1) - 5.0).max() < 0.03
