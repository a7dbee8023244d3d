"""Figures written to files: matplotlib without a display, atomic saving, and the per-iteration curves of one
refinement."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.files import atomic_write
from ..losses import LOSS_TERMS

__all__ = ["pyplot", "save_figure", "plot_refine_curves"]


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (figures go to files; no display is needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int) -> Path:
    """Write ``fig`` to ``path`` atomically (format from the suffix) and close it."""
    atomic_write(path, lambda p: fig.savefig(p, dpi=dpi))
    pyplot().close(fig)
    return Path(path)


def _error_panel(ax, its: np.ndarray, series: list[tuple[list[float], str, str]], ylabel: str) -> None:
    for values, color, label in series:
        ax.plot(its, values, color, label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def plot_refine_curves(path: str | Path, iterations: list[dict], title: str = "", best_iter: int | None = None) -> Path:
    """Loss terms (log scale) and, with ground truth, rotation / translation / ADD(-S) errors against the iteration.

    ``iterations`` holds one dict per evaluated pose (``iter``, ``total``, the terms and, with ground truth,
    ``rot_err_deg``, ``trans_err_mm``, ``add_mm``); a dashed line marks ``best_iter``, and a shaded span the
    refiner's coarse stage (entries with ``stage`` ``"coarse"``: their losses are those of the coarse window).
    """
    plt = pyplot()
    its = np.array([r["iter"] for r in iterations])
    has_gt = "rot_err_deg" in iterations[0]
    fig, axes = plt.subplots(1, 3 if has_gt else 1, figsize=(15 if has_gt else 6, 4), squeeze=False)
    ax = axes[0, 0]
    ax.plot(its, [r["total"] for r in iterations], "k", lw=2, label="L_self")
    for term in LOSS_TERMS:  # a term only some windows have (L_perceptual: the full-size one) leaves gaps
        if any(term in r for r in iterations):
            ax.plot(its, [max(r[term], 1e-8) if term in r else np.nan for r in iterations], lw=1, label=term)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (terms unweighted)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if has_gt:
        _error_panel(axes[0, 1], its, [([r["rot_err_deg"] for r in iterations], "tab:red", "rotation [deg]"),
                                       ([r["trans_err_mm"] for r in iterations], "tab:blue", "translation [mm]")], "error")
        _error_panel(axes[0, 2], its, [([r["add_mm"] for r in iterations], "tab:green", "ADD(-S) [mm]")], "ADD(-S) [mm]")
    if best_iter is not None:
        for a in axes[0]:
            a.axvline(best_iter, color="grey", ls="--", lw=1)
    coarse = [r["iter"] for r in iterations if r.get("stage") == "coarse"]
    if coarse:
        ax.axvspan(min(coarse), max(coarse), color="tab:orange", alpha=0.12, label="coarse window")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    # fixed margins: tight_layout measured every label's extent, about as long as drawing the figure (on the
    # critical path of every refine call)
    fig.subplots_adjust(left=0.06 if has_gt else 0.14, right=0.99, bottom=0.13, top=0.9 if title else 0.96,
                        wspace=0.22)
    return save_figure(fig, path, dpi=100)
