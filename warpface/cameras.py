"""Pinhole cameras in OpenCV's convention, and their conversion to and from UsdGeomCamera lens parameters.

OpenCV camera frame: +x right, +y down, +z forward (into the scene). USD camera frame: +x right, +y up, looking down -z.
A world point X maps to the OpenCV frame as ``x_cam = R @ X + t``; pixels are ``K @ x_cam`` over z, with pixel centres
at integer coordinates (OpenCV's convention).

USD lens units are tenths of a scene unit (mm when metersPerUnit is 0.01), and:
    focalLength = fx * hAp / W,   verticalAperture = H * focalLength / fy,
    horizontalApertureOffset = (W/2 - cx) * hAp / W,   verticalApertureOffset = (cy - H/2) * vAp / H.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Camera", "View", "look_at", "usd_lens_from_K", "K_from_usd_lens", "camera_rig", "frame_points"]

# The film width we author when converting from K; only the ratios matter for projection.
DEFAULT_HORIZONTAL_APERTURE = 36.0
_CV_TO_USD = np.diag([1.0, -1.0, -1.0])


@dataclass
class Camera:
    """One calibrated view.

    K: (3, 3) float64 intrinsics in pixels. image_size: (W, H) ints. distortion: (k,) float64 OpenCV coefficients
    (k1, k2, p1, p2[, k3...]) or empty. R: (3, 3) float64 world-to-camera rotation, t: (3,) float64 stage units.
    """

    K: np.ndarray
    image_size: tuple
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))
    name: str = "camera"

    def __post_init__(self):
        self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, np.float64).reshape(3)
        self.distortion = np.asarray(self.distortion, np.float64).ravel()
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) -> pixels (n, 2) float64 and depth z (n,) along the optical axis (stage units).

        Distortion is applied as in ``cv2.projectPoints``.
        """
        X = np.asarray(X, np.float64).reshape(-1, 3)
        xc = X @ self.R.T + self.t
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = xc[:, 0] / z, xc[:, 1] / z
        x, y = self._distort(x, y)
        u = self.K[0, 0] * x + self.K[0, 1] * y + self.K[0, 2]
        v = self.K[1, 1] * y + self.K[1, 2]
        return np.stack([u, v], 1), z

    def _distort(self, x, y):
        d = np.zeros(5)
        d[: min(5, len(self.distortion))] = self.distortion[:5]
        if not d.any():
            return x, y
        k1, k2, p1, p2, k3 = d
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
        return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) -> the pixels an ideal pinhole camera with the same K would see (n, 2)."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if not self.distortion.any() or len(uv) == 0:
            return uv
        import cv2
        return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.distortion, P=self.K).reshape(-1, 2)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (n, 2) -> ray origin (3,) and unit world directions (n, 3)."""
        p = self.undistort_pixels(uv)
        d = np.linalg.solve(self.K, np.concatenate([p, np.ones((len(p), 1))], 1).T).T
        d = d @ self.R   # camera -> world: R^T d, written for row vectors
        return self.centre, d / np.linalg.norm(d, axis=1, keepdims=True)

    def projection_matrix(self) -> np.ndarray:
        """(3, 4) P = K [R | t]."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], 1)

    # USD transform: camera-to-world with the USD camera frame (looking down -z)
    def usd_transform(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotation (3, 3) camera-to-world in USD's camera frame, translation (3,)) for a translate + orient xform."""
        return self.R.T @ _CV_TO_USD, self.centre

    @classmethod
    def from_usd_transform(cls, rotation: np.ndarray, translation: np.ndarray, **kw) -> "Camera":
        """Inverse of :meth:`usd_transform`."""
        Rcw = np.asarray(rotation, np.float64) @ _CV_TO_USD   # OpenCV camera -> world
        R = Rcw.T
        return cls(R=R, t=-R @ np.asarray(translation, np.float64), **kw)


def usd_lens_from_K(K: np.ndarray, image_size, horizontal_aperture: float = DEFAULT_HORIZONTAL_APERTURE) -> dict:
    """OpenCV K (3, 3) and (W, H) -> UsdGeomCamera lens attributes (tenths of a scene unit)."""
    K = np.asarray(K, np.float64)
    W, H = image_size
    hap = float(horizontal_aperture)
    f = K[0, 0] * hap / W
    vap = H * f / K[1, 1]
    return {"focalLength": f, "horizontalAperture": hap, "verticalAperture": vap,
            "horizontalApertureOffset": (W / 2.0 - K[0, 2]) * hap / W,
            "verticalApertureOffset": (K[1, 2] - H / 2.0) * vap / H}


def K_from_usd_lens(lens: dict, image_size) -> np.ndarray:
    """UsdGeomCamera lens attributes and (W, H) -> OpenCV K (3, 3) float64 (zero skew)."""
    W, H = image_size
    f, hap, vap = lens["focalLength"], lens["horizontalAperture"], lens["verticalAperture"]
    fx, fy = f * W / hap, f * H / vap
    cx = W / 2.0 - lens.get("horizontalApertureOffset", 0.0) * W / hap
    cy = H / 2.0 + lens.get("verticalApertureOffset", 0.0) * H / vap
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3, 3), t (3,)) for an OpenCV camera at ``eye`` looking at ``target``, ``up`` up."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)      # image +y is down: x = y cross z with y = -up
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def frame_points(points: np.ndarray, forward, up, *, percentile: float = 2.0) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius of what a front view of points (n, 3) must show: the box between the given
    percentiles (stray outliers must not set the framing), measured across the view (``forward`` the direction the
    face looks, ``up`` the image up).
    """
    P = np.asarray(points, np.float64)
    lo, hi = np.percentile(P, percentile, axis=0), np.percentile(P, 100.0 - percentile, axis=0)
    fwd, upv = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    side = np.cross(upv, fwd)
    ext = hi - lo
    return 0.5 * (lo + hi), 0.5 * float(np.hypot(abs(ext @ side), abs(ext @ upv)))


def camera_rig(centre, radius: float, distance: float, *, yaws_deg=(-35.0, 0.0, 35.0), pitch_deg: float = 0.0,
               image_size=(512, 512), up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0), fill: float = 0.9) -> list[Camera]:
    """A scanner-like rig: cameras on an arc in front of ``centre`` (3,), all looking at it.

    radius: the half-size of what must fit in the image (stage units); distance: from centre to each camera;
    forward: the direction the face looks. The focal length makes a sphere of ``radius`` fill ``fill`` of the
    shorter image side.
    """
    c = np.asarray(centre, np.float64)
    up, fwd = np.asarray(up, np.float64), np.asarray(forward, np.float64)
    W, H = image_size
    f = (min(W, H) / 2.0 * fill) / np.tan(np.arcsin(min(radius / distance, 0.99)))
    K = np.array([[f, 0, (W - 1) / 2.0], [0, f, (H - 1) / 2.0], [0, 0, 1]])
    side = np.cross(up, fwd)
    cams = []
    for i, yaw in enumerate(yaws_deg):
        a, p = np.radians(yaw), np.radians(pitch_deg)
        d = np.cos(p) * (np.cos(a) * fwd + np.sin(a) * side) + np.sin(p) * up
        R, t = look_at(c + distance * d, c, up)
        cams.append(Camera(K=K, image_size=image_size, R=R, t=t, name=f"cam{i}"))
    return cams


@dataclass
class View:
    """One camera of a capture over its selected frames.

    name: the camera's name; prim: its USD path (or ''); cameras: T Camera, one per frame (the rig may move);
    images: T image paths (absolute) or None where that frame has none; image_arrays: optionally T in-memory
    grey images (H, W) uint8 that take the place of the files.
    """

    name: str
    prim: str
    cameras: list
    images: list
    image_arrays: list | None = None

    def image(self, frame: int) -> np.ndarray | None:
        """Frame ``frame``'s grey image (H, W) uint8, or None when it has none; raises FileNotFoundError when the
        file is missing or unreadable.
        """
        if self.image_arrays is not None:
            return self.image_arrays[frame]
        path = self.images[frame]
        if path is None:
            return None
        import cv2
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE) if os.path.isfile(path) else None
        if img is None:
            raise FileNotFoundError(path)
        return img
