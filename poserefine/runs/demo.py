"""The bundled-sample demo: the foam brick of the YCB-Video sample frame from a documented perturbed initial pose.

:func:`prepare_demo` builds the case (and ``init.csv``), :func:`refine_demo` refines it with the paper's loss and the
frame's visible mask as M^P and evaluates the initial and refined poses. Poses are model-to-camera, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..io.bop import BopDataset
from ..io.bop_files import PoseEstimate, write_results_csv
from ..io.files import atomic_write_text
from ..errors import InputError
from ..geometry.pose import Pose, perturb_pose

if TYPE_CHECKING:  # the refiner loads torch: only refine_demo needs it
    from ..refine import RefineResult

__all__ = ["DEMO_OBJ_ID", "DEMO_ROT_DEG", "DEMO_SEED", "DEMO_TRANS_M", "DemoCase", "DemoOutcome", "demo_initial_pose",
           "prepare_demo", "refine_demo"]

DEMO_OBJ_ID = 21  # the foam brick: the one textured model of the sample
DEMO_SEED = 0
DEMO_ROT_DEG = 15.0
DEMO_TRANS_M = 0.02


def default_sample_root() -> Path:
    """``samples/ycbv-real`` of the source checkout (the package is installed from a clone), else of the cwd."""
    for base in (Path(__file__).resolve().parents[1], Path.cwd()):
        root = base / "samples" / "ycbv-real"
        if root.is_dir():
            return root
    raise InputError("sample_root", "bundled sample samples/ycbv-real not found; run from the poserefine checkout "
                                    "or give the sample's BOP root")


@dataclass
class DemoCase:
    """The demo's sample, the ground truth and initial pose of its object, and the ``init.csv`` holding the latter."""

    dataset: BopDataset
    gt: Pose
    init: Pose
    init_csv: Path


def demo_initial_pose(gt: Pose) -> Pose:
    """The demo's initial pose: the ground truth turned by 15 deg about a random axis and moved by 2 cm (seed 0)."""
    return perturb_pose(gt, np.random.default_rng(DEMO_SEED), (DEMO_ROT_DEG, DEMO_ROT_DEG), (DEMO_TRANS_M, DEMO_TRANS_M))


def prepare_demo(out_dir: Path, sample_root: Path | None = None) -> DemoCase:
    """Load the sample, build the perturbed initial pose and write it as ``out_dir/init.csv`` (BOP results)."""
    ds = BopDataset(sample_root or default_sample_root(), symmetric_obj_ids=(14, 21))
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == DEMO_OBJ_ID)
    init = demo_initial_pose(inst.pose)
    init_csv = Path(out_dir) / "init.csv"
    write_results_csv(init_csv, [PoseEstimate(inst.scene_id, inst.im_id, inst.obj_id, init, score=1.0, time=-1)])
    return DemoCase(ds, inst.pose, init, init_csv)


@dataclass
class DemoOutcome:
    """What :func:`refine_demo` did: the refinement, the files it wrote, and the evaluation tables of the initial and
    the refined pose."""

    result: RefineResult
    paths: dict[str, Path]
    tables: list[str]

    def summary(self) -> list[str]:
        """What the demo prints and keeps in ``summary.txt``: the refinement's summary, then the two tables."""
        from .report import summary_lines

        return [*summary_lines(self.result), *self.tables]


def refine_demo(case: DemoCase, out_dir: str | Path, iters: int = 200, alexnet_weights: str | Path | None = None,
                device: str = "cpu", on_iteration: Callable[[int], None] | None = None,
                objective: str = "unbiased") -> DemoOutcome:
    """Refine the demo's object from ``case.init`` (L_self under ``objective``, the visible mask as M^P, ground truth for the
    logged errors) and write, like ``poserefine refine``, ``refined.csv``, ``refined.json``, ``iterations.csv``,
    ``curves.png`` and ``overlay.png``, plus the evaluation tables ``init_eval.md`` and ``refined_eval.md`` and the
    printed summary ``summary.txt`` (:meth:`DemoOutcome.summary`; the README's demo figures come from it)."""
    from ..eval.evaluation import evaluate, format_table, summarize, write_evaluation
    from ..losses import LossWeights, PerceptualLoss
    from ..refine import GroundTruth, RefineConfig, Refiner
    from .report import write_refine_outputs

    out_dir = Path(out_dir)
    ds = case.dataset
    frame = ds.load_frame(1, 1)
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == DEMO_OBJ_ID)
    mesh = ds.mesh(DEMO_OBJ_ID)
    refiner = Refiner(RefineConfig(iters=iters, weights=LossWeights(), device=device, objective=objective),
                      PerceptualLoss(alexnet_weights))
    result = refiner.refine(frame, mesh, case.init, mask=ds.load_mask_visib(inst),
                            gt=GroundTruth(inst.pose, ds.is_symmetric(DEMO_OBJ_ID)), on_iteration=on_iteration)
    paths = write_refine_outputs(out_dir, result, frame, mesh, (1, 1, DEMO_OBJ_ID), inst.pose, device=device)
    tables = []
    for name, csv_path, ests in (
        ("initial pose", case.init_csv, [PoseEstimate(1, 1, DEMO_OBJ_ID, case.init, time=-1)]),
        ("refined pose", out_dir / "refined.csv", [PoseEstimate(1, 1, DEMO_OBJ_ID, result.pose, time=result.seconds)]),
    ):
        res = evaluate(ds, ests, obj_ids=[DEMO_OBJ_ID])
        tables.append(format_table(summarize(res), title=name))
        write_evaluation(res, csv_path, title=name)
    outcome = DemoOutcome(result, paths, tables)
    paths["summary.txt"] = atomic_write_text(out_dir / "summary.txt", "\n".join(outcome.summary()) + "\n")
    return outcome
