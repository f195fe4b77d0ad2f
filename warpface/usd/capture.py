"""Reading a capture: the input contract of docs/usd-contract.md."""
from __future__ import annotations

import numpy as np
from pxr import Tf, Usd, UsdGeom, UsdShade

from ..capture import Capture
from ..errors import WarpfaceError
from ..frames import select_times
from ..geometry import Topology
from ..settings import CaptureSettings
from .cameras import find_views
from .stage import open_stage

DEFAULT_SCAN = "/Capture/scan"
DEFAULT_KEYPOINTS = "/Capture/landmarks"


def _time_samples(prim) -> list[float]:
    ts = set(UsdGeom.PointBased(prim).GetPointsAttr().GetTimeSamples())
    if prim.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(prim)
        ts |= set(m.GetFaceVertexCountsAttr().GetTimeSamples()) | set(m.GetFaceVertexIndicesAttr().GetTimeSamples())
    return sorted(ts)


def find_scan_prim(stage, path: str, requested: str | None):
    """The scan prim: ``requested``, else /Capture/scan, else the only animated PointBased prim."""
    if requested:
        prim = stage.GetPrimAtPath(requested)
        if not prim or not prim.IsValid():
            raise WarpfaceError(f"{path}: no prim at {requested} (--scan-prim)")
        if not prim.IsA(UsdGeom.PointBased):
            raise WarpfaceError(f"{path}: {requested} is a {prim.GetTypeName() or 'typeless prim'}, expected a PointBased prim (Points or Mesh)")
        return prim
    prim = stage.GetPrimAtPath(DEFAULT_SCAN)
    if prim and prim.IsValid() and prim.IsA(UsdGeom.PointBased):
        return prim
    based = [p for p in stage.Traverse() if p.IsA(UsdGeom.PointBased)]
    if not based:
        raise WarpfaceError(f"{path}: no PointBased prim (Points or Mesh) found, expected a scan at {DEFAULT_SCAN}")
    animated = [p for p in based if len(_time_samples(p)) > 1 and p.GetPath() != DEFAULT_KEYPOINTS]
    if len(animated) == 1:
        return animated[0]
    if not animated:
        raise WarpfaceError(f"{path}: no PointBased prim with more than one time sample; a capture needs at least 2 frames")
    names = ", ".join(str(p.GetPath()) for p in animated[:4])
    raise WarpfaceError(f"{path}: several animated PointBased prims ({names}); choose one with --scan-prim")


def read_capture(path: str, settings: CaptureSettings | None = None, *, detect: bool = False,
                 scan_only: bool = False) -> Capture:
    """Read a capture file into a :class:`Capture`: the prims and frames of ``settings``. Raises WarpfaceError
    with a one-line message on bad input.

    Without a key-points prim, or with ``detect``, cameras carrying ``warpface:image`` are read into
    ``capture.views`` and ``capture.keypoints`` is None: detect them with ``warpface.detect_keypoints``. With
    ``settings.colours`` 'images' the cameras are read beside the key points (``warpface.colours_from_images``
    gives the points their colours), with 'off' no colours are read.
    ``scan_only`` reads neither key points nor cameras (the caller renders the scan to detect in).
    """
    c = settings or CaptureSettings()
    stage = open_stage(path)
    try:
        return _read(stage, path, c.scan_prim, c.keypoints_prim, c.frames, c.reference_frame, detect, scan_only,
                     c.colours)
    except Tf.ErrorException as e:
        msg = str(e).strip().splitlines()[-1][:200] if str(e).strip() else "unreadable data"
        raise WarpfaceError(f"{path}: could not read the capture ({msg})") from None


def capture_times(path: str, settings: CaptureSettings | None = None) -> tuple[np.ndarray, float]:
    """The time codes (T,) float64 that ``settings`` selects from the capture's scan (the reference frame among
    them) and the reference time code, without reading any points. Raises WarpfaceError like :func:`read_capture`.
    """
    c = settings or CaptureSettings()
    stage = open_stage(path)
    prim = find_scan_prim(stage, path, c.scan_prim)
    times = _selected_times(path, prim, str(prim.GetPath()), c.frames, c.reference_frame)
    return times, float(times[0] if c.reference_frame is None else c.reference_frame)


def _read(stage, path, scan_prim, keypoints_prim, frames, reference_frame, detect=False, scan_only=False,
          colour_source="scan") -> Capture:
    warnings: list[str] = []
    prim = find_scan_prim(stage, path, scan_prim)
    sp = str(prim.GetPath())
    times = _selected_times(path, prim, sp, frames, reference_frame)
    pattr = UsdGeom.PointBased(prim).GetPointsAttr()
    scans = []
    for t in times:
        v = pattr.Get(Usd.TimeCode(t))
        a = np.zeros((0, 3), np.float32) if v is None else np.asarray(v, dtype=np.float32).reshape(-1, 3)
        scans.append(a)
    # the scan's own colours; 'images' reads the cameras below, and the caller projects the points into them
    colours = _read_colours(prim, sp, times, scans, warnings) if colour_source == "scan" else None

    # key points: a prim, or cameras with images to detect them in
    kpath = keypoints_prim or DEFAULT_KEYPOINTS
    kprim = stage.GetPrimAtPath(kpath)
    have_prim = bool(kprim) and kprim.IsValid()
    if scan_only:
        return _finish(stage, path, prim, sp, times, scans, None, None, None, kpath, reference_frame, warnings, [],
                       colours=colours)
    views = []
    if detect or not have_prim or colour_source == "images":
        views = find_views(stage, path, "/" + sp.split("/")[1], times)
    if not have_prim and (keypoints_prim is not None or not views):
        raise WarpfaceError(f"{path}: no key-points prim at {kpath}; expected UsdGeomPoints with time-sampled points"
                            f" (--keypoints-prim chooses another) or cameras with warpface:image to detect them in")
    if detect and not views:
        raise WarpfaceError(f"{path}: no camera with a warpface:image attribute under {'/' + sp.split('/')[1]}; "
                            f"landmarks can only be detected in a capture's images")
    if not have_prim or detect:
        return _finish(stage, path, prim, sp, times, scans, None, None, None, kpath, reference_frame, warnings, views,
                       colours=colours)
    keypoints, ids, names, confidence, authored = _read_keypoints(path, kprim, kpath, times)
    cap = _finish(stage, path, prim, sp, times, scans, keypoints, ids, names, kpath, reference_frame, warnings, views,
                  confidence, colours)
    cap.keypoint_ids_authored = authored
    return cap


def _selected_times(path, prim, sp, frames, reference_frame) -> np.ndarray:
    """(T,) float64: the scan's authored time codes that ``frames`` selects, with the reference frame."""
    times = np.array(_time_samples(prim), np.float64)
    if len(times) < 2:
        raise WarpfaceError(f"{path}: {sp} has {len(times)} time sample(s), expected at least 2 frames")
    try:
        sel = select_times(times, frames)
    except ValueError as e:
        raise WarpfaceError(f"--frames: {e}") from None
    if frames is not None and len(sel) == 0:
        raise WarpfaceError(f"{path}: --frames {frames} selects none of the {len(times)} authored time codes "
                            f"({times[0]:g} to {times[-1]:g})")
    if reference_frame is not None:
        hit = np.flatnonzero(np.abs(times - reference_frame) < 1e-6)
        if len(hit) == 0:
            raise WarpfaceError(f"{path}: --reference-frame {reference_frame:g} is not an authored time code of {sp}")
        if hit[0] not in sel:
            sel = np.sort(np.append(sel, hit[0]))
    times = times[sel]
    if len(times) < 2:
        raise WarpfaceError(f"{path}: the selection holds {len(times)} frame, expected at least 2")
    return times


# Rec. 709 luma weights: the registration compares a patch's pattern, for which one channel of brightness is enough
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def _read_colours(prim, sp, times, scans, warnings) -> list | None:
    """Each frame's per-point luminance (n_t,) float32 from the scan's ``primvars:displayColor`` (vertex or varying
    interpolation, one colour per point at every selected time), else for a Mesh from its bound material's texture
    at each vertex (:func:`_texture_colours`), or None where it has neither (a constant colour is none). A colour
    count that does not match the frame's points leaves every frame's colours out, with a warning; a non-finite
    colour becomes its frame's median, with a warning.
    """
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    if not pv or not pv.HasAuthoredValue() or pv.GetInterpolation() not in (UsdGeom.Tokens.vertex,
                                                                            UsdGeom.Tokens.varying):
        return _texture_colours(prim, sp, times, scans, warnings) if prim.IsA(UsdGeom.Mesh) else None
    out = []
    for t, s in zip(times, scans):
        v = pv.ComputeFlattened(Usd.TimeCode(t))
        c = np.zeros((0, 3), np.float32) if v is None else np.asarray(v, np.float32).reshape(-1, 3)
        if len(c) != len(s):
            warnings.append(f"{sp}.primvars:displayColor has {len(c)} colours at time {t:g}, expected {len(s)} (one "
                            f"per point); the capture's colours are not used")
            return None
        lum = c @ LUMA
        bad = ~np.isfinite(lum)
        if bad.any():
            warnings.append(f"{sp}.primvars:displayColor at time {t:g}: {int(bad.sum())} NaN/inf colours, set to the "
                            f"frame's median")
            lum[bad] = np.median(lum[~bad]) if (~bad).any() else 0.0
        out.append(lum.astype(np.float32))
    return out


def _texture_file(prim):
    """The ``inputs:file`` attribute of the UsdUVTexture that feeds the Mesh's bound material (its surface's
    diffuseColor first, else any UsdUVTexture in the material), and the name of the texture coordinates it reads
    (its UsdPrimvarReader_float2's ``inputs:varname``, default "st"); None where there is none.
    """
    material = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    if not material:
        return None
    shaders = [UsdShade.Shader(p) for p in Usd.PrimRange(material.GetPrim()) if p.IsA(UsdShade.Shader)]
    textures = [sh for sh in shaders if sh.GetIdAttr().Get() == "UsdUVTexture"]
    if not textures:
        return None
    surface = material.ComputeSurfaceSource()[0]
    tex = textures[0]
    if surface:
        diffuse = surface.GetInput("diffuseColor")
        src = diffuse.GetConnectedSources()[0] if diffuse else []
        fed = [UsdShade.Shader(x.source.GetPrim()) for x in src]
        tex = next((t for t in fed if t.GetIdAttr().Get() == "UsdUVTexture"), tex)
    file_input = tex.GetInput("file")
    if not file_input:
        return None
    varname = "st"
    st_in = tex.GetInput("st")
    for x in (st_in.GetConnectedSources()[0] if st_in else []):
        reader = UsdShade.Shader(x.source.GetPrim())
        v = reader.GetInput("varname")
        if v and v.Get():
            varname = str(v.Get())
    return file_input.GetAttr(), varname


def _texture_colours(prim, sp, times, scans, warnings) -> list | None:
    """Each frame's per-vertex luminance (n_t,) float32 from a textured Mesh: the bound material's texture image at
    that frame (``inputs:file``, time-sampled for a texture per frame), averaged over about one vertex spacing
    (a vertex stands for the skin around it, not for the texel under it), read at each vertex's texture
    coordinates (vertex or faceVarying interpolation, a face-varying vertex taking the mean of its corners). None
    without a texture; a missing image or texture coordinates leave the colours out, with a warning.
    """
    found = _texture_file(prim)
    if found is None:
        return None
    file_attr, varname = found
    st_pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(varname)
    if not st_pv or not st_pv.HasAuthoredValue():
        warnings.append(f"{sp}: its material's texture has no primvars:{varname} to read it at; the texture is not used")
        return None
    import cv2
    mesh = UsdGeom.Mesh(prim)
    images: dict = {}
    out = []
    for t, s in zip(times, scans):
        tc = Usd.TimeCode(t)
        asset = file_attr.Get(tc)
        path = (asset.resolvedPath or asset.path) if asset is not None else ""
        if path not in images:
            img = cv2.imread(path, cv2.IMREAD_GRAYSCALE) if path else None
            if img is None:
                warnings.append(f"{sp}: its texture {path or '(no file)'} at time {t:g} could not be read; the texture "
                                f"is not used")
                return None
            images[path] = img.astype(np.float32) / 255.0
        uv = np.asarray(st_pv.ComputeFlattened(tc) or [], np.float64).reshape(-1, 2)
        interp = st_pv.GetInterpolation()
        if interp == UsdGeom.Tokens.faceVarying:
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], np.int64)
            if len(idx) != len(uv) or (len(idx) and idx.max() >= len(s)):
                warnings.append(f"{sp}.primvars:{varname} has {len(uv)} face-varying values at time {t:g}, expected "
                                f"{len(idx)}; the texture is not used")
                return None
            count = np.maximum(np.bincount(idx, minlength=len(s)), 1)[:, None]
            uv = np.stack([np.bincount(idx, uv[:, k], minlength=len(s)) for k in (0, 1)], 1) / count
        elif interp not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) or len(uv) != len(s):
            warnings.append(f"{sp}.primvars:{varname} has {len(uv)} {interp} values at time {t:g}, expected one per "
                            f"point ({len(s)}); the texture is not used")
            return None
        out.append(_sample_texture(images[path], uv, len(s)))
    return out


def _sample_texture(img: np.ndarray, uv: np.ndarray, n: int) -> np.ndarray:
    """Luminance (n,) float32 of a grey image (H, W) in [0, 1] at texture coordinates uv (n, 2) (v up, as USD's st),
    bilinear, the image blurred over half the samples' mean spacing (n of them over the texels their coordinates
    span).
    """
    import cv2
    h, w = img.shape
    # the vertices' spacing in texels: the blur keeps what a vertex can tell, not the texel under it
    span = np.ptp(np.clip(uv, 0.0, 1.0), axis=0) * (w, h) if len(uv) else np.zeros(2)
    spacing = np.sqrt(max(float(span[0] * span[1]), 1.0) / max(n, 1))
    if spacing > 1.0:
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * spacing)
    from ..render import bilinear
    return bilinear(img, np.clip(uv[:, 0], 0.0, 1.0) * (w - 1),
                    np.clip(1.0 - uv[:, 1], 0.0, 1.0) * (h - 1)).astype(np.float32)


def _read_keypoints(path, kprim, kpath, times):
    """The key-points prim at ``times``: (keypoints (T, K, 3) float32, NaN where confidence is 0; ids (K,) int64;
    names or None; confidence (T, K) float32 or None; whether ids are authored).
    """
    if not kprim.IsA(UsdGeom.Points):
        raise WarpfaceError(f"{path}: {kpath} is a {kprim.GetTypeName() or 'typeless prim'}, expected UsdGeomPoints")
    kg = UsdGeom.Points(kprim)
    kattr = kg.GetPointsAttr()
    if not kattr.HasAuthoredValue():
        raise WarpfaceError(f"{path}: {kpath}.points has no authored values")
    conf_attr = UsdGeom.PrimvarsAPI(kprim).GetPrimvar("confidence")
    kps, confs, K = [], [], None
    for t in times:
        v = kattr.Get(Usd.TimeCode(t))
        a = np.zeros((0, 3), np.float32) if v is None else np.asarray(v, dtype=np.float32).reshape(-1, 3).copy()
        if K is None:
            K = len(a)
        elif len(a) != K:
            raise WarpfaceError(f"{path}: {kpath} has {len(a)} key points at time {t:g}, expected {K} as in the first "
                                f"frame")
        if conf_attr and conf_attr.HasAuthoredValue():
            c = conf_attr.Get(Usd.TimeCode(t))
            if c is not None and len(c) == K:
                a[np.asarray(c, np.float32) <= 0] = np.nan
                confs.append(np.clip(np.asarray(c, np.float32), 0.0, 1.0))
            else:
                confs.append(np.ones(K, np.float32))
        kps.append(a)
    if not K:
        raise WarpfaceError(f"{path}: {kpath} holds no key points")
    ids_attr = kg.GetIdsAttr()
    ids = np.asarray(ids_attr.Get(), np.int64) if ids_attr.HasAuthoredValue() else np.arange(K, dtype=np.int64)
    if len(ids) != K:
        raise WarpfaceError(f"{path}: {kpath}.ids has {len(ids)} entries, expected {K}")
    names_attr = kprim.GetAttribute("warpface:landmarkNames")
    names = list(names_attr.Get()) if names_attr and names_attr.HasAuthoredValue() else None
    confidence = np.stack(confs) if conf_attr and conf_attr.HasAuthoredValue() else None
    return np.stack(kps), ids, names, confidence, ids_attr.HasAuthoredValue()


def _finish(stage, path, prim, sp, times, scans, keypoints, ids, names, kpath, reference_frame, warnings, views,
            confidence=None, colours=None):

    # frames that cannot be used
    ref_index = 0 if reference_frame is None else int(np.flatnonzero(np.abs(times - reference_frame) < 1e-6)[0])
    keep = np.ones(len(times), bool)
    for i, (t, s) in enumerate(zip(times, scans)):
        # the whole frame at once first (one pass); the rows only where something is not finite
        bad = np.zeros(len(s), bool) if np.isfinite(s).all() else ~np.isfinite(s).all(1)
        if i == ref_index:
            if len(s) == 0:
                raise WarpfaceError(f"{path}: {sp} is empty at the reference frame {t:g}")
            if bad.any():
                raise WarpfaceError(f"{path}: {sp} has {int(bad.sum())} NaN/inf points at the reference frame {t:g}; "
                                    f"the tracked points must all be finite")
            continue
        if bad.any():
            warnings.append(f"{sp} at time {t:g}: dropped {int(bad.sum())} NaN/inf scan points")
            scans[i] = s[~bad]
            if colours is not None:
                colours[i] = colours[i][~bad]
        if len(scans[i]) == 0:
            warnings.append(f"{sp} at time {t:g}: empty frame: not tracked; its output sample comes from its key "
                            f"points or the frames beside it")
            keep[i] = False
    skipped_times, skipped_kp = times[~keep], None if keypoints is None else keypoints[~keep]
    if not keep.all():
        ref_t = times[ref_index]
        times = times[keep]
        scans = [s for s, k in zip(scans, keep) if k]
        if colours is not None:
            colours = [c for c, k in zip(colours, keep) if k]
        if keypoints is not None:
            keypoints = keypoints[keep]
        if confidence is not None:
            confidence = confidence[keep]
        for v in views:
            v.cameras = [c for c, k in zip(v.cameras, keep) if k]
            v.images = [c for c, k in zip(v.images, keep) if k]
        ref_index = int(np.flatnonzero(times == ref_t)[0])
    if len(times) < 2:
        raise WarpfaceError(f"{path}: fewer than 2 usable frames remain in {sp}")

    topology = None
    if prim.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(prim)
        tr = Usd.TimeCode(times[ref_index])
        counts = m.GetFaceVertexCountsAttr().Get(tr)
        idx = m.GetFaceVertexIndicesAttr().Get(tr)
        if counts is not None and idx is not None and len(counts):
            counts = np.asarray(counts, np.int32)
            idx = np.asarray(idx, np.int32)
            n = len(scans[ref_index])
            if counts.sum() != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= n)):
                raise WarpfaceError(f"{path}: {sp} topology at time {times[ref_index]:g} does not match its {n} points")
            topology = Topology(counts, idx)

    mpu_authored = stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit)
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) if mpu_authored else 0.01
    if not mpu_authored:
        warnings.append(f"{path}: metersPerUnit not authored; assuming 0.01 (centimetres)")
    tcps = float(stage.GetTimeCodesPerSecond())
    fps = float(stage.GetFramesPerSecond())
    cap = Capture(path=path, scan_prim=sp, keypoints_prim=kpath, times=times, scans=scans, keypoints=keypoints,
                  keypoint_ids=ids, keypoint_names=names, topology=topology, reference=ref_index,
                  meters_per_unit=mpu, up_axis=str(UsdGeom.GetStageUpAxis(stage)), time_codes_per_second=tcps,
                  frames_per_second=fps, warnings=warnings, views=views, keypoint_confidence=confidence,
                  skipped_times=skipped_times, skipped_keypoints=skipped_kp, colours=colours)
    if keypoints is not None:
        cap.check_keypoints()
    return cap


def describe_capture(path: str) -> str:
    """A human-readable summary of what a USD file holds (for ``warpface info``)."""
    stage = open_stage(path)
    lines = [f"{path}"]
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    authored = stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit)
    lines.append(f"  metersPerUnit {mpu:g}{'' if authored else ' (not authored)'}, upAxis {UsdGeom.GetStageUpAxis(stage)}, "
                 f"timeCodesPerSecond {stage.GetTimeCodesPerSecond():g}, time codes {stage.GetStartTimeCode():g} to "
                 f"{stage.GetEndTimeCode():g}")
    dp = stage.GetDefaultPrim()
    lines.append(f"  defaultPrim {dp.GetPath() if dp else '(none)'}")
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.PointBased):
            attr = UsdGeom.PointBased(prim).GetPointsAttr()
            ts = _time_samples(prim)
            counts = [len(attr.Get(Usd.TimeCode(t)) or []) for t in ts] if ts else [len(attr.Get() or [])]
            extra = ""
            if prim.IsA(UsdGeom.Points) and UsdGeom.Points(prim).GetIdsAttr().HasAuthoredValue():
                extra = ", ids"
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
            if pv and pv.HasAuthoredValue() and pv.GetInterpolation() in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
                extra += ", a colour per point"
            elif prim.IsA(UsdGeom.Mesh) and _texture_file(prim) is not None:
                extra += ", a texture"
            lines.append(f"  {prim.GetPath()} ({prim.GetTypeName()}): {len(ts)} time samples, points "
                         f"{min(counts)}-{max(counts)} per frame{extra}")
        elif prim.IsA(UsdGeom.Camera):
            lines.append(f"  {prim.GetPath()} (Camera)")
    cld = stage.GetRootLayer().customLayerData
    if "warpface" in cld:
        w = cld["warpface"]
        lines.append(f"  warpface {w.get('version', '?')}: {w.get('command', '')}")
        # what the run chose for this capture (TrackResult.notes), one line each
        lines += [f"    {n}" for n in str(w.get("notes", "")).splitlines() if n.strip()]
    return "\n".join(lines)
