"""Outputs of a refinement people look at: the pose as JSON and BOP CSV, the per-iteration log, curves and overlay."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
import time
from typing import Callable, Mapping, Sequence

import numpy as np

from ..io.bop_files import PoseEstimate, write_results_csv
from ..io.files import atomic_write_text, staged_outputs
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..io.pose_file import pose_to_json
from ..geometry.pose import Pose
from ..refine import RefineResult
from ..refine.result import ERROR_COLUMNS, IterationRecord
from ..viz.curves import plot_refine_curves
from ..viz.overlay import PoseLayer, draw_pose_overlay, save_png

__all__ = ["write_iterations_csv", "write_refine_outputs", "summary_lines", "REFINE_OUTPUTS"]


def write_iterations_csv(path: str | Path, iterations: list[IterationRecord]) -> Path:
    """One row per evaluated pose (:meth:`~poserefine.refine.result.IterationRecord.row`), columns
    ``iter, stage, total, <terms>, [rot_err_deg, trans_err_mm, add_mm]``."""
    rows = [rec.row() for rec in iterations]
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for row in rows:
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def _stage_note(first: IterationRecord, best: IterationRecord) -> str:
    """Says so when the two losses are those of different windows (the coarse stage's and the full-size one)."""
    a, b = first.stage, best.stage
    return "" if a == b else f" (the first in the {a} window, the best in the {b} one)"


def summary_lines(result: RefineResult, input_notes: Sequence[str] = ()) -> list[str]:
    """A short human summary of a refinement (``input_notes``: the warnings about its inputs)."""
    first, best = result.iterations[0], result.iterations[result.best_iter]
    lines = [
        f"status: {result.status} ({result.message}); best iteration {result.best_iter}, {result.seconds:.1f} s",
        f"M^P: {result.mask_source}; loss terms: {', '.join(result.active_terms)}",
        f"L_self: {first.total:.4f} -> {best.total:.4f}" + _stage_note(first, best),
    ]
    if result.confidence is not None:
        c = result.confidence
        geom = "" if c.geom_mm is None else f", surface distance {c.geom_mm:.1f} mm"
        lines.append(f"confidence: silhouette IoU {c.iou:.2f}, M^P covered {c.explained:.0%}{geom}; "
                     + (f"FLAGGED as probably wrong ({c.reason})" if c.flagged else "not flagged"))
    init = result.init_errors
    if init:
        lines.append(
            f"errors vs ground truth: rotation {init['rot_err_deg']:.2f} -> {best.error('rot_err_deg'):.2f} deg, "
            f"translation {init['trans_err_mm']:.1f} -> {best.error('trans_err_mm'):.1f} mm, "
            f"ADD(-S) {init['add_mm']:.1f} -> {best.error('add_mm'):.1f} mm"
        )
    lines += [f"note: {n}" for n in [*input_notes, *result.notes]]
    return lines


REFINE_OUTPUTS = ("refined.csv", "refined.json", "iterations.csv", "curves.png", "overlay.png")
"""The files of a refinement, written together (staged) by :func:`write_refine_outputs`."""


def write_refine_outputs(
    out_dir: str | Path,
    result: RefineResult,
    frame: Frame,
    mesh: Mesh,
    ids: tuple[int, int, int] = (0, 0, 0),
    gt_pose: Pose | None = None,
    device: str = "cpu",
    input_notes: Sequence[str] = (),
    before: Mapping[str, float] | None = None,
) -> dict[str, Path]:
    """Write ``refined.csv`` (one BOP row, time = seconds), ``refined.json``, ``iterations.csv``, ``curves.png`` and
    ``overlay.png`` (ground truth blue, initial red, refined green) into ``out_dir``.

    All five are written into a staging folder first and moved into ``out_dir`` together once every one is written
    (:func:`~poserefine.io.files.staged_outputs`): a failure leaves an earlier result there complete and untouched.
    ``input_notes`` (warnings about the inputs) go first in ``refined.json``'s ``notes``. ``refined.json``'s
    ``timings_s`` holds the loop's stages and ``call``: where the call's wall time went, in order (``before``: the
    caller's phases before the refinement, such as ``import`` and ``load``; then ``result.phases``; then
    ``outputs``, writing these files) and ``wall``, their sum. Returns the final paths.
    """
    started = time.perf_counter()
    with staged_outputs(out_dir) as stage:
        _write_refine_files(stage, result, frame, mesh, ids, gt_pose, device, input_notes,
                            lambda: _call_timings(before or {}, result.phases, time.perf_counter() - started))
    return {name: Path(out_dir) / name for name in REFINE_OUTPUTS}


def _call_timings(before: Mapping[str, float], phases: Mapping[str, float], outputs: float) -> dict[str, float]:
    call = {**before, **phases, "outputs": outputs}
    return {**call, "wall": sum(call.values())}


def _write_refine_files(out: Path, result: RefineResult, frame: Frame, mesh: Mesh, ids: tuple[int, int, int],
                        gt_pose: Pose | None, device: str, input_notes: Sequence[str],
                        call_timings: Callable[[], dict[str, float]]) -> None:
    scene_id, im_id, obj_id = ids
    paths = {name: out / name for name in REFINE_OUTPUTS}
    write_results_csv(
        paths["refined.csv"],
        [PoseEstimate(scene_id, im_id, obj_id, result.pose, score=float(np.exp(-result.best_loss)), time=result.seconds)],
    )
    doc = {
        "scene_id": scene_id, "im_id": im_id, "obj_id": obj_id,
        "pose": pose_to_json(result.pose), "init_pose": pose_to_json(result.init_pose),
        "status": result.status, "message": result.message, "best_iter": result.best_iter,
        "best_loss": result.best_loss, "iterations_run": len(result.iterations) - 1, "seconds": result.seconds,
        "mask_source": result.mask_source, "active_terms": list(result.active_terms), "notes": [*input_notes, *result.notes],
        "crop_box": list(result.crop_box), "timings_s": result.timings,
        "confidence": None if result.confidence is None else result.confidence.as_dict(),
        "convention": "model-to-camera, OpenCV camera; R row-major; t in metres (t_m) and millimetres (t_mm)",
    }
    if result.hypotheses:
        doc["hypotheses"] = [h.as_json() for h in result.hypotheses]
    if result.init_errors:
        best = result.iterations[result.best_iter]
        doc["errors"] = {k: {"init": result.init_errors[k], "refined": best.error(k)} for k in ERROR_COLUMNS}
    write_iterations_csv(paths["iterations.csv"], result.iterations)
    title = f"obj {obj_id}: {result.status}"
    if result.hypotheses:  # the curves are the winning start's, which need not begin at the given pose
        winner = next(k for k, h in enumerate(result.hypotheses) if h.end is result.pose)
        title += f" (start {winner} of {len(result.hypotheses)}, the lowest loss)"
    plot_refine_curves(paths["curves.png"], [rec.row() for rec in result.iterations], title=title,
                       best_iter=result.best_iter)
    layers = ([PoseLayer("gt", gt_pose)] if gt_pose is not None else []) + [
        PoseLayer("init", result.init_pose), PoseLayer("refined", result.pose)]
    save_png(paths["overlay.png"], draw_pose_overlay(frame.rgb, mesh, frame.K, layers, blend_label="refined", device=device))
    doc["timings_s"] = {**result.timings, "call": call_timings()}  # last: the outputs' own time is in it
    atomic_write_text(paths["refined.json"], json.dumps(doc, indent=2) + "\n")
