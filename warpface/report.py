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

__all__ = ["write_report", "frame_statistics", "render_frame", "area_stretch", "placement_landmarks"]


def frame_statistics(error_mm: np.ndarray) -> list[dict]:
    """Per-frame mean, RMSE, p95 and max (mm) of an error field (T, N) in mm."""
    out = []
    for e in np.asarray(error_mm, np.float64):
        e = e[np.isfinite(e)]
        out.append(dict(mean=float(e.mean()), rmse=float(np.sqrt((e * e).mean())), p95=float(np.percentile(e, 95)),
                        max=float(e.max())))
    return out


def area_stretch(rest: np.ndarray, placed: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V,) float64 log2 of how much each vertex's surrounding area grew from the template's own shape rest (V, 3)
    to its placed shape (V, 3), triangles (F, 3), over the whole mesh's growth: 0 where the placement scaled the
    skin as it scaled the face, +1 where it stretched it to twice that area, -1 where it squeezed it to half.
    NaN at a vertex that no triangle uses.
    """
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    a0, a1 = (0.5 * np.linalg.norm(np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]]), axis=1)
              for X in (np.asarray(rest, np.float64), np.asarray(placed, np.float64)))
    V = len(rest)
    s0, s1 = (np.bincount(tri.ravel(), np.repeat(a, 3), minlength=V) for a in (a0, a1))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.log2(s1 / s0) - np.log2(a1.sum() / max(a0.sum(), 1e-300))
    r[s0 <= 0] = np.nan
    return r


def placement_landmarks(template, placed: np.ndarray, tracked: TrackedScene, *, device: str):
    """Where the placement put the template's landmarks, against the capture's at the reference frame.

    template: the :class:`warpface.FaceMesh` the run placed (its points and landmarks in the tracked result's
    units); placed (V, 3): its vertices at the reference frame. Each template landmark rides on the closest
    point of the template's surface. Returns (ids (L,), placed landmarks (L, 3), the capture's (L, 3), distance
    (L,) in stage units) for the ids the two share.
    """
    from .wrap import surface_landmarks
    ref = tracked.reference
    kp = tracked.keypoints
    col = {int(i): k for k, (i, o) in enumerate(zip(kp.ids, kp.origin)) if o == "landmark"}
    keep = [k for k, i in enumerate(template.ids) if int(i) in col and np.isfinite(template.landmarks[k]).all()]
    ids = np.asarray(template.ids, np.int64)[keep]
    tri = template.topology.triangles()
    corners, w = surface_landmarks(template.points, tri, np.asarray(template.landmarks)[keep], device=device)
    at = np.einsum("lk,lkd->ld", w, np.asarray(placed, np.float64)[corners])
    capture = np.asarray(kp.positions[ref], np.float64)[[col[int(i)] for i in ids]]
    return ids, at, capture, np.linalg.norm(at - capture, axis=1)


def _diverging(values: np.ndarray, vmax: float) -> np.ndarray:
    """RGB colours (N, 3) float32 for values (N,) from -vmax (blue) through 0 (white) to +vmax (red); grey at NaN."""
    x = np.clip(np.nan_to_num(np.asarray(values, np.float64) / max(vmax, 1e-12)), -1.0, 1.0)[:, None]
    blue, white, red = np.array([0.15, 0.3, 0.85]), np.ones(3), np.array([0.85, 0.15, 0.1])
    c = np.where(x < 0, white + (blue - white) * -x, white + (red - white) * x)
    c[~np.isfinite(values)] = 0.5
    return c.astype(np.float32)


def _placement_section(tracked, template, cam, tmp_dir, device):
    """The template placement's images and table (HTML), for a result tracked with --template."""
    import cv2
    ref = tracked.reference
    placed = tracked.points[ref]
    mmu = tracked.meters_per_unit * 1000.0
    tri = tracked.triangles()
    stretch = area_stretch(template.points, placed, tri)
    span = float(np.log2(1.5))
    img = render_frame(placed, np.zeros(len(placed)), cam, triangles=tri, vmax=1.0, device=device,
                       colors=_diverging(stretch, span))
    cv2.imwrite(os.path.join(tmp_dir, "placement_stretch.png"), img)
    ids, at, want, dist = placement_landmarks(template, placed, tracked, device=device)
    limg = _grey_face(placed, tri, cam, device)
    (ua, za), (uw, zw) = cam.project(at), cam.project(want)
    for a, b, z1, z2 in zip(ua, uw, za, zw):
        if not (np.isfinite([*a, *b]).all() and z1 > 0 and z2 > 0):
            continue
        pa, pb = tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b)
        cv2.line(limg, pa, pb, (40, 40, 40), 1, cv2.LINE_AA)
        cv2.circle(limg, pb, 4, (200, 80, 20), -1, cv2.LINE_AA)     # BGR: the capture's landmark, blue
        cv2.circle(limg, pa, 3, (180, 40, 200), -1, cv2.LINE_AA)    # the template's, magenta
    cv2.imwrite(os.path.join(tmp_dir, "placement_landmarks.png"), limg)
    d = dist * mmu
    f = np.isfinite(stretch)
    worst = ", ".join(f"{int(i)} ({v:.2f})" for i, v in sorted(zip(ids, d), key=lambda t: -t[1])[:5])
    summary = dict(landmarks=len(ids), landmark_mean_mm=float(d.mean()) if len(d) else float("nan"),
                   landmark_max_mm=float(d.max()) if len(d) else float("nan"),
                   stretched=float((stretch[f] > span).mean()) if f.any() else 0.0,
                   squeezed=float((stretch[f] < -span).mean()) if f.any() else 0.0)
    return summary, worst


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


def _grey_face(points, triangles, camera, device):
    """The face points (N, 3) rendered plain grey (H, W, 3) uint8 BGR, to draw markers on."""
    return render_frame(points, np.zeros(len(points)), camera, triangles=triangles, vmax=1.0, device=device,
                        colors=np.full((len(points), 3), 0.75, np.float32))


def _keypoint_image(points, triangles, kp, origin, camera, device):
    import cv2
    img = _grey_face(points, triangles, camera, device)
    uv, z = camera.project(kp)
    for (x, y), zz, o in zip(uv, z, origin):
        if not np.isfinite([x, y]).all() or zz <= 0:
            continue
        colour = (200, 80, 20) if o == "landmark" else (20, 140, 255)   # BGR: blue landmarks, orange added
        cv2.circle(img, (int(round(x)), int(round(y))), 4 if o == "landmark" else 3, colour, -1, cv2.LINE_AA)
    return img


def write_report(tracked: TrackedScene, html_path: str, *, frames: np.ndarray | None = None, size: int = 640,
                 heatmap_max_mm: float = 2.0, forward=(0.0, 0.0, 1.0), device: str = "cpu", source: str = "",
                 template=None) -> dict:
    """Write ``html_path`` and its PNGs (in ``<stem>_files/``) for a tracked result from
    ``warpface.usd.read_tracked``. frames: indices to render (default: reference, median and worst frame).
    template: for a result tracked with --template, the template as ``warpface.usd.read_target`` reads it,
    converted to the result's units: the page then shows its placement (how the wrap stretched the template's
    skin, and where its landmarks landed against the capture's). Returns dict(images=[paths], stats=[per-frame
    dicts], placement=dict or None).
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
        kimg = _keypoint_image(P[ref], tri, tracked.keypoints.positions[ref], tracked.keypoints.origin, cam, device)
        cv2.imwrite(os.path.join(tmp_dir, "keypoints.png"), kimg)
        bar = (heat_colors(np.linspace(0, heatmap_max_mm, 256)[None].repeat(16, 0), heatmap_max_mm)[..., ::-1] * 255)
        cv2.imwrite(os.path.join(tmp_dir, "colorbar.png"), bar.astype(np.uint8))
        placement = None
        if template is not None:
            if tri is None or template.topology is None or len(template.points) != P.shape[1]:
                raise WarpfaceError(f"{source}: the template has {len(template.points)} points and the result "
                                    f"{P.shape[1]}; expected the mesh this result was tracked with")
            placement = _placement_section(tracked, template, cam, tmp_dir, device)
        page = _html(tracked, stats, times, ref, items, renders, rel, heatmap_max_mm, source, placement)
        tmp_html = f"{html_path}.{os.getpid()}.tmp"
        with open(tmp_html, "w") as f:
            f.write(page)
        if os.path.isdir(final_dir):
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
        os.replace(tmp_html, html_path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    extra = ["placement_stretch.png", "placement_landmarks.png"] if placement else []
    return dict(images=[os.path.join(final_dir, n) for _, n in items + renders]
                + [os.path.join(final_dir, n) for n in ["keypoints.png", *extra]],
                stats=stats, placement=placement[0] if placement else None)


def _placement_html(placement, rel) -> str:
    if placement is None:
        return ""
    p, worst = placement
    e = html.escape
    landmarks = (f"{p['landmarks']} of its landmarks are the capture's too: the placed ones are "
                 f"<b>{p['landmark_mean_mm']:.2f} mm</b>\nfrom the capture's on average, {p['landmark_max_mm']:.2f} mm "
                 f"at most (the farthest: {e(worst)}, id and mm)." if p['landmarks']
                 else "None of its landmark ids is among the capture's landmarks.")
    return f"""<h2>Template placement</h2><p>The template as placed on the reference frame's scan.
{landmarks}
{p['stretched']:.1%} of the vertices have more than 1.5 times, {p['squeezed']:.1%} less than two thirds of, the
area around them that the face's overall scaling gives.</p>
<figure><img src='{rel}/placement_stretch.png' alt='area stretch'><figcaption>area against the template's own
shape: blue two thirds or less, white as scaled, red 1.5 times or more</figcaption></figure>
<figure><img src='{rel}/placement_landmarks.png' alt='placed landmarks'><figcaption>blue: the capture's landmarks,
magenta: where the placement put the template's</figcaption></figure>
"""


def _html(tr, stats, times, ref, items, renders, rel, vmax, source, placement=None):
    e = html.escape
    prov = tr.provenance
    n_lm = sum(o == "landmark" for o in tr.keypoints.origin)
    rows = "".join(f"<tr{' class=ref' if i == ref else ''}><td>{times[i]:g}</td><td>{s['mean']:.3f}</td>"
                   f"<td>{s['rmse']:.3f}</td><td>{s['p95']:.3f}</td><td>{s['max']:.3f}</td></tr>"
                   for i, s in enumerate(stats))
    figs = "".join(f"<figure><img src='{rel}/{n}' alt='{e(t)}'><figcaption>{e(t)}</figcaption></figure>" for t, n in items)
    heat = "".join(f"<figure><img src='{rel}/{n}' alt='{e(t)}'><figcaption>{e(t)}</figcaption></figure>" for t, n in renders)
    others = [s for i, s in enumerate(stats) if i != ref] or stats
    # the choices the tracker made for this capture (TrackResult.notes: the landmark scheme, the head motion, the
    # RBF, the chin, the landmarks' registration), which explain a result more often than its settings do
    notes = [n for n in str(prov.get("notes", "")).splitlines() if n.strip()]
    chose = ("<h2>What the run chose</h2><ul>" + "".join(f"<li>{e(n)}</li>" for n in notes) + "</ul>") if notes else ""
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>warpface report: {e(os.path.basename(source))}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}}figure{{display:inline-block;margin:0 1em 1em 0}}
img{{max-width:640px;border:1px solid #ccc}}table{{border-collapse:collapse}}td,th{{padding:2px 10px;text-align:right;border-bottom:1px solid #eee}}
tr.ref{{color:#888}}code{{background:#f4f4f4;padding:1px 4px}}</style></head><body>
<h1>warpface report</h1>
<p><code>{e(source)}</code><br>{len(times)} frames, {tr.points.shape[1]} points, {len(tr.keypoints.origin)} key points
({n_lm} landmarks, {len(tr.keypoints.origin) - n_lm} added). Mean error over the non-reference frames
<b>{np.mean([s['mean'] for s in others]):.3f} mm</b>, worst frame {max(s['mean'] for s in others):.3f} mm.</p>
<p>warpface {e(prov.get('version', '?'))} on {e(prov.get('device', '?'))}: <code>{e(prov.get('command', ''))}</code></p>
{chose}
{figs}
<h2>Error heat maps</h2><p>Distance from each tracked point to the nearest scan point, 0 to {vmax:g} mm:
<img src='{rel}/colorbar.png' alt='colour bar' style='height:12px;width:256px;vertical-align:middle'></p>{heat}
<h2>Key points on the reference face</h2><figure><img src='{rel}/keypoints.png' alt='key points'>
<figcaption>blue: landmarks, orange: added by section 5</figcaption></figure>
{_placement_html(placement, rel)}
<h2>Per-frame error (mm)</h2><table><tr><th>time</th><th>mean</th><th>RMSE</th><th>p95</th><th>max</th></tr>{rows}</table>
</body></html>
"""
