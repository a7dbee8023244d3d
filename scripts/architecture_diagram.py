"""Draw docs/architecture.png: the data path of one refinement and the packages behind each step.

    python scripts/architecture_diagram.py [OUT.png]

Deterministic (no timestamps in the PNG), so rerunning it without changes leaves the file as it is.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "architecture.png"

# (title, body, modules) of each step of the data path, left to right
STEPS = [
    ("Inputs", "frame: RGB, depth, K\nmesh (metres)\ninitial pose(s)\nM^P: given, predicted\nor from depth",
     "io.frame, io.mesh,\nio.bop, io.folder,\nrefine.masks"),
    ("Comparison window", "square crop around M^P\n(+ initial silhouette)\nsensor crops, K of the\nwindow, loss cache\n(computed once)",
     "refine.setup,\nrefine.window,\ngeometry.camera,\ngeometry.image"),
    ("Render", "RGB, depth and\nDIB-R soft silhouette\nof every pose\nhypothesis in\nthe window",
     "render.renderer,\nrender.raster,\nrender.silhouette"),
    ("Loss terms", "L_mask, L_ab,\nL_ms-ssim, L_perceptual,\nL_geom\n-> L_self\n(per hypothesis)",
     "losses.self_loss,\nlosses.mask, .color,\n.msssim, .perceptual,\n.geometric"),
    ("Optimiser step", "Adam on an axis-angle\nincrement and t,\nthe step schedule;\nbest pose so far\nis kept",
     "refine.refiner,\nrefine.schedule,\nrefine.optim"),
    ("Result and logs", "best pose, status,\nloss terms per\niteration;\nrefined.csv/.json,\ncurves, overlay",
     "refine.result,\nruns.report,\nviz.curves, .overlay"),
]

# who drives the path, and what else the package holds
USERS = [
    ("poserefine refine / demo", "one frame: runs.demo, runs.report"),
    ("poserefine batch / merge", "a dataset: runs.batch, runs.parallel;\nresumable records, BOP results,\nevaluation"),
    ("poserefine study", "loss vs pose error, ablation:\nruns.study (on runs.batch)"),
    ("poserefine finetune", "stage 2: the network's poses replace\nthe optimiser step; L_self trains\nthe network (train.finetune)"),
    ("poserefine train / predict / synth", "stage 1: model, data, train,\nmodel.predict, synth.generate"),
    ("poserefine eval", "ADD(-S), 5 deg 5 cm as bop_toolkit:\neval.metrics, eval.evaluation"),
]

STEP_COLOURS = ["#dbe9f6", "#fde9c9", "#e3f1dc", "#f6dcdc", "#e8e0f3", "#e6e6e6"]


def box(ax, x, y, w, h, colour, title, body, modules=None):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.08", fc=colour, ec="#444444", lw=1.2))
    ax.text(x + w / 2, y + h - 0.16, title, ha="center", va="top", fontsize=10.5, weight="bold")
    ax.text(x + w / 2, y + h - 0.5, body, ha="center", va="top", fontsize=8.3, linespacing=1.25)
    if modules:
        ax.text(x + w / 2, y - 0.1, modules, ha="center", va="top", fontsize=7.6, color="#555555", family="monospace",
                linespacing=1.2)


def arrow(ax, start, end, text=None, rad=0.0, text_at=None):
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=14, lw=1.4, color="#333333",
                                 connectionstyle=f"arc3,rad={rad}"))
    if text:
        ax.text(*text_at, text, ha="center", va="center", fontsize=8, style="italic", color="#333333")


def draw(out: Path = OUT) -> Path:
    fig, ax = plt.subplots(figsize=(15, 6.9))
    ax.set_xlim(0, 15)
    ax.set_ylim(0, 6.9)
    ax.axis("off")
    ax.text(7.5, 6.8, "poserefine: the data path of one refinement (Self6D render-and-compare)", ha="center",
            va="top", fontsize=13, weight="bold")
    w, h, gap, y = 2.15, 1.85, 0.35, 3.75
    xs = [0.25 + i * (w + gap) for i in range(len(STEPS))]
    for x, colour, (title, body, modules) in zip(xs, STEP_COLOURS, STEPS):
        box(ax, x, y, w, h, colour, title, body, modules)
    for a, b in zip(xs[:-1], xs[1:]):
        arrow(ax, (a + w, y + h / 2), (b, y + h / 2))
    # the loop: render -> loss -> step -> render again
    arrow(ax, (xs[4] + w / 2, y + h), (xs[2] + w / 2, y + h), rad=0.35, text="next iteration (--iters)",
          text_at=((xs[2] + xs[4]) / 2 + w / 2, y + h + 0.62))
    ax.text(7.5, 2.45, "Who drives it (cli/ parses the arguments, poserefine/ does the work)", ha="center", va="center",
            fontsize=11, weight="bold")
    uw, uh = 2.3, 1.05
    ux = [0.2 + i * (uw + 0.15) for i in range(len(USERS))]
    for x, (title, body) in zip(ux, USERS):
        ax.add_patch(FancyBboxPatch((x, 0.95), uw, uh, boxstyle="round,pad=0.02,rounding_size=0.06", fc="white",
                                    ec="#777777", lw=1.0, ls="--"))
        ax.text(x + uw / 2, 0.95 + uh - 0.12, title, ha="center", va="top", fontsize=8.8, weight="bold")
        ax.text(x + uw / 2, 0.95 + uh - 0.42, body, ha="center", va="top", fontsize=7.6, linespacing=1.2)
    ax.text(7.5, 0.4, "Conventions: poses model-to-camera (X_cam = R X_model + t), metres inside, BOP files in mm; "
            "OpenCV camera (x right, y down, z forward).", ha="center", va="center", fontsize=8.5, color="#333333")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(draw(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT))
