import importlib.util
import os
import sys

import pytest
import warp as wp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _shared_dir() -> str:
    """The shared data: $WARPFACE_SHARED, else ../shared beside the checkout, else ../shared beside the local
    repository this checkout was cloned from (a scratch clone in /tmp has no ../shared of its own).
    """
    if os.environ.get("WARPFACE_SHARED"):
        return os.path.abspath(os.environ["WARPFACE_SHARED"])
    here = os.path.abspath(os.path.join(ROOT, "..", "shared"))
    if os.path.isdir(here):
        return here
    import subprocess
    try:
        origin = subprocess.run(["git", "-C", ROOT, "remote", "get-url", "origin"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        origin = ""
    if origin and os.path.isdir(origin):
        there = os.path.abspath(os.path.join(origin, "..", "shared"))
        if os.path.isdir(there):
            return there
    return here


SHARED = _shared_dir()

wp.config.quiet = True
wp.config.log_level = 30
wp.init()


def _devices():
    devs = ["cpu"]
    if wp.is_cuda_available():
        devs.append("cuda:0")
    return devs


@pytest.fixture(params=_devices())
def device(request):
    """Every device-aware test runs on the CPU, and on CUDA when a GPU is present."""
    return request.param


def load_sample_module():
    spec = importlib.util.spec_from_file_location("make_sample", os.path.join(ROOT, "usd_samples", "make_sample.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def sample():
    return load_sample_module()


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory, sample):
    """A 6-frame, ~3000-point procedural capture on disk, with its ground truth."""
    path = str(tmp_path_factory.mktemp("cap") / "capture.usdc")
    cap = sample.write_capture(path, frames=6, points=4000, seed=3)
    return path, cap


@pytest.fixture(scope="session")
def shared_dir():
    """The shared data (see _shared_dir), or a skip (a failure when WARPFACE_REQUIRE_SHARED=1)."""
    if not os.path.isdir(os.path.join(SHARED, "data", "ict-face")):
        if os.environ.get("WARPFACE_REQUIRE_SHARED") == "1":
            pytest.fail(f"WARPFACE_REQUIRE_SHARED=1 but {SHARED}/data/ict-face is missing")
        pytest.skip("../shared is not present")
    return SHARED


def usd_validation_errors(path):
    from pxr import Usd

    from warpface.usd.validate import usd_validation_errors as v
    return v(Usd.Stage.Open(path))


sys.path.insert(0, os.path.dirname(__file__))
