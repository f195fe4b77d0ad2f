"""Hardware floors of the stage benchmarks: each stage's counted work at rates measured on the same device in the
same run.

Four rates, from Warp micro-kernels that keep their operands in registers (or stream one array), on every thread
the stages use (on the CPU, launches split over ``WARPFACE_CPU_THREADS`` as the stages' are):
  pair   one kernel value a second: a 3-vector difference, its squared length, one exp and a weighted 3-vector
         accumulate (an RBF or Gauss-transform term)
  dist   one distance comparison a second: a 3-vector difference, its squared length, a min (a nearest-point or
         radius-query candidate, a linear-kernel value)
  madd   one 3-vector multiply-add a second (a term of a matrix product)
  bytes  bytes a second of a device-to-device copy of a large vec3 array (read + write)

A stage's floor is its counted work at those rates, added (they are not assumed to overlap). It is the time the
counted work needs with no waste: no search overhead, no launch gaps, no cache misses.
"""
from dataclasses import dataclass

import numpy as np
import warp as wp
from _common import timeit

from warpface.device import run_split

STEPS = 256


@wp.kernel
def _pair_rate(centres: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    x = centres[i]
    acc = wp.vec3(0.0)
    c = wp.vec3(0.0)
    for k in range(STEPS):
        d = x - c
        w = wp.exp(-wp.length_sq(d))
        acc += w * c
        c += wp.vec3(1.0e-3, -2.0e-3, 1.5e-3)
    out[i] = acc


@wp.kernel
def _dist_rate(centres: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    i = wp.tid()
    x = centres[i]
    best = float(1.0e30)
    c = wp.vec3(0.0)
    for k in range(STEPS):
        best = wp.min(best, wp.length_sq(x - c))
        c += wp.vec3(1.0e-3, -2.0e-3, 1.5e-3)
    out[i] = best


@wp.kernel
def _madd_rate(centres: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    w = centres[i][0]
    a = wp.vec3(0.0)
    b = wp.vec3(0.0)
    c = wp.vec3(1.0e-3, -2.0e-3, 1.5e-3)
    for k in range(STEPS // 2):
        a += w * c              # two independent chains, as a product's accumulators are
        b += (w + 1.0) * c
        c += wp.vec3(1.0e-6)
    out[i] = a + b


@wp.kernel
def _copy(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[i]


@dataclass(frozen=True)
class Rates:
    """Measured rates of one device: pair and distance evaluations a second, bytes a second."""

    device: str
    pair_per_s: float
    dist_per_s: float
    madd_per_s: float
    bytes_per_s: float

    def seconds(self, *, pairs: float = 0.0, dists: float = 0.0, madds: float = 0.0, nbytes: float = 0.0) -> float:
        """The floor (s) of a stage that must make ``pairs`` pair and ``dists`` distance evaluations and
        ``madds`` 3-vector multiply-adds, and move ``nbytes`` bytes.
        """
        return pairs / self.pair_per_s + dists / self.dist_per_s + madds / self.madd_per_s + nbytes / self.bytes_per_s


_CACHE: dict = {}


def _launch_split(kernel, n, inputs, outputs, device):
    def chunk(a, b):
        wp.launch(kernel, dim=b - a, inputs=[x[a:b] for x in inputs], outputs=[y[a:b] for y in outputs],
                  device=device)

    run_split(device, n, chunk)


def rates(device: str) -> Rates:
    """The :class:`Rates` of ``device``, measured once per run."""
    if device not in _CACHE:
        n = 1 << 16 if device == "cpu" else 1 << 22
        x = wp.array(np.random.default_rng(0).random((n, 3), np.float32), dtype=wp.vec3, device=device)
        o3 = wp.empty(n, dtype=wp.vec3, device=device)
        o1 = wp.empty(n, dtype=float, device=device)
        t = {}
        for name, k, out in (("pair", _pair_rate, o3), ("dist", _dist_rate, o1), ("madd", _madd_rate, o3)):
            _launch_split(k, n, [x], [out], device)          # compile first
            t[name] = timeit(lambda k=k, out=out: _launch_split(k, n, [x], [out], device), device, repeat=3)
        m = 1 << 22 if device == "cpu" else 1 << 26
        a = wp.zeros(m, dtype=wp.vec3, device=device)
        b = wp.empty(m, dtype=wp.vec3, device=device)
        t_copy = timeit(lambda: _launch_split(_copy, m, [a], [b], device), device, repeat=3)
        _CACHE[device] = Rates(device, n * STEPS / t["pair"], n * STEPS / t["dist"], n * STEPS / t["madd"],
                               2 * 12 * m / t_copy)
    return _CACHE[device]


def describe(r: Rates) -> str:
    """One line with the rates, for the tables' titles."""
    return (f"{r.device}: {r.pair_per_s / 1e9:.2f} G pair/s, {r.dist_per_s / 1e9:.2f} G dist/s, "
            f"{r.madd_per_s / 1e9:.2f} G madd/s, {r.bytes_per_s / 1e9:.1f} GB/s")


def versus(measured_s: float, floor_s: float) -> dict:
    """The floor and the measured time's ratio to it, as table cells."""
    return dict(floor_ms=f"{floor_s * 1e3:.3g}", x_floor=f"{measured_s / max(floor_s, 1e-12):.1f}")
