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


def test_report_bad_input(small_capture, tmp_path):
    cap, _ = small_capture
    rc, err = _cli("report", cap, "-o", str(tmp_path / "r.html"))
    assert rc == 1 and "not a tracked result" in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(str(tmp_path / "r.html"))
    rc, _ = _cli("report", cap, "-o", str(tmp_path / "r.txt"))
    assert rc == 2
