"""Blender imports every layout of a tracked result: its evaluated points at each frame are the USD points (in
Blender's metres and Z-up axes) and `trackingError` arrives as an attribute.

Blender runs as a Python module (`bpy`, the `dcc` extra). bpy pins numpy < 2, which opencv-contrib 5 cannot share,
so it lives in its own environment: $WARPFACE_BLENDER_PYTHON, else .venv-dcc/bin/python in the checkout (what
.ci/run makes), else this interpreter when it has bpy.
"""
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

import warpface

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCRIPT = os.path.join(ROOT, "tests", "dcc", "blender_import.py")


def _blender_python():
    for cand in (os.environ.get("WARPFACE_BLENDER_PYTHON"), os.path.join(ROOT, ".venv-dcc", "bin", "python")):
        if cand and os.path.exists(cand):
            return cand
    return sys.executable if importlib.util.find_spec("bpy") else None


BLENDER = _blender_python()
pytestmark = pytest.mark.skipif(BLENDER is None, reason="Blender's bpy is not installed (the 'dcc' extra, in its own "
                                                       "environment: see .ci/run; it needs CPython 3.11)")


def _blender_view(path, tmp_path):
    out = str(tmp_path / "blender.npz")
    p = subprocess.run([BLENDER, SCRIPT, path, out], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return dict(np.load(out))


def _in_blender(points, meters_per_unit):
    """USD Y-up stage units -> Blender's Z-up metres: (x, y, z) -> (x, -z, y) * metersPerUnit."""
    p = np.asarray(points, np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1) * meters_per_unit


@pytest.fixture(scope="module")
def results(tmp_path_factory, sample):
    d = tmp_path_factory.mktemp("dcc")
    out = {}
    for kind in ("points", "mesh"):
        cap_path = str(d / f"{kind}.usdc")
        sample.write_capture(cap_path, sample.build_capture(points=1500, frames=4), mesh=kind == "mesh")
        cap = warpface.read_capture(cap_path)
        res = warpface.track(cap, warpface.TrackSettings(device="cpu", insertion=warpface.InsertionSettings(
            iterations=0)))
        out[kind] = (cap, res, d)
    return out


@pytest.mark.parametrize("kind, layout", [("points", "single"), ("mesh", "single"), ("mesh", "clips"),
                                          ("mesh", "per-frame-prims")])
def test_blender_imports_each_layout(results, tmp_path, kind, layout):
    cap, res, d = results[kind]
    path = str(tmp_path / f"tracked-{kind}-{layout}.usdc")
    warpface.write_tracked(path, res, cap, warpface.OutputSettings(layout=layout))
    view = _blender_view(path, tmp_path)
    want = _in_blender(res.points, cap.meters_per_unit)
    T = len(cap.times)
    assert view["range"].tolist() == [int(cap.times[0]), int(cap.times[-1])]
    if layout == "per-frame-prims":
        # Blender imports no animated visibility: every frame's prim shows at once, each static at its own frame
        for ti in range(T):
            name = f"f{ti:04d}"
            world = view[f"{name}.world"]
            assert np.abs(world - want[ti][None]).max() < 1e-5, name
            np.testing.assert_allclose(view[f"{name}.trackingError"][0], res.error[ti], atol=1e-6)
        return
    world, err = view["face.world"], view["face.trackingError"]
    assert world.shape == (T, res.points.shape[1], 3)
    assert np.abs(world - want).max() < 1e-5
    np.testing.assert_allclose(err, res.error, atol=1e-6)
    kp = view["keypoints.world"]
    assert np.abs(kp - _in_blender(res.keypoints.positions, cap.meters_per_unit)).max() < 1e-5
