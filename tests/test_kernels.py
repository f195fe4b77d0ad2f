"""Every kernel module builds for the GPUs warpface runs on, also where no GPU is present (CI): Warp's NVRTC
compiles CUDA code without a driver, so a kernel that only the CPU backend accepts fails here, not on a studio's
first GPU run.
"""
import importlib
import pkgutil
import re

import pytest
import warp as wp
import warpface.kernels

MODULES = sorted(m.name for m in pkgutil.iter_modules(warpface.kernels.__path__))


@pytest.mark.parametrize("name", MODULES)
def test_kernels_compile_for_hopper(name, tmp_path):
    module = importlib.import_module(f"warpface.kernels.{name}")
    kernels = [k for k in vars(module).values() if isinstance(k, wp.Kernel)]
    if not kernels:
        pytest.skip(f"warpface.kernels.{name} defines no kernels")
    wp.init()
    if 90 not in wp.get_cuda_supported_archs():
        pytest.skip("this Warp build cannot compile CUDA code for sm_90")
    files = wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path), use_ptx=True)
    ptx = "".join(p.read_text() for p in files if p.suffix == ".ptx")
    for k in kernels:
        assert re.search(rf"\.entry {re.escape(k.key)}_\w*cuda_kernel_forward", ptx), k.key
