"""Warp kernels of warpface: leaf code only.

Kernels here never allocate, loop on the host or touch USD; the modules in ``warpface`` own devices and
buffers and launch them. Installed as ``warpface.kernels``.
"""
