"""`warpface.track_file`, the run that `warpface usd` is: its output on the shipped sample is pinned."""
import hashlib
import os

import numpy as np

import warpface
from warpface.usd import read_tracked

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# points, error, key-point positions and confidence of `warpface usd usd_samples/face_capture.usdc OUT --device
# cpu` with the default settings, float32: a change to what the tracker computes changes this digest
SAMPLE_DIGEST = "460633dc1e6f3b63d15e31de0a1020232ffdfe27628a8e880dfe8c1aacef6657"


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
    summary = run.summary("in", out)
    assert summary["mean_mm"] == run.result.final_record().mean_mm and summary["frames"] == 10
