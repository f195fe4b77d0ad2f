"""`warpface report`: an HTML page whose images exist, have the asked size, and show the face."""
import os
import re
import subprocess
import sys

import cv2
import pytest


def _cli(*args):
    p = subprocess.run([sys.executable, "-m", "warpface", *args], capture_output=True, text=True)
    return p.returncode, p.stderr


@pytest.mark.parametrize("mesh", [False, True])
def test_report_renders(sample, tmp_path, mesh):
    cap = str(tmp_path / "cap.usdc")
    sample.write_capture(cap, mesh=mesh, frames=4, points=5000, seed=2)
    out = str(tmp_path / "tracked.usdc")
    rc, err = _cli("usd", cap, out, "--iterations", "1", "--candidates", "400", "--device", "cpu", "--quiet")
    assert rc == 0, err
    page = str(tmp_path / "report.html")
    rc, err = _cli("report", out, "-o", page, "--size", "200", "--frames", "0,3", "--device", "cpu")
    assert rc == 0, err
    text = open(page).read()
    srcs = re.findall(r"src='([^']+)'", text)
    assert "report_files/heat_0003.png" in srcs and "report_files/keypoints.png" in srcs
    for s in srcs:
        assert os.path.isfile(os.path.join(str(tmp_path), s)), s
    for name in ("heat_0000.png", "heat_0003.png", "keypoints.png"):
        img = cv2.imread(str(tmp_path / "report_files" / name))
        assert img.shape == (200, 200, 3)
        lit = (img.sum(2) > 30).mean()
        assert 0.15 < lit < 0.95, (name, lit)              # the face fills part of the frame, not all or none
        assert img[100, 100].sum() > 60                    # and the middle of the face is lit
    heat = cv2.imread(str(tmp_path / "report_files" / "heat_0000.png")).astype(int)
    face = heat.sum(2) > 30
    assert heat[face, 0].mean() > 3 * heat[face, 2].mean()  # the reference frame has no error: blue, not red
    assert "Per-frame error" in text and text.count("<tr") == 5
    # the run's own choices, as the tracked file's provenance holds them
    import html

    from pxr import Usd
    stage = Usd.Stage.Open(out)
    notes = stage.GetRootLayer().customLayerData["warpface"]["notes"].splitlines()
    assert notes and "What the run chose" in text
    assert re.findall(r"<li>(.*?)</li>", text) == [html.escape(n) for n in notes]


def test_report_bad_input(small_capture, tmp_path):
    cap, _ = small_capture
    rc, err = _cli("report", cap, "-o", str(tmp_path / "r.html"))
    assert rc == 1 and "not a tracked result" in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(str(tmp_path / "r.html"))
    rc, _ = _cli("report", cap, "-o", str(tmp_path / "r.txt"))
    assert rc == 2


def test_area_stretch_is_relative_to_the_whole_mesh():
    """Scaling the whole mesh reads as no stretch; stretching one half reads as stretch there, squeeze elsewhere."""
    import numpy as np

    from warpface.report import area_stretch
    g = np.linspace(0.0, 1.0, 11)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    rest = np.stack([x, y, np.zeros_like(x)], 1)
    i = np.arange(121).reshape(11, 11)[:-1, :-1].ravel()
    tri = np.concatenate([np.stack([i, i + 1, i + 12], 1), np.stack([i, i + 12, i + 11], 1)])
    assert np.allclose(area_stretch(rest, 3.0 * rest, tri), 0.0)
    bent = rest.copy()
    bent[:, 0] = np.where(x > 0.5, 0.5 + 3.0 * (x - 0.5), x)      # the right half three times as wide
    s = area_stretch(rest, bent, tri)
    assert s[x > 0.6].min() > 0.3 and s[x < 0.4].max() < -0.3, (s[x > 0.6].min(), s[x < 0.4].max())
    unused = np.concatenate([rest, [[5.0, 5.0, 0.0]]])
    assert np.isnan(area_stretch(unused, unused, tri)[-1])


def test_report_shows_a_template_placement(sample, tmp_path):
    """A result tracked with --template gets the placement section: the stretch render, the landmarks, the figures
    of how far the placed landmarks are from the capture's.
    """
    import numpy as np
    from support import write_face
    cap = str(tmp_path / "cap.usdc")
    sample.write_capture(cap, frames=3, points=6000, seed=4)
    uv, counts, idx = sample.grid_mesh(40)      # fine enough that each landmark lies near the surface
    squeeze = np.array([1.08, 0.95, 1.0])
    head = str(tmp_path / "head.usda")
    lm = sample.surface(sample.KEYPOINT_UV[:, 0], sample.KEYPOINT_UV[:, 1]) * squeeze
    write_face(head, sample.surface(uv[:, 0], uv[:, 1]) * squeeze, counts, idx, lm, np.arange(len(lm)))
    out = str(tmp_path / "tracked.usdc")
    rc, err = _cli("usd", cap, out, "--template", head, "--iterations", "1", "--candidates", "300", "--device", "cpu",
                   "--quiet")
    assert rc == 0, err
    page = str(tmp_path / "report.html")
    rc, err = _cli("report", out, "-o", page, "--size", "160", "--device", "cpu")
    assert rc == 0, err
    text = open(page).read()
    assert "Template placement" in text
    for name in ("placement_stretch.png", "placement_landmarks.png"):
        img = cv2.imread(str(tmp_path / "report_files" / name))
        assert img.shape == (160, 160, 3) and 0.15 < (img.sum(2) > 30).mean() < 0.95, name
    mean = float(re.search(r"the placed ones are <b>([0-9.]+) mm</b>", text).group(1))
    assert 0.0 < mean < 2.0, mean        # the wrap holds the landmarks: within a few mm of the capture's
    # without the template file the page says nothing about a placement, and the run still succeeds
    os.remove(head)
    rc, err = _cli("report", out, "-o", page, "--size", "160", "--device", "cpu")
    assert rc == 0 and "gone" in err and "Template placement" not in open(page).read(), err
