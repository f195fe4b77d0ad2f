"""The iBUG 300-W 68-point landmark numbering, which the detectors emit and the anatomical rules of the tracker
(jaw-contour and brow kernel widths, the lip split, the template's lips, the calibration frame) rely on.

Ids are 0-based: jaw contour 0-16, brows 17-26, nose 27-35, eyes 36-47, outer lip 48-59, inner lip 60-67. A
landmark set "numbered as iBUG" has every landmark id within 0-67; rules that need particular ids are off
without them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["markers", "COUNT", "NAMES", "CONTOUR", "BROWS", "INNER", "RIGHT_EYE", "LEFT_EYE", "MOUTH", "INNER_LIP",
           "UPPER_OUTER_LIP", "LOWER_OUTER_LIP", "CHIN", "CHIN_CONTOUR", "NOSE_BRIDGE", "numbered_as_ibug", "has_contour",
           "width_scale"]

COUNT = 68
CONTOUR = np.arange(0, 17)                  # the jaw contour: silhouette points that slide over the skin
BROWS = np.arange(17, 27)
INNER = np.arange(17, 68)                   # every landmark that is not on the jaw contour
RIGHT_EYE = np.arange(36, 42)               # the image-left eye
LEFT_EYE = np.arange(42, 48)
MOUTH = np.arange(48, 68)
INNER_LIP = tuple(range(60, 68))
# the outer lip's upper and lower vermilion borders: apart even where the inner lips touch
UPPER_OUTER_LIP = (49, 50, 51, 52, 53)
LOWER_OUTER_LIP = (55, 56, 57, 58, 59)
CHIN = 8
# the contour's five points around the chin: they ride on the jawbone, and follow an opening jaw where no other
# landmark does; the rest of the contour is the cheeks' silhouette, which slides as the face turns or the jaw opens
CHIN_CONTOUR = (6, 7, 8, 9, 10)
NOSE_BRIDGE = 27

NAMES = ([f"jaw_{i:02d}" for i in range(17)] + [f"brow_r_{i}" for i in range(5)] + [f"brow_l_{i}" for i in range(5)]
         + [f"nose_bridge_{i}" for i in range(4)] + [f"nose_base_{i}" for i in range(5)]
         + [f"eye_r_{i}" for i in range(6)] + [f"eye_l_{i}" for i in range(6)]
         + [f"lip_outer_{i:02d}" for i in range(12)] + [f"lip_inner_{i}" for i in range(8)])


def numbered_as_ibug(ids: np.ndarray, is_landmark: np.ndarray) -> np.ndarray | None:
    """(M,) bool of the landmarks among key points with ids (M,) that the iBUG rules read: every landmark when each
    id lies within 0-67; those within 0-67 when they hold the inner 51 (17-67) and every other id is 68 or more
    (markers beside them); else None (another numbering: the iBUG rules are off).
    """
    lm = np.asarray(is_landmark, bool)
    ids = np.asarray(ids)
    own = ids[lm]
    if not len(own) or (own < 0).any():
        return None
    if (own < COUNT).all():
        return lm
    return lm & (ids < COUNT) if np.isin(INNER, own).all() else None


def markers(ids: np.ndarray) -> np.ndarray:
    """(M,) bool of the landmark ids (M,) that are markers beside iBUG's landmarks (``numbered_as_ibug``)."""
    lm = numbered_as_ibug(ids, np.ones(len(ids), bool))
    return np.zeros(len(ids), bool) if lm is None else ~lm


def has_contour(ids: np.ndarray, is_landmark: np.ndarray, least: int = 9) -> bool:
    """Whether at least ``least`` of the jaw-contour landmarks (ids 0-16) are among key points numbered as iBUG.
    Detected landmarks leave the contour out by default.
    """
    lm = numbered_as_ibug(ids, is_landmark)
    return lm is not None and int((lm & (np.asarray(ids) <= CONTOUR[-1])).sum()) >= least


def width_scale(ids: np.ndarray, is_landmark: np.ndarray, contour: float, brow: float) -> np.ndarray | None:
    """(M,) kernel-width multipliers: ``contour`` at the jaw-contour landmarks, ``brow`` at the brows, 1 elsewhere
    and at added key points. None when both are 1, or when the key points are not numbered as iBUG.
    """
    lm = numbered_as_ibug(ids, is_landmark)
    if (contour == 1.0 and brow == 1.0) or lm is None:
        return None
    ids = np.asarray(ids)
    out = np.ones(len(ids))
    out[lm & (ids <= CONTOUR[-1])] = contour
    out[lm & (ids >= BROWS[0]) & (ids <= BROWS[-1])] = brow
    return out
