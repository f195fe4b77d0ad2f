"""FrameSpec parsing, as the USD tools take it: ``0:40x2``, ``1,5,10:20``, ``12``."""
from __future__ import annotations

import numpy as np

__all__ = ["parse_frame_spec", "select_times"]


def parse_frame_spec(spec: str) -> list[tuple[float, float, float]]:
    """'a:bxs' items separated by commas -> [(start, end, stride)], end inclusive. Raises ValueError."""
    def number(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"frame spec {spec!r}: {text!r} is not a time code (expected e.g. 12, 0:40, 0:40x2 "
                             f"or 1,5,10:20)") from None
        if not np.isfinite(v):
            raise ValueError(f"frame spec {spec!r}: {text!r} is not a finite time code")
        return v

    out = []
    for item in spec.replace(" ", "").split(","):
        if not item:
            raise ValueError(f"empty item in frame spec {spec!r}")
        stride = 1.0
        if "x" in item:
            item, s = item.split("x", 1)
            stride = number(s)
            if stride <= 0:
                raise ValueError(f"frame spec {spec!r}: stride must be > 0")
        if ":" in item:
            a, b = item.split(":", 1)
            a, b = number(a), number(b)
            if b < a:
                raise ValueError(f"frame spec {spec!r}: end {b:g} before start {a:g}")
        else:
            a = b = number(item)
        out.append((a, b, stride))
    return out


def select_times(times: np.ndarray, spec: str | None) -> np.ndarray:
    """Indices into ``times`` (T,) of the authored time codes that ``spec`` names; all of them for None."""
    if spec is None:
        return np.arange(len(times))
    keep = np.zeros(len(times), bool)
    for a, b, s in parse_frame_spec(spec):
        k = (times - a) / s
        keep |= (times >= a - 1e-6) & (times <= b + 1e-6) & (np.abs(k - np.round(k)) < 1e-6)
    return np.flatnonzero(keep)
