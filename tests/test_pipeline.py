"""`warpface.track_file`, the run that `warpface usd` is: its output on the shipped sample is pinned."""
import hashlib
import os

import numpy as np

import warpface
from warpface.usd import read_tracked

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# points, error, key-point positions and confidence of `warpface usd usd_samples/face_capture.usdc OUT --device
# cpu` with the default settings, float32: a change to what the tracker computes changes this digest
SAMPLE_DIGEST = "dc2e152ea0baa90493456da6a3d009f353fa4a983fe33edb78a3a5dee41e2929"
# the same with the RBF chosen by the landmarks' leave-one-out error (RBFSettings.select 'auto': thin-plate here)
AUTO_RBF_DIGEST = "493e11178232857103994086f0fba34f8291862e4a97690c4cb967545b74e3f7"


def _digest(scene) -> str:
    h = hashlib.sha256()
    for a in (scene.points, scene.error, scene.keypoints.positions, scene.keypoints.confidence):
        h.update(np.ascontiguousarray(a, np.float32).tobytes())
    return h.hexdigest()


def test_the_sample_tracks_to_the_pinned_output_on_the_cpu(tmp_path):
    out = str(tmp_path / "tracked.usdc")
    run = warpface.track_file(os.path.join(ROOT, "usd_samples", "face_capture.usdc"), out,
                              warpface.PipelineSettings(track=warpface.TrackSettings(device="cpu")))
    assert run.result.points.shape[0] == 10 and run.landmarks is None
    assert _digest(read_tracked(out)) == SAMPLE_DIGEST
    auto = warpface.TrackSettings(device="cpu", rbf=warpface.RBFSettings(select="auto"))
    run = warpface.track_file(os.path.join(ROOT, "usd_samples", "face_capture.usdc"), out,
                              warpface.PipelineSettings(track=auto))
    assert _digest(read_tracked(out)) == AUTO_RBF_DIGEST and any("thin-plate" in n for n in run.result.notes)
    summary = run.summary("in", out)
    assert summary["mean_mm"] == run.result.final_record().mean_mm and summary["frames"] == 10


def test_an_empty_frame_gets_a_sample_from_its_key_points(tmp_path, sample):
    """The cache has a sample at every capture time code: an empty scan's frame is deformed by its key points
    (trackingError NaN, warpface:tracked False there); a frame without key points either is interpolated.
    """
    from pxr import Usd, UsdGeom
    cap = sample.build_capture(points=2000, frames=5)
    cap["scans"][2] = np.zeros((0, 3), np.float32)
    path, out = str(tmp_path / "gap.usdc"), str(tmp_path / "t.usdc")
    sample.write_capture(path, cap)
    fast = warpface.TrackSettings(device="cpu", insertion=warpface.InsertionSettings(iterations=0))
    run = warpface.track_file(path, out, warpface.PipelineSettings(track=fast))
    assert list(run.result.times) == [0, 1, 2, 3, 4]
    assert run.result.tracked.tolist() == [True, True, False, True, True]
    st = Usd.Stage.Open(out)
    face = UsdGeom.Points(st.GetPrimAtPath("/Tracked/face"))
    assert face.GetPointsAttr().GetTimeSamples() == [0, 1, 2, 3, 4]
    err = np.asarray(UsdGeom.PrimvarsAPI(face).GetPrimvar("trackingError").Get(2))
    assert np.isnan(err).all() and face.GetPrim().GetAttribute("warpface:tracked").Get(2) is False
    assert face.GetPrim().GetAttribute("warpface:tracked").Get(3) is True
    # the filled frame follows the face: nearer the truth at frame 2 than the neighbours' positions are
    truth = cap["truth"]
    n = truth.shape[1]
    P = np.asarray(face.GetPointsAttr().Get(2))[:n]
    e2 = np.linalg.norm(P - truth[2], axis=1).mean()
    assert e2 < np.linalg.norm(truth[1] - truth[2], axis=1).mean(), e2
    from support import usd_validation_errors
    assert usd_validation_errors(out) == []


def test_a_frame_without_key_points_is_tracked_from_its_neighbours(tmp_path, sample, capsys):
    """A frame whose images showed no face (every landmark NaN) keeps its scan: its key points are interpolated
    from the frames beside it, with a warning, and the tracker still fits that frame's scan.
    """
    cap = sample.build_capture(points=2000, frames=10)
    cap["keypoints"][3] = np.nan           # a frame 5.4 mm (mean) from the reference
    path, out = str(tmp_path / "noface.usdc"), str(tmp_path / "t.usdc")
    sample.write_capture(path, cap)
    fast = warpface.TrackSettings(device="cpu", insertion=warpface.InsertionSettings(iterations=0))
    run = warpface.track_file(path, out, warpface.PipelineSettings(track=fast))
    assert "1 frame(s) with fewer than 8" in capsys.readouterr().err
    assert run.result.tracked is None and list(run.result.times) == list(range(10))   # every frame its scan's
    truth = cap["truth"]
    P = read_tracked(out).points[3][:truth.shape[1]]
    e3 = np.linalg.norm(P - truth[3], axis=1).mean()
    # 1.5 mm; 1.2 with that frame's own key points
    assert np.isfinite(P).all() and e3 < 0.35 * np.linalg.norm(truth[0] - truth[3], axis=1).mean(), e3


def test_colours_from_the_capture_images_reach_the_tracker(tmp_path, sample):
    import cv2
    from pxr import Usd

    from warpface.cameras import camera_rig, frame_points
    from warpface.usd.cameras import define_camera
    cap = sample.build_capture(points=3000, frames=3, seed=6)
    path = str(tmp_path / "with_images.usda")
    sample.write_capture(path, cap)
    centre, radius = frame_points(cap["scans"][0], (0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
    cam = camera_rig(centre, radius, 4 * radius, yaws_deg=(0.0,), image_size=(160, 160))[0]
    rng = np.random.default_rng(0)
    files = []
    for t in range(3):
        f = str(tmp_path / f"view{t}.png")
        cv2.imwrite(f, cv2.GaussianBlur(rng.integers(0, 255, (160, 160)).astype(np.uint8), (0, 0), 2.0))
        files.append(f)
    st = Usd.Stage.Open(path)
    define_camera(st, "/Capture/cameras/front", [cam] * 3, [0.0, 1.0, 2.0], files)
    st.GetRootLayer().Save()
    # the scan's own colours (none here) by default; 'images' reads the cameras beside the key points
    assert warpface.read_capture(path).colours is None
    c = warpface.read_capture(path, warpface.CaptureSettings(colours="images"))
    assert c.keypoints is not None and len(c.views) == 1
    s = warpface.PipelineSettings(capture=warpface.CaptureSettings(colours="images"),
                                  track=warpface.TrackSettings(device="cpu"))
    run = warpface.track_file(path, str(tmp_path / "out.usdc"), s)
    assert run.capture.colours is not None and [len(x) for x in run.capture.colours] == [len(x) for x in cap["scans"]]
    assert np.ptp(run.capture.colours[0]) > 0.1           # the points took the images' pattern
    assert any("colour" in n for n in run.result.notes)
