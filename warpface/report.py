"""A visual report of a tracked result: one HTML page with PNGs beside it.

Convergence curve, per-frame error statistics, error heat-map renders of chosen frames (Warp ray casting for
meshes, splatting for point caches) and the key points over the reference face.
"""
from __future__ import annotations

import html
import os
import shutil

import numpy as np

from .cameras import camera_rig, frame_points
from .errors import WarpfaceError
from .heatmap import heat_colors
from .render import MeshCaster, point_lighting, splat
from .scene import TrackedScene

__all__ = ["write_report", "frame_statistics", "render_frame"]


def frame_statistics(error_mm: np.ndarray) -> list[dict]:
    """Per-frame mean, RMSE, p95 and max (mm) of an error field (T, N) in mm."""
    out = []
    for e in np.asarray(error_mm, np.float64):
        e = e[np.isfinite(e)]
        out.append(dict(mean=float(e.mean()), rmse=float(np.sqrt((e * e).mean())), p95=float(np.percentile(e, 95)),
                        max=float(e.max())))
    return out


def _front_camera(points: np.ndarray, size: int, forward, up):
    c, r = frame_points(points, forward, up, percentile=1.0)
    return camera_rig(c, r, 4.0 * r, yaws_deg=(0.0,), image_size=(size, size), up=up, forward=forward, fill=0.95)[0]


def render_frame(points: np.ndarray, values: np.ndarray, camera, *, triangles: np.ndarray | None, vmax: float,
                 device: str, colors: np.ndarray | None = None) -> np.ndarray:
    """A shaded heat-map image (H, W, 3) uint8 BGR of points (N, 3) carrying values (N,) (or RGB colors (N, 3) in
    [0, 1]), ray cast on ``triangles`` when given, else splatted. Background black.
    """
    W, H = camera.image_size
    col = heat_colors(values, vmax) if colors is None else np.asarray(colors, np.float32)
    if triangles is not None and len(triangles):
        h = MeshCaster(points, triangles, device=device).cast(camera)
        lam = np.clip(-(h.normal * h.direction).sum(-1), 0.0, 1.0)
        tri = triangles[np.maximum(h.face, 0)]
        u, v = h.bary[..., 0:1], h.bary[..., 1:2]
        c = u * col[tri[..., 0]] + v * col[tri[..., 1]] + (1 - u - v) * col[tri[..., 2]]
        img = c * (0.35 + 0.65 * lam[..., None])
        img[~h.hit] = 0.0
    else:
        from .nearest import PointIndex
        idx = PointIndex(points, device=device)
        lam, spacing_px = point_lighting(points, idx.normals().numpy(), camera, cell=idx.cell)
        r = int(np.clip(np.ceil(0.6 * spacing_px), 1, 4))
        chans = []
        for k in range(3):
            im, _ = splat(points, col[:, k] * (0.35 + 0.65 * lam), camera, device=device, radius=r,
                          tolerance=2.0 * idx.cell)
            chans.append(im)
        img = np.nan_to_num(np.stack(chans, -1), nan=0.0)
    return np.clip(img[..., ::-1] * 255.0, 0, 255).astype(np.uint8)


def _keypoint_image(points, triangles, kp, origin, camera, device, vmax):
    import cv2
    img = render_frame(points, np.zeros(len(points)), camera, triangles=triangles, vmax=1.0, device=device,
                       colors=np.full((len(points), 3), 0.75, np.float32))
    uv, z = camera.project(kp)
    for (x, y), zz, o in zip(uv, z, origin):
        if not np.isfinite([x, y]).all() or zz <= 0:
            continue
        colour = (200, 80, 20) if o == "landmark" else (20, 140, 255)   # BGR: blue landmarks, orange added
        cv2.circle(img, (int(round(x)), int(round(y))), 4 if o == "landmark" else 3, colour, -1, cv2.LINE_AA)
    return img


def write_report(tracked: TrackedScene, html_path: str, *, frames: np.ndarray | None = None, size: int = 640,
                 heatmap_max_mm: float = 2.0, forward=(0.0, 0.0, 1.0), device: str = "cpu", source: str = "") -> dict:
    """Write ``html_path`` and its PNGs (in ``<stem>_files/``) for a tracked result from
    ``warpface.usd.read_tracked``. frames: indices to render (default: reference, median and worst frame).
    Returns dict(images=[paths], stats=[per-frame dicts]).
    """
    import cv2
    mmu = tracked.meters_per_unit * 1000.0
    times, P = tracked.times, tracked.points
    T = len(times)
    if tracked.error is None:
        raise WarpfaceError(f"{source}: /Tracked/face has no primvars:trackingError to report")
    err_mm = tracked.error.astype(np.float64) * mmu
    stats = frame_statistics(err_mm)
    ref = tracked.reference
    others = [i for i in range(T) if i != ref] or [ref]
    means = np.array([stats[i]["mean"] for i in others])
    if frames is None:
        frames = sorted({ref, others[int(np.argsort(means)[len(means) // 2])], others[int(np.argmax(means))]})
    tri = tracked.triangles()
    up = (0.0, 0.0, 1.0) if tracked.up_axis.upper() == "Z" else (0.0, 1.0, 0.0)
    cam = _front_camera(P[ref], size, forward, up)
    stem = os.path.splitext(os.path.abspath(html_path))[0]
    final_dir = stem + "_files"
    tmp_dir = f"{final_dir}.{os.getpid()}.tmp"
    shutil.rmtree(tmp_dir, ignore_errors=True)
    os.makedirs(tmp_dir)
    rel = os.path.basename(final_dir)
    items = []
    try:
        from .plots import convergence_plot, frame_error_plot
        try:     # the plots need the optional matplotlib; the renders do not
            frame_error_plot(times, stats, os.path.join(tmp_dir, "frame_error.png"))
            items.append(("Error per frame", "frame_error.png"))
            if tracked.iterations:
                convergence_plot(tracked.iterations, os.path.join(tmp_dir, "convergence.png"))
                items.insert(0, ("Convergence (paper Fig. 6)", "convergence.png"))
        except WarpfaceError:
            pass
        renders = []
        for i in frames:
            img = render_frame(P[i], err_mm[i], cam, triangles=tri, vmax=heatmap_max_mm, device=device)
            name = f"heat_{i:04d}.png"
            cv2.imwrite(os.path.join(tmp_dir, name), img)
            renders.append((f"time {times[i]:g}" + (" (reference)" if i == ref else ""), name))
        kimg = _keypoint_image(P[ref], tri, tracked.keypoints.positions[ref], tracked.keypoints.origin, cam, device,
                               heatmap_max_mm)
        cv2.imwrite(os.path.join(tmp_dir, "keypoints.png"), kimg)
        bar = (heat_colors(np.linspace(0, heatmap_max_mm, 256)[None].repeat(16, 0), heatmap_max_mm)[..., ::-1] * 255)
        cv2.imwrite(os.path.join(tmp_dir, "colorbar.png"), bar.astype(np.uint8))
        page = _html(tracked, stats, times, ref, items, renders, rel, heatmap_max_mm, source)
        tmp_html = f"{html_path}.{os.getpid()}.tmp"
        with open(tmp_html, "w") as f:
            f.write(page)
        if os.path.isdir(final_dir):
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
        os.replace(tmp_html, html_path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return dict(images=[os.path.join(final_dir, n) for _, n in items + renders] + [os.path.join(final_dir, "keypoints.png")],
                stats=stats)


def _html(tr, stats, times, ref, items, renders, rel, vmax, source):
    e = html.escape
    prov = tr.provenance
    n_lm = sum(o == "landmark" for o in tr.keypoints.origin)
    rows = "".join(f"<tr{' class=ref' if i == ref else ''}><td>{times[i]:g}</td><td>{s['mean']:.3f}</td>"
                   f"<td>{s['rmse']:.3f}</td><td>{s['p95']:.3f}</td><td>{s['max']:.3f}</td></tr>"
                   for i, s in enumerate(stats))
    figs = "".join(f"<figure><img src='{rel}/{n}' alt='{e(t)}'><figcaption>{e(t)}</figcaption></figure>" for t, n in items)
    heat = "".join(f"<figure><img src='{rel}/{n}' alt='{e(t)}'><figcaption>{e(t)}</figcaption></figure>" for t, n in renders)
    others = [s for i, s in enumerate(stats) if i != ref] or stats
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>warpface report: {e(os.path.basename(source))}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}}figure{{display:inline-block;margin:0 1em 1em 0}}
img{{max-width:640px;border:1px solid #ccc}}table{{border-collapse:collapse}}td,th{{padding:2px 10px;text-align:right;border-bottom:1px solid #eee}}
tr.ref{{color:#888}}code{{background:#f4f4f4;padding:1px 4px}}</style></head><body>
<h1>warpface report</h1>
<p><code>{e(source)}</code><br>{len(times)} frames, {tr.points.shape[1]} points, {len(tr.keypoints.origin)} key points
({n_lm} landmarks, {len(tr.keypoints.origin) - n_lm} added). Mean error over the non-reference frames
<b>{np.mean([s['mean'] for s in others]):.3f} mm</b>, worst frame {max(s['mean'] for s in others):.3f} mm.</p>
<p>warpface {e(prov.get('version', '?'))} on {e(prov.get('device', '?'))}: <code>{e(prov.get('command', ''))}</code></p>
{figs}
<h2>Error heat maps</h2><p>Distance from each tracked point to the nearest scan point, 0 to {vmax:g} mm:
<img src='{rel}/colorbar.png' alt='colour bar' style='height:12px;width:256px;vertical-align:middle'></p>{heat}
<h2>Key points on the reference face</h2><figure><img src='{rel}/keypoints.png' alt='key points'>
<figcaption>blue: landmarks, orange: added by section 5</figcaption></figure>
<h2>Per-frame error (mm)</h2><table><tr><th>time</th><th>mean</th><th>RMSE</th><th>p95</th><th>max</th></tr>{rows}</table>
</body></html>
"""
