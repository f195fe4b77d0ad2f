"""Pictures: the convergence curve of paper Fig. 6. matplotlib is the optional 'plot' extra."""
from __future__ import annotations

import os

from .errors import WarpfaceError

__all__ = ["convergence_plot", "frame_error_plot"]


def _pyplot():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise WarpfaceError("plots need matplotlib: pip install 'warpface[plot]'") from None
    return plt


def _save(fig, plt, path):
    fig.tight_layout()
    tmp = f"{path}.{os.getpid()}.tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def _error_axes(ax, xlabel: str):
    """The axes both error plots share: error to the nearest scan point in mm, from 0, with a light grid."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel("error to nearest scan point (mm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)


def frame_error_plot(times, stats: list, path: str) -> None:
    """Mean and p95 error (mm) per frame (``stats`` from warpface.report.frame_statistics), saved as a PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    ax.plot(times, [s["mean"] for s in stats], "o-", label="mean")
    ax.plot(times, [s["p95"] for s in stats], "s--", label="p95")
    _error_axes(ax, "time code")
    ax.legend()
    _save(fig, plt, path)


def convergence_plot(iterations: list, path: str) -> None:
    """Mean and RMSE error (mm) and key-point count per iteration (IterationRecord rows), saved as a PNG at
    ``path``.
    """
    plt = _pyplot()
    rows = [r for r in iterations if not r.rejected]
    it = [r.iteration for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(it, [r.mean_mm for r in rows], "o-", label="mean error")
    ax.plot(it, [r.rmse_mm for r in rows], "s--", label="RMSE")
    _error_axes(ax, "iteration")
    ax2 = ax.twinx()
    ax2.bar(it, [r.keypoints for r in rows], alpha=0.15, color="k", label="key points")
    ax2.set_ylabel("key points")
    for r in rows:
        if r.stage:
            ax.annotate(r.stage, (r.iteration, r.mean_mm), textcoords="offset points", xytext=(-10, -14),
                        ha="right", fontsize=8)
    ax.legend(loc="upper right")
    ax.set_title("warpface convergence")
    _save(fig, plt, path)
