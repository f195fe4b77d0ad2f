import json
import os
import shutil

import pytest
from support import run_cli

from warpface.cli import main

FAST = ["--iterations", "1", "--candidates", "400", "--device", "cpu", "--quiet"]


def test_usd_end_to_end_with_report_and_plot(small_capture, tmp_path):
    src, _ = small_capture
    cap = str(tmp_path / "in.usdc")
    shutil.copy(src, cap)
    before = open(cap, "rb").read()
    out, rep, png = str(tmp_path / "out.usdc"), str(tmp_path / "r.json"), str(tmp_path / "c.png")
    try:
        import matplotlib  # noqa: F401  (the optional 'plot' extra)
        plot = ["--plot", png]
    except ImportError:
        plot = []
    rc, _, err = run_cli("usd", cap, out, *FAST, "--report", rep, *plot)
    assert rc == 0, err
    assert "Traceback" not in err
    assert open(cap, "rb").read() == before
    r = json.load(open(rep))
    assert r["frames"] == 6 and r["keypoints"] >= 30 and r["iterations"][0]["iteration"] == 0
    assert r["iterations"][0]["lip_split"] is False        # the sample's 30 key points are not the iBUG 68
    if plot:
        assert os.path.getsize(png) > 5000 and open(png, "rb").read(4) == b"\x89PNG"
    rc, _, err = run_cli("check", out)
    assert rc == 0, err
    rc, info, _ = run_cli("info", out)
    assert rc == 0 and "/Tracked/face" in info
    from pxr import Usd
    stage = Usd.Stage.Open(out)
    notes = stage.GetRootLayer().customLayerData["warpface"]["notes"].splitlines()
    assert notes and all(f"    {n}" in info.splitlines() for n in notes)     # what the run chose, one line each
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_frames_option(small_capture, tmp_path):
    out = str(tmp_path / "f.usda")
    assert main(["usd", small_capture[0], out, "--frames", "0:4x2", "--iterations", "0", "--quiet", "--device", "cpu"]) == 0
    from pxr import Usd, UsdGeom
    st = Usd.Stage.Open(out)
    assert UsdGeom.Points(st.GetPrimAtPath("/Tracked/face")).GetPointsAttr().GetTimeSamples() == [0, 2, 4]


def test_help_teaches():
    rc, out, _ = run_cli("usd", "--help")
    assert rc == 0 and "examples:" in out and "--frames" in out and "FRAMESPEC" in out


def test_the_command_ends_with_its_exit_code_and_everything_it_printed():
    """The command ends its process at once (cli.run): what it printed to a pipe still arrives."""
    import warpface
    assert run_cli("--version")[:2] == (0, warpface.__version__ + "\n")
    rc, out, err = run_cli("usd", "--bogus-option")
    assert rc == 2 and "usage:" in err and out == ""


@pytest.mark.parametrize("args, code", [
    (["usd"], 2),
    (["usd", "a.usdc"], 2),
    (["usd", "x.usdc", "y.usdc", "--kernel", "bogus"], 2),
    (["usd", "x.usdc", "y.usdc", "--frames", "9:1"], 2),
    (["usd", "x.usdc", "y.usdc", "--patch-points", "many"], 2),
    (["usd", "x.usdc", "y.usdc", "--patch-points", "4"], 2),
    (["usd", "x.usdc", "y.usdc", "--gmm-sigmas", "0.1,-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--gmm-stiffness", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--keypoint-smoothing", "fast"], 2),
    (["usd", "x.usdc", "y.usdc", "--keypoint-smoothing", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--added-smoothing", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--template-conform-mm", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--template-conform-mm", "nan"], 2),
    (["usd", "x.usdc", "y.usdc", "--added-smoothing", "nan"], 2),
    (["usd", "x.usdc", "y.usdc", "--keypoint-smoothing-neighbours", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--keypoint-smoothing-neighbours", "two"], 2),
    (["usd", "x.usdc", "y.usdc", "--landmark-smoothing", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--keypoint-smoothing", "nan"], 2),
    (["usd", "x.usdc", "y.usdc", "--lip-split-mm", "nan"], 2),
    (["usd", "x.usdc", "y.usdc", "--gmm-coarse", "0.5"], 2),
    (["usd", "x.usdc", "y.usdc", "--width-factor", "0"], 2),
    (["usd", "x.usdc", "y.usdc", "--contour-width", "-1"], 2),
    (["usd", "x.usdc", "y.usdc", "--brow-width", "nan"], 2),
    (["usd", "x.usdc", "y.usdc", "--head-motion-reach-mm", "-5"], 2),
    ([], 2),
])
def test_usage_errors_exit_2(args, code):
    rc, _, err = run_cli(*args)
    assert rc == code and "Traceback" not in err


@pytest.mark.parametrize("args, flag", [(["--iterations", "-1"], "--iterations must be >= 0"),
                                        (["--gmm-sigmas", "0.1,-1"], "--gmm-sigmas must be positive"),
                                        (["--colour-flow-blur-mm", "0"], "--colour-flow-blur-mm must be > 0")])
def test_a_bad_setting_is_named_by_its_flag(args, flag):
    rc, _, err = run_cli("usd", "x.usdc", "y.usdc", *args)
    line = [ln for ln in err.splitlines() if "usage error" in ln]
    assert rc == 2 and len(line) == 1 and flag in line[0] and "Settings" not in line[0]


def _bad_inputs(tmp_path, small_capture, sample):
    d = {}
    d["missing"] = str(tmp_path / "nope.usdc")
    p = str(tmp_path / "text.usda")
    open(p, "w").write("not usd at all")
    d["text"] = p
    p = str(tmp_path / "trunc.usdc")
    data = open(small_capture[0], "rb").read()
    open(p, "wb").write(data[:4000])
    d["truncated"] = p
    p = str(tmp_path / "one.usdc")
    sample.write_capture(p, sample.build_capture(points=800, frames=1))
    d["one_frame"] = p
    return d


@pytest.mark.parametrize("which", ["missing", "text", "truncated", "one_frame"])
def test_bad_input_exits_1_with_one_line_and_no_output(tmp_path, small_capture, sample, which):
    inp = _bad_inputs(tmp_path, small_capture, sample)[which]
    out = str(tmp_path / "out.usdc")
    rc, _, err = run_cli("usd", inp, out, *FAST)
    lines = [ln for ln in err.splitlines() if ln.startswith("warpface: error")]
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert not os.path.exists(out)


def test_refuses_to_overwrite_input_and_directory_output(small_capture, tmp_path):
    src = str(tmp_path / "same.usdc")
    shutil.copy(small_capture[0], src)
    before = open(src, "rb").read()
    rc, _, err = run_cli("usd", src, src, *FAST)
    assert rc == 1 and "input" in err and open(src, "rb").read() == before
    rc, _, err = run_cli("usd", src, str(tmp_path), *FAST)
    assert rc == 1 and "directory" in err


def test_missing_gpu_is_a_clean_error(small_capture, tmp_path):
    import warp as wp
    if wp.is_cuda_available():
        pytest.skip("a GPU is present")
    rc, _, err = run_cli("usd", small_capture[0], str(tmp_path / "o.usdc"), "--device", "cuda", "--quiet")
    assert rc == 1 and "CUDA" in err and "Traceback" not in err


def test_check_fails_on_a_capture_and_points_to_the_capture_check(small_capture):
    rc, _, err = run_cli("check", small_capture[0])
    assert rc == 1 and "face: missing" in err and "warpface check --capture" in err
    rc, _, err = run_cli("check", "--capture", small_capture[0])
    assert rc == 0 and "ok" in err


def test_gmm_options_reach_the_refinement_and_the_provenance(small_capture, tmp_path):
    from pxr import Sdf
    src, _ = small_capture
    outs = {}
    for name, extra in (("default", []), ("small", ["--patch-points", "16", "--gmm-stiffness", "0.2",
                                                   "--gmm-sigmas", "0.2,0.1", "--gmm-iterations", "2",
                                                   "--gmm-coarse", "2.5", "--colour-weight", "1"])):
        out = str(tmp_path / f"{name}.usdc")
        rc, _, err = run_cli("usd", src, out, *FAST, *extra)
        assert rc == 0, err
        outs[name] = json.loads(Sdf.Layer.FindOrOpen(out).customLayerData["warpface"]["parameters"])["registration"]
    assert outs["default"]["patch_points"] == [256, 1024]
    assert outs["default"]["stiffness"] == 0.05
    assert outs["small"] == dict(sigmas=[0.2, 0.1], iterations=2, accel=[1.0, 3.0], patch_points=[16, 64],
                                 min_inliers=0.6, stiffness=0.2, coarse=2.5, reach=2.5, colour=1.0)



def test_docs_cli_reference_is_current():
    """docs/cli.md is the parser's help; regenerate it with `python -m warpface.cli --markdown > docs/cli.md`."""
    from warpface.cli import reference
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "cli.md")
    assert open(path).read() == reference(), "docs/cli.md is stale: python -m warpface.cli --markdown > docs/cli.md"
