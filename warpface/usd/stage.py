"""Opening and safely writing stages, with one-line errors."""
from __future__ import annotations

import os
import re

import numpy as np
from pxr import Sdf, Tf, Usd, Vt

from ..errors import WarpfaceError


def open_stage(path: str) -> Usd.Stage:
    """Open a USD file for reading or raise WarpfaceError naming the file and the problem."""
    if not os.path.exists(path):
        raise WarpfaceError(f"{path}: no such file")
    if os.path.isdir(path):
        raise WarpfaceError(f"{path}: is a directory, expected a USD file")
    if not os.access(path, os.R_OK):
        raise WarpfaceError(f"{path}: not readable")
    layer = _opened(path, Sdf.Layer.FindOrOpen, path)
    return _opened(path, Usd.Stage.Open, layer)


def _opened(path: str, open_fn, arg):
    """open_fn(arg), or WarpfaceError naming the file when USD cannot read it."""
    try:
        out = open_fn(arg)
    except Tf.ErrorException as e:
        raise WarpfaceError(f"{path}: not a readable USD file ({_first_line(e)})") from None
    if out is None:
        raise WarpfaceError(f"{path}: not a readable USD file")
    return out


# OpenUSD's errors start with where in its C++ source they were raised: "Error in 'pxrInternal_...::Fn' at line N
# in file /path/crateFile.cpp : 'the message'"
_USD_ERROR_PREFIX = re.compile(r"^Error in '[^']*' at line \d+ in file \S+ : ")


def _first_line(e: Exception) -> str:
    """The first line of an OpenUSD error that says what is wrong, without its C++ location, at most 200 chars."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in lines:
        if _USD_ERROR_PREFIX.match(ln):
            return _USD_ERROR_PREFIX.sub("", ln).strip("'")[:200]
        if not ln.startswith("Error"):
            return ln[:200]
    return lines[-1][:200] if lines else type(e).__name__


def check_output_path(out_path: str, *inputs: str) -> None:
    """Refuse output paths that are directories, have no USD extension or name an input."""
    if os.path.isdir(out_path):
        raise WarpfaceError(f"{out_path}: is a directory, expected an output file name")
    ext = os.path.splitext(out_path)[1].lower()
    if ext not in (".usd", ".usdc", ".usda"):
        raise WarpfaceError(f"{out_path}: output must end in .usdc, .usd or .usda, found {ext or 'no extension'!r}")
    for p in inputs:
        if p and os.path.exists(p) and os.path.exists(out_path) and os.path.samefile(p, out_path):
            raise WarpfaceError(f"{out_path}: is the input file; refusing to overwrite it")
        if p and os.path.abspath(p) == os.path.abspath(out_path):
            raise WarpfaceError(f"{out_path}: is the input file; refusing to overwrite it")
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
        raise WarpfaceError(f"{out_path}: directory {parent} does not exist")


class AtomicStage:
    """Create a stage at a temporary name beside ``path``; ``commit`` saves and renames it into place.

    '.usd' is written in the crate (usdc) format; '.usda' as text.
    """

    def __init__(self, path: str):
        self.path = path
        ext = os.path.splitext(path)[1].lower()
        self._tmp = os.path.join(os.path.dirname(os.path.abspath(path)),
                                 f".{os.path.basename(path)}.{os.getpid()}.tmp{'.usda' if ext == '.usda' else '.usdc'}")
        if os.path.exists(self._tmp):
            os.remove(self._tmp)
        self.stage = Usd.Stage.CreateNew(self._tmp)

    def commit(self):
        """Save the temporary layer and rename it over the output path."""
        self.stage.GetRootLayer().Save()
        layer = self.stage.GetRootLayer()
        del self.stage
        del layer
        os.replace(self._tmp, self.path)

    def abort(self):
        """Drop the temporary layer; the output path is left untouched."""
        try:
            del self.stage
        except AttributeError:
            pass
        if os.path.exists(self._tmp):
            os.remove(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False


def vec3f_array(a: np.ndarray, what: str) -> Vt.Vec3fArray:
    """Vt.Vec3fArray from (n, 3) float32, checked first: FromNumpy silently reinterprets bad shapes."""
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what}: expected shape (n, 3), got {a.shape}")
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def float_array(a: np.ndarray, what: str) -> Vt.FloatArray:
    """A Vt.FloatArray from a 1-D float array, checked (``what`` names it in errors)."""
    a = np.asarray(a)
    if a.ndim != 1:
        raise ValueError(f"{what}: expected shape (n,), got {a.shape}")
    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def int_array(a: np.ndarray, what: str) -> Vt.IntArray:
    """A Vt.IntArray from a 1-D int array, checked (``what`` names it in errors)."""
    a = np.asarray(a)
    if a.ndim != 1:
        raise ValueError(f"{what}: expected shape (n,), got {a.shape}")
    return Vt.IntArray.FromNumpy(np.ascontiguousarray(a, dtype=np.int32))
