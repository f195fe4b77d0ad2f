"""Error heat-map colours."""
from __future__ import annotations

import numpy as np

__all__ = ["heat_colors"]

# blue -> cyan -> green -> yellow -> red: readable in every DCC viewport, and monotone in lightness to the middle
_STOPS = np.array([[0.05, 0.15, 0.75], [0.0, 0.75, 0.9], [0.1, 0.8, 0.2], [0.95, 0.85, 0.1], [0.85, 0.05, 0.05]],
                  np.float32)


def heat_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """Colours (..., 3) float32 in [0, 1] for values (...) mapped linearly from 0 to vmax (clamped); grey where a
    value is NaN (a frame that was not tracked).
    """
    v = np.asarray(values, np.float32)
    known = np.isfinite(v)
    # float32 throughout (the colours are float32): an int64 index would make every later product float64; each
    # step writes into its own buffer, since a frame of 150k points is written at every sample of a cache
    x = np.where(known, v, np.float32(0.0))
    np.divide(x, np.float32(max(vmax, 1e-12)), out=x)
    np.clip(x, np.float32(0.0), np.float32(1.0), out=x)
    np.multiply(x, np.float32(len(_STOPS) - 1), out=x)
    i = np.minimum(x.astype(np.int32), len(_STOPS) - 2)
    f = x - i.astype(np.float32)
    g = np.float32(1.0) - f
    out = np.empty(v.shape + (3,), np.float32)
    lo = np.empty_like(f)
    for c in range(3):      # channel by channel: three flat gathers instead of one of (..., 3) rows
        s = _STOPS[:, c]
        o = out[..., c]
        np.multiply(g, np.take(s, i), out=lo)
        np.multiply(f, np.take(s, i + 1), out=o)
        np.add(lo, o, out=o)
    if not known.all():
        out[~known] = np.float32(0.5)
    return out
