import numpy as np
import pytest

import warpface
from warpface.cameras import View, camera_rig
from warpface.colours import colours_from_images


def _plane(z, n=60, half=4.0):
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    return np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)]


def test_each_visible_point_takes_its_pixels_and_a_hidden_one_its_frames_median(device):
    front, back = _plane(0.0), _plane(-2.0, n=30, half=2.0)     # the back plane lies behind the front one
    cam = camera_rig((0.0, 0.0, 0.0), 5.0, 30.0, yaws_deg=(0.0,), image_size=(120, 100), forward=(0.0, 0.0, 1.0))[0]
    W, H = cam.image_size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    image = (20 + u + v).astype(np.uint8)        # a ramp (20-238): bilinear reads it exactly
    P = np.concatenate([front, back]).astype(np.float32)
    cap = warpface.Capture(path="plane", scan_prim="/s", keypoints_prim="/k", times=np.zeros(1), scans=[P],
                           keypoints=None, keypoint_ids=None,
                           views=[View(name="cam", prim="", cameras=[cam], images=[None], image_arrays=[image])])
    c = colours_from_images(cap, device=device)[0]
    uv, _ = cam.project(front)
    np.testing.assert_allclose(c[: len(front)], (20 + uv[:, 0] + uv[:, 1]) / 255.0, atol=1e-5)
    # the hidden plane's pixels show the front one: its points take the frame's median instead
    np.testing.assert_allclose(c[len(front):], np.median(c[: len(front)]), atol=1e-6)


def test_no_camera_images_is_a_one_line_error():
    cap = warpface.Capture(path="bare.usda", scan_prim="/s", keypoints_prim="/k", times=np.zeros(1),
                           scans=[_plane(0.0).astype(np.float32)], keypoints=None, keypoint_ids=None)
    with pytest.raises(warpface.WarpfaceError, match="bare.usda: the colours from images need cameras"):
        colours_from_images(cap, device="cpu")
