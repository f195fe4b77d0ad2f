"""`warpface batch` and frame windows on a real local Ray instance (CPU): outputs equal single runs, failures
become rows, a finished output is not redone, a killed worker is retried, and windowed tracking has no seams.
"""
import json
import os
import sys

import numpy as np
import pytest

ray = pytest.importorskip("ray")

import warpface  # noqa: E402
from warpface.batch import BatchRow, read_rows, split_windows, track_many, track_windows  # noqa: E402
from warpface.errors import WarpfaceError  # noqa: E402
from warpface.usd import check_file, read_tracked  # noqa: E402

FAST = ["--device", "cpu", "--iterations", "1"]


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def captures(tmp_path_factory, sample):
    d = tmp_path_factory.mktemp("batch")
    paths = []
    for i in range(3):
        p = str(d / f"take{i}.usdc")
        sample.write_capture(p, frames=5, points=1500, seed=10 + i)
        paths.append(p)
    bad = str(d / "broken.usda")
    with open(bad, "w") as f:
        f.write("#usda 1.0\ndef Xform \"Capture\" {\n")
    return d, paths, bad


def _settings():
    return warpface.PipelineSettings(track=warpface.TrackSettings(device="cpu", insertion=warpface.InsertionSettings(
        iterations=1)))


def test_a_batch_equals_single_runs_and_reports_the_broken_file(local_ray, captures, tmp_path):
    from warpface.cli import main
    d, paths, bad = captures
    out = str(tmp_path / "out")
    code = main(["batch", *paths, bad, "-o", out, "-q", *FAST])
    assert code == 1
    records = json.load(open(os.path.join(out, "batch.json")))
    assert [r["status"] for r in records] == ["tracked"] * 3 + ["failed"]
    assert "broken.usda" in records[3]["error"] and records[3]["output"].endswith("broken.usdc")
    assert all(r["frames"] == 5 and r["mean_mm"] > 0 and r["node"] for r in records[:3])
    for p in paths:
        single = str(tmp_path / ("single_" + os.path.basename(p)))
        assert main(["usd", p, single, "-q", *FAST]) == 0
        a, b = read_tracked(single), read_tracked(os.path.join(out, os.path.basename(p)))
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.error, b.error)
        assert check_file(os.path.join(out, os.path.basename(p))) == []
    assert not os.path.exists(os.path.join(out, "broken.usdc"))


def test_a_stopped_batch_resumes_and_redoes_only_what_is_missing(local_ray, captures, tmp_path):
    _, paths, _ = captures
    out = str(tmp_path / "out")
    rows = read_rows(paths)
    first = track_many(rows, _settings(), out)
    assert [r.status for r in first] == ["tracked"] * 3
    os.remove(first[1].output)
    again = track_many(rows, _settings(), out)
    assert [r.status for r in again] == ["skipped", "tracked", "skipped"]
    # other options make the outputs stale; --force redoes current ones
    changed = warpface.PipelineSettings(track=warpface.TrackSettings(device="cpu"))
    assert [r.status for r in track_many(rows[:1], changed, out)] == ["tracked"]
    assert [r.status for r in track_many(rows[:1], changed, out, force=True)] == ["tracked"]
    assert json.load(open(os.path.join(out, "batch.json")))[0]["status"] == "tracked"


def test_a_killed_worker_is_retried_and_its_output_is_complete(local_ray, captures, tmp_path, monkeypatch):
    _, paths, _ = captures
    marks = tmp_path / "marks"
    marks.mkdir()
    monkeypatch.setenv("WARPFACE_BATCH_FAULT", str(marks))      # every task's first attempt dies (os._exit)
    recs = track_many(read_rows(paths[:2]), _settings(), str(tmp_path / "out"), retries=1)
    assert [r.status for r in recs] == ["tracked", "tracked"]
    assert len(os.listdir(marks)) == 2                          # both first attempts did die
    assert all(check_file(r.output) == [] for r in recs)
    no_retry = track_many(read_rows(paths[2:]), _settings(), str(tmp_path / "out2"), retries=0)
    assert no_retry[0].status == "failed" and "died" in no_retry[0].error


def test_windows_are_seamless_and_match_the_unsplit_run(local_ray, tmp_path, sample):
    from warpface.batch import seam_motion
    cap = str(tmp_path / "long.usdc")
    truth = sample.write_capture(cap, frames=18, points=2000, seed=4)
    out = str(tmp_path / "windowed.usdc")
    # the insertion's own defaults: a window sees less of the motion, and with its full iterations it makes up for it
    full = warpface.PipelineSettings(track=warpface.TrackSettings(device="cpu"))
    stitched, plan, parts = track_windows(cap, full, window=8, overlap=3, output=out, with_windows=True)
    assert [tuple(s) for s in plan.spans] == [(0, 8), (5, 13), (10, 18)]
    assert check_file(out) == []
    scene = read_tracked(out)
    np.testing.assert_allclose(scene.points, stitched.points)
    assert len(scene.times) == 18 and "windows" in scene.provenance
    for p in parts:                                    # the reference frame is the same points in every window
        np.testing.assert_array_equal(p.points[0], stitched.points[0])
    for seam in seam_motion(plan, parts, stitched):
        assert seam["ratio"] <= 1.1, seam
    # the same windows through a batch: one row, three window tasks, the same stitched points
    rec = track_many([BatchRow(input=cap, output="long")], full, str(tmp_path / "b"), window=8, overlap=3)[0]
    assert rec.status == "tracked" and rec.windows == 3 and rec.frames == 18
    np.testing.assert_array_equal(read_tracked(rec.output).points, scene.points)
    whole = warpface.track_file(cap, str(tmp_path / "whole.usdc"), full).result
    true = truth["truth"]                              # the outliers' rows come after the true samples'
    n = true.shape[1]
    err = [np.linalg.norm(r.points[1:, :n] - true[1:], axis=-1).mean() for r in (stitched, whole)]
    assert err[0] <= 1.05 * err[1], err


def test_manifests_globs_and_overrides(tmp_path, captures):
    d, paths, _ = captures
    man = tmp_path / "takes.json"
    man.write_text(json.dumps([{"input": paths[0], "output": "first", "frames": "0:3"},
                               {"input": paths[1], "reference_frame": 2}]))
    csvm = tmp_path / "takes.csv"
    csvm.write_text(f"input,output,frames\n{os.path.relpath(paths[2], tmp_path)},third,\n")
    rows = read_rows([str(man), str(csvm)])
    assert [r.output for r in rows] == ["first", "take1", "third"]
    assert [r.output for r in read_rows([str(d / "take*.usdc")])] == ["take0", "take1", "take2"]
    assert rows[2].input == paths[2] and rows[2].frames is None
    s = rows[0].settings(_settings())
    assert s.capture.frames == "0:3" and rows[1].settings(_settings()).capture.reference_frame == 2.0
    with pytest.raises(WarpfaceError, match="output name 'take0'"):
        read_rows([paths[0], paths[0]])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"path": "x"}]))
    with pytest.raises(WarpfaceError, match="bad.json: row 1: expected keys"):
        read_rows([str(bad)])
    with pytest.raises(WarpfaceError, match="matches no file"):
        read_rows([str(tmp_path / "none*.usdc")])
    assert BatchRow(input="a.usdc", output="a").settings(_settings()) == _settings()


def test_window_spans():
    assert split_windows(40, 16, 8) == [(0, 16), (8, 24), (16, 32), (24, 40)]
    assert split_windows(10, 16, 8) == [(0, 10)]
    assert split_windows(17, 8, 0) == [(0, 8), (8, 16), (16, 17)]
    with pytest.raises(WarpfaceError, match="--overlap"):
        split_windows(10, 4, 4)


def test_without_ray_the_command_says_how_to_install_it(monkeypatch, captures, tmp_path, capsys):
    from warpface.cli import main
    _, paths, _ = captures
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["batch", paths[0], "-o", str(tmp_path / "o"), "-q", *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "warpface: error: Ray is not installed: pip install 'warpface[ray]'"
