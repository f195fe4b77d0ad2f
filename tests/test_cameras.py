"""The camera model against OpenCV's projection, and the USD lens conversion."""
import cv2
import numpy as np
import pytest

from warpface.cameras import Camera, K_from_usd_lens, camera_rig, look_at, usd_lens_from_K


def _camera(dist=()):
    rvec = np.array([0.1, -0.3, 0.05])
    R, _ = cv2.Rodrigues(rvec)
    K = np.array([[900.0, 0, 310.5], [0, 880.0, 250.25], [0, 0, 1]])
    return Camera(K=K, image_size=(640, 480), R=R, t=np.array([0.5, -1.0, 40.0]), distortion=np.array(dist, float)), rvec


@pytest.mark.parametrize("dist", [(), (0.05, -0.02, 0.001, -0.002, 0.01)])
def test_project_matches_cv2(dist):
    cam, rvec = _camera(dist)
    X = np.random.default_rng(0).uniform(-8, 8, (200, 3))
    uv, z = cam.project(X)
    ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.distortion if len(dist) else None)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(z, (X @ cam.R.T + cam.t)[:, 2])


@pytest.mark.parametrize("dist", [(), (0.05, -0.02, 0.001, -0.002, 0.01)])
def test_rays_pass_through_the_points(dist):
    cam, _ = _camera(dist)
    X = np.random.default_rng(1).uniform(-5, 5, (50, 3))
    uv, _ = cam.project(X)
    C, d = cam.rays(uv)
    v = X - C
    off = np.linalg.norm(v - (v * d).sum(1, keepdims=True) * d, axis=1)
    assert off.max() < 1e-4 * np.linalg.norm(v, axis=1).max()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)


def test_usd_lens_round_trip_and_offsets():
    K = np.array([[1200.0, 0, 500.0], [0, 1100.0, 300.0], [0, 0, 1]])
    lens = usd_lens_from_K(K, (1024, 768))
    np.testing.assert_allclose(K_from_usd_lens(lens, (1024, 768)), K, atol=1e-9)
    # the conversions the contract states
    assert lens["horizontalApertureOffset"] == pytest.approx((512 - 500.0) * lens["horizontalAperture"] / 1024)
    assert lens["verticalApertureOffset"] == pytest.approx((300.0 - 384) * lens["verticalAperture"] / 768)
    assert lens["focalLength"] == pytest.approx(1200.0 * lens["horizontalAperture"] / 1024)


def test_usd_transform_round_trip():
    cam, _ = _camera()
    rot, trans = cam.usd_transform()
    back = Camera.from_usd_transform(rot, trans, K=cam.K, image_size=cam.image_size)
    np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
    np.testing.assert_allclose(back.t, cam.t, atol=1e-9)
    # USD cameras look down their -z axis
    np.testing.assert_allclose(rot @ np.array([0, 0, -1.0]), cam.R[2], atol=1e-12)


def test_look_at_and_rig_see_the_centre_upright():
    R, t = look_at((0, 0, 50), (0, 0, 0))
    cam = Camera(K=np.array([[500.0, 0, 255.5], [0, 500.0, 255.5], [0, 0, 1]]), image_size=(512, 512), R=R, t=t)
    uv, z = cam.project(np.array([[0, 0, 0], [0, 5.0, 0], [5.0, 0, 0]]))
    np.testing.assert_allclose(uv[0], [255.5, 255.5], atol=1e-9)
    assert uv[1, 1] < uv[0, 1]          # world up is image up
    assert uv[2, 0] > uv[0, 0]          # world +x is image right for a camera in front (+z)
    assert z[0] == pytest.approx(50.0)
    rig = camera_rig((0, 0, 0), 10.0, 60.0, yaws_deg=(-30, 0, 30))
    for c in rig:
        p, d = c.project(np.array([[0, 0, 0.0], [10.0, 0, 0], [-10.0, 0, 0]]))
        assert np.all((p > 0) & (p < 512)) and np.all(d > 0)
