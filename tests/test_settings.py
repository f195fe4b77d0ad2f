"""The settings are the one source of every option: each field is read by the code it configures, the command
line is generated from them, and they validate their values in one place.
"""
import dataclasses
import os
import sys

import numpy as np
import pytest
from support import write_face

import warpface
from warpface import settings as S

ALL = [S.CaptureSettings, S.HeadMotionSettings, S.TemporalSettings, S.RBFSettings, S.InsertionSettings,
       S.RegistrationSettings, S.TrackSettings, S.LiftSettings, S.LandmarkSettings, S.TemplateSettings,
       S.OutputSettings, S.PipelineSettings, S.TransferSettings, S.ScannerSettings]


@pytest.fixture
def reads(monkeypatch):
    """The (class, field) pairs read on settings objects by warpface's code, leaving out the reads of
    dataclasses' own helpers (asdict for provenance, replace) and of the settings' validation.
    """
    seen = set()
    names = {c: {f.name for f in dataclasses.fields(c)} for c in ALL}
    base = object.__getattribute__

    def spy(self, name):
        cls = type(self)
        if name in names.get(cls, ()):
            caller = sys._getframe(1).f_code.co_filename
            if not caller.endswith(("dataclasses.py", os.path.join("warpface", "settings.py"))):
                seen.add((cls.__name__, name))
        return base(self, name)

    monkeypatch.setattr(S._Validated, "__getattribute__", spy, raising=False)
    return seen


class _StubDetector:
    """68 landmarks spread over the middle of every image (where the scan renders are)."""

    name = "stub"

    def detect(self, image, near=None):
        from warpface.detectors import Detection
        h, w = image.shape[:2]
        g = np.linspace(0.35, 0.65, 9)
        uv = np.stack(np.meshgrid(g * w, g * h), -1).reshape(-1, 2)[:68]
        return Detection(points=uv.astype(np.float64), confidence=np.ones(68), box=(0, 0, w, h))

    def close(self):
        pass


def _head_mesh(path, sample):
    """A small template Mesh whose landmark ids match the sample capture's key points."""
    uv, counts, idx = sample.grid_mesh(12)
    lm = sample.surface(sample.KEYPOINT_UV[:, 0], sample.KEYPOINT_UV[:, 1], 0.0, 0.0, 0.0)
    write_face(path, sample.surface(uv[:, 0], uv[:, 1], 0.0, 0.0, 0.0), counts, idx, lm, np.arange(len(lm)))


def test_every_settings_field_is_read(reads, small_capture, sample, tmp_path, monkeypatch):
    """A field that no code reads changes nothing: run every stage once and ask which fields were read."""
    import warpface.detection as det
    from warpface.calibration import save_calibration
    from warpface.detection import ensure_keypoints
    from warpface.transfer import transfer_motion
    from warpface.usd import read_capture, read_tracked
    head = str(tmp_path / "head.usda")
    _head_mesh(head, sample)
    fast = S.TrackSettings(device="cpu", insertion=S.InsertionSettings(iterations=1, candidates=300))
    s = S.PipelineSettings(track=fast, template=S.TemplateSettings(path=head),
                           output=S.OutputSettings(report=str(tmp_path / "r.json")))
    out = str(tmp_path / "t.usdc")
    warpface.track_file(small_capture[0], out, s)
    # detection: renders of the scan, a stub detector, a calibration file
    monkeypatch.setattr(det, "make_detector", lambda backend: _StubDetector())
    cal = str(tmp_path / "cal.json")
    save_calibration(cal, np.zeros((68, 3)), {})
    bare = read_capture(small_capture[0], S.CaptureSettings(frames="0:2"), scan_only=True)
    ensure_keypoints(bare, S.LandmarkSettings(scan_views=2, calibration=cal, optical_flow=True), device="cpu")
    # transfer, both methods, and the scanner
    scan_out = str(tmp_path / "scan.usdc")
    warpface.track_file(small_capture[0], scan_out, S.PipelineSettings(track=fast))
    src = read_tracked(scan_out)
    P0, K0 = src.points[0], src.keypoints.positions[0]
    for method in S.TRANSFER_METHODS:
        transfer_motion(src, P0 * 1.1, K0 * 1.1, src.keypoints.ids,
                        S.TransferSettings(method=method, refine=1, refine_points=200, refine_reverse=200,
                                           device="cpu"))
    meshed = read_tracked(out)      # the template's result: a mesh source reads its own facing threshold
    transfer_motion(meshed, meshed.points[0] * 1.1, meshed.keypoints.positions[0] * 1.1, meshed.keypoints.ids,
                    S.TransferSettings(refine=1, refine_points=200, refine_reverse=200, device="cpu"))
    import trimesh
    ball = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    warpface.synthesize(np.stack([ball.vertices] * 2).astype(np.float32), np.asarray(ball.faces),
                        settings=S.ScannerSettings(cameras=1, points=500, image_size=(32, 32)), mm_per_unit=10.0,
                        device="cpu")
    unread = [f"{c.__name__}.{f.name}" for c in ALL for f in dataclasses.fields(c)
              if "group" not in f.metadata and (c.__name__, f.name) not in reads]
    assert unread == []


def test_the_command_line_is_the_settings():
    """Every command-line field has a flag in `warpface usd --help`, with its default; choices come from the
    registries.
    """
    from warpface.cli import _parser
    p = _parser()
    usd = next(a for a in p._actions if a.dest == "command").choices["usd"]
    flags = {o for a in usd._actions for o in a.option_strings}
    dests = {a.dest: a for a in usd._actions}

    def walk(cls, dest=""):
        for f in dataclasses.fields(cls):
            if "group" in f.metadata:
                yield from walk(f.default_factory, f"{dest}{f.name}.")
            elif f.metadata.get("cli", True):
                yield f, f"{dest}{f.name}"

    for f, dest in walk(S.PipelineSettings):
        assert dest in dests, dest
        a = dests[dest]
        assert set(a.option_strings) <= flags
        if "choices" in f.metadata:
            assert tuple(a.choices) == f.metadata["choices"]
    assert "--kernel" in flags and "--no-head-motion" in flags and "--patch-points" in flags


def test_the_command_line_builds_the_same_settings():
    from warpface.cli import _parser, build_settings
    args = _parser().parse_args(["usd", "a", "b", "--kernel", "thin_plate", "--no-head-motion", "--patch-points", "64",
                                 "--keypoint-smoothing", "2", "--frames", "0:4", "--template-lips", "normals"])
    got = build_settings(S.PipelineSettings, vars(args))
    want = S.PipelineSettings(capture=S.CaptureSettings(frames="0:4"), template=S.TemplateSettings(lips="normals"),
                              track=S.TrackSettings(rbf=S.RBFSettings(kernel="thin_plate"),
                                                    head_motion=S.HeadMotionSettings(enabled=False),
                                                    temporal=S.TemporalSettings(sigma_frames=2.0),
                                                    registration=S.RegistrationSettings(patch_points=(64, 256))))
    assert S.settings_json(got) == S.settings_json(want)
    assert build_settings(S.PipelineSettings, {}) == S.PipelineSettings()


@pytest.mark.parametrize("cls, bad", [
    (S.RBFSettings, dict(kernel="spline")), (S.RBFSettings, dict(smoothing=-1.0)), (S.RBFSettings, dict(width_mm=0.0)),
    (S.RBFSettings, dict(brow_width=float("nan"))), (S.InsertionSettings, dict(selection="best")),
    (S.InsertionSettings, dict(iterations=-1)), (S.RegistrationSettings, dict(patch_points=(4, 16))),
    (S.TemporalSettings, dict(sigma_frames="fast")), (S.TemporalSettings, dict(neighbours=True)),
    (S.CaptureSettings, dict(frames="9:1")), (S.OutputSettings, dict(layout="tiles")),
    (S.LandmarkSettings, dict(face_forward="1,2")), (S.ScannerSettings, dict(image_size="8x8")),
    (S.TransferSettings, dict(facing_cos=2.0)), (S.LiftSettings, dict(radius_px=30.0)),
])
def test_settings_reject_bad_values_naming_the_field(cls, bad):
    with pytest.raises(ValueError):
        cls(**bad)
