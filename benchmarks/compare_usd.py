"""Whether two tracking results are the same: every numeric attribute of every prim, at every time sample.

    python benchmarks/compare_usd.py A.usdc B.usdc

Prints how many arrays were compared, how many differ and the largest difference, and where they differ, each
file's mean per-point tracking error (primvars:trackingError over every frame, the scan units); exits 1 if any
differ. Used to check that a change which should not move the output (a faster kernel, another device) does not,
and how far one that does moves its accuracy.
"""
import sys

import numpy as np
from pxr import Usd


def _samples(attr):
    return attr.GetTimeSamples() or [Usd.TimeCode.Default()]


def compare(path_a: str, path_b: str) -> tuple[int, int, float]:
    """(arrays compared, arrays that differ, largest finite difference) of the numeric attributes of A and B."""
    a, b = Usd.Stage.Open(path_a), Usd.Stage.Open(path_b)
    n = differ = 0
    worst = 0.0
    for prim in a.Traverse():
        other = b.GetPrimAtPath(prim.GetPath())
        for attr in prim.GetAttributes():
            attr_b = other.GetAttribute(attr.GetName()) if other else None
            for t in _samples(attr):
                try:
                    xa = np.asarray(attr.Get(t), dtype=np.float64)
                    xb = np.asarray(attr_b.Get(t) if attr_b else None, dtype=np.float64)
                except (TypeError, ValueError):
                    continue            # not numeric (tokens, strings, relationships)
                n += 1
                if xa.shape != xb.shape:
                    differ += 1
                    print(f"{prim.GetPath()}.{attr.GetName()} at {t}: shapes {xa.shape} and {xb.shape}")
                    continue
                both = np.isfinite(xa) & np.isfinite(xb)
                m = float(np.abs(xa - xb)[both].max()) if both.any() else 0.0
                if m > 0 or not np.array_equal(np.isnan(xa), np.isnan(xb)):
                    differ += 1
                    worst = max(worst, m)
    return n, differ, worst


def mean_error(path: str) -> float:
    """The mean of every finite primvars:trackingError value at every time sample of the file."""
    total, count = 0.0, 0
    stage = Usd.Stage.Open(path)
    for prim in stage.Traverse():
        attr = prim.GetAttribute("primvars:trackingError")
        for t in (_samples(attr) if attr else []):
            v = np.asarray(attr.Get(t), dtype=np.float64)
            v = v[np.isfinite(v)]
            total, count = total + float(v.sum()), count + v.size
    return total / count if count else float("nan")


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    n, differ, worst = compare(sys.argv[1], sys.argv[2])
    print(f"compared {n} arrays: {differ} differ, largest difference {worst:g}")
    if differ:
        print(f"mean tracking error: {mean_error(sys.argv[1]):.5f} and {mean_error(sys.argv[2]):.5f}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
