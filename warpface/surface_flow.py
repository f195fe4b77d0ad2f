"""The colour flow: tracked points slid along the scan's surface until the skin's pattern around each matches its
reference frame's.

The key points' deformation places the skin between key points by interpolation, and the nearest-point error
cannot see where it slides along smooth skin. A textured capture can: each tracked point's colour in its frame
should be the colour it had in the reference frame. This is Lucas-Kanade optical flow (one window of neighbours a
point, Gauss-Newton steps, an offset a window for changes of light) on the scan's surface instead of an image
plane, with a prior that keeps plain skin where the key points put it; after each step the points go back onto the
scan's planes (the tracker's final snap).

Shapes: T frames, V tracked points; positions in stage units.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .device import copy_to_host, run_split
from .insertion import gather_within
from .kernels import flow as _k
from .nearest import FrameIndex, PointIndex, spatial_order
from .progress import Reporter
from .settings import ColourFlowSettings

__all__ = ["colour_flow"]

# reference neighbours a point's window holds at most (an even subsample of those within the window)
WINDOW_POINTS = 64
# the colour is read from the scan points within this many blur widths (the weight there is exp(-4)): a linear
# fit over a wider disc is biased where the pattern curves, and costs more
READ_REACH = 2.0
# the blur is at least this many point spacings (a read then weighs a few points), the window this many blurs
MIN_BLUR_SPACINGS = 0.75
MIN_WINDOW_BLURS = 5.0


class _Reader:
    """Reads the scan's colour and its surface gradient at points of every frame, chunk by chunk."""

    def __init__(self, scans: FrameIndex, blur: float):
        self.scans, self.blur, self.radius = scans, blur, READ_REACH * blur
        # each frame's exposure: its mean colour (a change of light or of the camera's gain scales every colour)
        c = scans.colours_np
        self.gain = np.array([c[scans.offsets[t]: scans.offsets[t + 1]].mean() if scans.offsets[t + 1] >
                              scans.offsets[t] else 1.0 for t in range(scans.T)], np.float64)
        self.gain = np.where(self.gain > 0, self.gain, 1.0).astype(np.float32)
        self._gain: dict[int, wp.array] = {}

    def read(self, a: int, b: int, queries: wp.array, groups: wp.array, order: wp.array):
        """(value, gradient, normal, variance) (kernels.flow.colour_at) of queries (Q,) vec3 in frames a + groups
        (Q,) of the chunk a..b, taken in ``order`` (Q,) (speed only).
        """
        idx = self.scans.index(a)
        dev = idx.device
        n = queries.shape[0]
        out = (wp.empty(n, dtype=float, device=dev), wp.empty(n, dtype=wp.vec3, device=dev),
               wp.empty(n, dtype=wp.vec3, device=dev), wp.empty(n, dtype=wp.vec2, device=dev))
        grid = idx.grid_at_least(self.radius)   # made here, not by the threads of run_split
        inputs = [grid.id, idx.points, self.scans.chunk_colours(a), self.scans.chunk_normals(a), queries, groups,
                  self._chunk_gain(a, b), float(self.blur), float(self.radius), order]

        def chunk(c0, c1):
            wp.launch(_k.colour_at, dim=c1 - c0, inputs=[*inputs, int(c0)], outputs=list(out), device=dev)

        run_split(dev, n, chunk, module=_k)
        return out

    def _chunk_gain(self, a: int, b: int) -> wp.array:
        """The exposures (b - a,) of the chunk's frames on the device, uploaded once."""
        if a not in self._gain:
            self._gain[a] = wp.array(self.gain[a:b], dtype=float, device=self.scans.device)
        return self._gain[a]


def read_scales(settings: ColourFlowSettings, scans: FrameIndex, mm_per_unit: float) -> tuple[float, float]:
    """The flow's read blur and window (stage units) on these scans: a read holds a few points however sparse the
    scan, and a window several reads.
    """
    blur = max(settings.blur_mm / mm_per_unit, MIN_BLUR_SPACINGS * scans.cell / 3.0)
    return blur, max(settings.window_mm / mm_per_unit, MIN_WINDOW_BLURS * blur)


def colour_flow(positions: np.ndarray, reference: np.ndarray, scans: FrameIndex, ref_frame: int,
                settings: ColourFlowSettings, mm_per_unit: float, snap, report: Reporter):
    """Slide tracked points along the scans until their colours match the reference frame's.

    positions: (T, V, 3) float32 tracked points on the scans (the final snap's output); reference: (V, 3) their
    reference-frame positions, on the reference scan; scans: the FrameIndex of every frame, with colours;
    settings: the flow's; snap: ``snap(P, reference, measure=) -> (P (T, V, 3), distance (T, V), sums (T, 2))``,
    the tracker's projection onto the scans' planes, applied after every step, given P as a host array (T, V, 3)
    or, when every frame is resident on the device, a Warp array (T, V) vec3, and asked for the distances
    (measure=True) at the last step only; report: its progress bar. Returns the snap's output for the final
    positions (the reference frame stays exact).
    """
    dev = scans.device
    s = settings
    blur, window = read_scales(s, scans, mm_per_unit)
    T, V = positions.shape[:2]
    reader = _Reader(scans, blur)
    ref = np.ascontiguousarray(reference, np.float32)
    ref_wp = wp.array(ref, dtype=wp.vec3, device=dev)
    # each point's window: its reference neighbours, fixed over the run (the skin's own neighbourhood)
    nb, start, _ = gather_within(PointIndex(ref, device=dev), ref, np.full(V, -1, np.int64), window,
                                 WINDOW_POINTS, on_device=True)
    start_wp = wp.array(start.astype(np.int32), dtype=wp.int32, device=dev)
    a_ref, b_ref = next((a, b) for a, b in scans.ranges() if a <= ref_frame < b)
    resident = len(scans.ranges()) == 1
    orders = {}

    def order(frames: int) -> wp.array:
        # frame by frame, the points in the reference's spatial order (the flow keeps neighbours together)
        if frames not in orders:
            orders[frames] = wp.array(spatial_order(ref, scans.cell, frames=frames), dtype=wp.int32, device=dev)
        return orders[frames]

    ref_value, _, _, ref_variance = reader.read(a_ref, b_ref, ref_wp,
                                                wp.full(V, ref_frame - a_ref, dtype=wp.int32, device=dev), order(1))
    prior = float((mm_per_unit / s.prior_mm) ** 2)
    start_pos = np.ascontiguousarray(positions, np.float32)
    frame_noise = _FrameNoise(ref_value, ref_variance)
    P = start_pos.copy()
    # per chunk, made once: each flattened point's frame within the chunk, and where the snap left it (the prior's
    # anchor)
    fixed = {a: (wp.array(np.repeat(np.arange(b - a, dtype=np.int32), V), dtype=wp.int32, device=dev),
                 wp.array(start_pos[a:b].reshape(-1, 3), dtype=wp.vec3, device=dev)) for a, b in scans.ranges()}
    out = None
    with report.bar(s.iterations, "colour flow") as bar:
        for step in range(s.iterations):
            Pn = None if resident else np.empty_like(P)
            for a, b in scans.ranges():
                F = b - a
                q = wp.array(P[a:b].reshape(-1, 3), dtype=wp.vec3, device=dev)
                groups, anchor = fixed[a]
                value, grad, normal, variance = reader.read(a, b, q, groups, order(F))
                noise = wp.array(frame_noise(value, variance, F), dtype=float, device=dev)
                moved = wp.empty_like(q)
                inputs = [nb, start_wp, ref_wp, ref_value, ref_variance, value, grad, normal, variance, q,
                          anchor, V,
                          ref_frame - a if a <= ref_frame < b else -1, float(window), noise, prior,
                          float(s.step_mm / mm_per_unit), order(F)]

                def chunk(c0, c1, inputs=inputs, moved=moved):
                    wp.launch(_k.flow_step, dim=c1 - c0, inputs=[*inputs, int(c0)], outputs=[moved], device=dev)

                run_split(dev, F * V, chunk, module=_k)
                if not resident:
                    copy_to_host(moved, Pn[a:b].reshape(-1, 3))
            # every frame resident: the snap takes the moved points where they are
            # only the last step's distances are read
            out = snap(moved.reshape((T, V)) if resident else Pn, ref, measure=step == s.iterations - 1)
            P = np.ascontiguousarray(out[0], np.float32)
            bar.update()
    return out


class _FrameNoise:
    """How much more each frame's reads disagree with the reference reads than their fits' variances say (the
    pattern changes with the skin's stretch and the light; the sampling differs): per frame, the median squared
    difference over the median summed variance, at least 1. Read where the points are now, the difference also
    holds the misplacement the flow is removing, so this errs towards caution, less so with every step.

    The medians come from a sort of each frame's reads on the device; only their middle values come to the host.
    ref_value (V,) float and ref_variance (V,) vec2: the reference reads (kernels.flow.colour_at).
    """

    def __init__(self, ref_value: wp.array, ref_variance: wp.array):
        self.ref_value, self.ref_variance = ref_value, ref_variance
        self.V, self.device = ref_value.shape[0], ref_value.device
        self._scratch: dict[int, tuple] = {}

    def __call__(self, value: wp.array, variance: wp.array, F: int) -> np.ndarray:
        """(F,) float32 ratios of a chunk's reads: value (F * V,) float, variance (F * V,) vec2."""
        V, dev = self.V, self.device
        n = F * V
        if F not in self._scratch:
            starts = np.arange(F, dtype=np.int32) * V
            self._scratch[F] = (wp.empty(2 * n, dtype=float, device=dev), wp.empty(2 * n, dtype=float, device=dev),
                                wp.zeros(2 * n, dtype=wp.int32, device=dev),
                                wp.array(starts, dtype=wp.int32, device=dev),
                                wp.array(starts + V, dtype=wp.int32, device=dev),
                                wp.empty((F, 4), dtype=float, device=dev))
        diff, pred, slots, starts, ends, middles = self._scratch[F]
        readable = wp.zeros(F, dtype=wp.int32, device=dev)
        wp.launch(_k.noise_terms, dim=n, inputs=[value, variance, self.ref_value, self.ref_variance, V],
                  outputs=[diff, pred, readable], device=dev)
        for keys in (diff, pred):
            wp.utils.segmented_sort_pairs(keys, slots, n, starts, ends)
        wp.launch(_k.frame_middles, dim=F, inputs=[diff, pred, readable, V], outputs=[middles], device=dev)
        m, count = middles.numpy(), readable.numpy()
        out = np.ones(F, np.float32)
        two = np.float32(2.0)
        for f in np.flatnonzero(count > 0):
            # numpy's median of float32: the middle value, or the float32 mean of the two middle ones
            d, p = (m[f, 0] + m[f, 1]) / two, (m[f, 2] + m[f, 3]) / two
            out[f] = max(1.0, float(d) / max(float(p), 1e-20))
        return out
