"""Evaluate pose estimates against a BOP dataset's ground truth: per-instance errors and a per-object table.

The table follows the paper's Table 2: objects as columns, the mean over objects last; rows are ADD(-S) recall at
``k x diameter``, 5 deg 5 cm recall, and mean rotation / translation / ADD(-S) errors. A ground-truth instance without an
estimate counts as a failure (it is in the recall denominators, not in the mean errors). With ``metrics`` naming
``bop19``, the BOP Challenge's average recalls (:mod:`poserefine.eval.average_recall`) come beside it: a table of AR,
AR_VSD, AR_MSSD, AR_MSPD per object, the mean over objects and ``all`` (every target pooled: the dataset's score).
Poses are model-to-camera (metres), OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..errors import InputError
from ..io.bop import BopDataset
from ..io.bop_files import PoseEstimate
from ..io.files import atomic_write_text, check_output_file
from .metrics import add_or_adds_error, is_correct_5deg5cm, is_correct_add, rotation_error_deg, translation_error

if TYPE_CHECKING:
    from .average_recall import Bop19Evaluation

__all__ = ["InstanceResult", "score_estimate", "evaluate", "summarize", "format_table", "write_evaluation",
           "evaluation_paths", "METRICS", "parse_metrics", "AR_ROWS", "format_bop19"]


@dataclass
class InstanceResult:
    """Errors of one ground-truth instance (NaN when it has no estimate); lengths in metres."""

    scene_id: int
    im_id: int
    gt_idx: int
    obj_id: int
    symmetric: bool
    diameter: float
    found: bool
    add: float = math.nan
    rot_err_deg: float = math.nan
    trans_err: float = math.nan
    correct_add: bool = False
    correct_5deg5cm: bool = False


def score_estimate(
    res: InstanceResult, R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, add: float, k: float = 0.1
) -> InstanceResult:
    """Mark ``res`` found by the estimate ``(R_e, t_e)`` of its ground truth ``(R_g, t_g)`` (model-to-camera, metres)
    whose ADD(-S) error is ``add``: rotation / translation errors and the ADD(-S) < ``k`` x diameter and 5 deg 5 cm
    verdicts. Returns ``res``."""
    res.found = True
    res.add = add
    res.rot_err_deg = rotation_error_deg(R_e, R_g)
    res.trans_err = translation_error(t_e, t_g)
    res.correct_add = is_correct_add(add, res.diameter, k)
    res.correct_5deg5cm = is_correct_5deg5cm(res.rot_err_deg, res.trans_err)
    return res


def evaluate(
    dataset: BopDataset,
    estimates: Sequence[PoseEstimate],
    k: float = 0.1,
    scene_ids: Sequence[int] | None = None,
    obj_ids: Sequence[int] | None = None,
) -> list[InstanceResult]:
    """Errors of ``estimates`` for every ground-truth instance of the dataset split (optionally filtered).

    With several instances of one object in an image, each ground truth takes the remaining estimate with the lowest
    ADD(-S) error (greedy, in scene_gt order).
    """
    by_key: dict[tuple[int, int, int], list[PoseEstimate]] = {}
    for e in estimates:
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    points: dict[int, np.ndarray] = {}
    results = []
    for inst in dataset.all_instances(scene_ids, obj_ids):
        info = dataset.object_info(inst.obj_id)
        symmetric = dataset.is_symmetric(inst.obj_id)
        res = InstanceResult(inst.scene_id, inst.im_id, inst.gt_idx, inst.obj_id, symmetric, info.diameter, False)
        candidates = by_key.get((inst.scene_id, inst.im_id, inst.obj_id), [])
        if candidates:
            if inst.obj_id not in points:
                points[inst.obj_id] = dataset.mesh(inst.obj_id).vertices.astype(np.float64)
            pts = points[inst.obj_id]
            g = inst.pose
            errs = [add_or_adds_error(e.pose.R, e.pose.t, g.R, g.t, pts, symmetric) for e in candidates]
            best = int(np.argmin(errs))
            est = candidates.pop(best)
            score_estimate(res, est.pose.R, est.pose.t, g.R, g.t, errs[best], k)
        results.append(res)
    return results


ROWS = (
    ("ADD(-S) recall [%]", "add_recall"),
    ("5deg 5cm recall [%]", "recall_5deg5cm"),
    ("mean rot. error [deg]", "mean_rot_err_deg"),
    ("mean trans. error [mm]", "mean_trans_err_mm"),
    ("mean ADD(-S) [mm]", "mean_add_mm"),
    ("instances", "instances"),
    ("with estimate", "found"),
)


def _stats(rs: Sequence[InstanceResult]) -> dict[str, float]:
    """The table's values over ``rs``: recalls in percent, mean errors over those with an estimate, counts."""
    found = [r for r in rs if r.found]
    mean = lambda xs: float(np.mean(xs)) if xs else math.nan  # noqa: E731
    return {
        "add_recall": 100.0 * sum(r.correct_add for r in rs) / len(rs),
        "recall_5deg5cm": 100.0 * sum(r.correct_5deg5cm for r in rs) / len(rs),
        "mean_rot_err_deg": mean([r.rot_err_deg for r in found]),
        "mean_trans_err_mm": mean([1e3 * r.trans_err for r in found]),
        "mean_add_mm": mean([1e3 * r.add for r in found]),
        "instances": float(len(rs)),
        "found": float(len(found)),
    }


def summarize(results: Sequence[InstanceResult], pooled: bool = False) -> dict[str, dict[str, float]]:
    """Per-object statistics (keys ``"obj_<id>"``) and ``"mean"`` = the mean over objects (counts: sums); with
    ``pooled``, also ``"all"``: the statistics over every instance together."""
    per_obj: dict[str, dict[str, float]] = {}
    for obj_id in sorted({r.obj_id for r in results}):
        per_obj[f"obj_{obj_id}"] = _stats([r for r in results if r.obj_id == obj_id])
    if per_obj:
        keys = next(iter(per_obj.values())).keys()
        mean_row = {}
        for key in keys:
            vals = [v[key] for v in per_obj.values()]
            if key in ("instances", "found"):
                mean_row[key] = float(sum(vals))
            else:
                finite = [v for v in vals if not math.isnan(v)]
                mean_row[key] = float(np.mean(finite)) if finite else math.nan
        per_obj["mean"] = mean_row
        if pooled:
            per_obj["all"] = _stats(results)
    return per_obj


AR_ROWS = (
    ("AR [%]", "ar"),
    ("AR_VSD [%]", "ar_vsd"),
    ("AR_MSSD [%]", "ar_mssd"),
    ("AR_MSPD [%]", "ar_mspd"),
    ("targets", "targets"),
)
"""The rows of the BOP19 table (:meth:`~poserefine.eval.average_recall.Bop19Evaluation.summary`)."""

METRICS = ("add", "bop19")  # add: ADD(-S), 5 deg 5 cm and the errors (always); bop19: also the BOP19 AR
COUNTS = ("instances", "found", "targets")


def parse_metrics(text: str | None) -> tuple[str, ...]:
    """``"add,bop19"`` to the metric sets to evaluate (``add`` always among them); :class:`InputError` naming
    ``--metrics`` for an unknown name."""
    names = [v.strip().lower() for v in (text or "add").split(",") if v.strip()]
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise InputError("--metrics", f"unknown metric {unknown[0]!r}; choose from {', '.join(METRICS)}")
    return tuple(m for m in METRICS if m in names or m == "add")


def _cell(key: str, value: float) -> str:
    if math.isnan(value):
        return "-"
    if key in COUNTS:
        return str(int(value))
    return f"{value:.1f}" if "recall" in key or key.startswith("ar") else f"{value:.2f}"


def format_table(summary: dict[str, dict[str, float]], markdown: bool = False, title: str = "",
                 rows: Sequence[tuple[str, str]] = ROWS) -> str:
    """The summary as a text table (objects as columns, mean last); Markdown when asked; ``rows`` (label, key)
    default to the ADD(-S) table's, :data:`AR_ROWS` for the BOP19 one."""
    cols = list(summary)
    header = ["metric"] + [c.replace("obj_", "obj ") for c in cols]
    body = [[label] + [_cell(key, summary[c][key]) for c in cols] for label, key in rows]
    if markdown:
        lines = [f"**{title}**", ""] if title else []
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "|".join("---" for _ in header) + "|")
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines) + "\n"
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    lines = ([title] if title else []) + [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in body]
    return "\n".join(lines) + "\n"


def format_bop19(bop19: "Bop19Evaluation", title: str = "", markdown: bool = False) -> str:
    """The BOP19 table (:data:`AR_ROWS`; objects, ``mean``, ``all``) and the evaluation's notes, a line each."""
    table = format_table(bop19.summary(), markdown=markdown, title=title, rows=AR_ROWS)
    notes = "".join(f"{'- ' if markdown else ''}note: {n}\n" for n in bop19.notes)
    return table + ("\n" if markdown else "") + notes


def evaluation_paths(results_csv: str | Path, check: bool = False) -> dict[str, Path]:
    """The files :func:`write_evaluation` writes beside ``results_csv``; with ``check``, first make sure they can be
    written (:class:`InputError` naming ``results_csv`` otherwise)."""
    stem = Path(results_csv).with_suffix("")
    paths = {"table_csv": Path(f"{stem}_eval.csv"), "table_md": Path(f"{stem}_eval.md"),
             "errors_csv": Path(f"{stem}_errors.csv")}
    if check:
        for path in paths.values():
            check_output_file(path, str(results_csv))
    return paths


def write_evaluation(
    results: Sequence[InstanceResult], results_csv: str | Path, title: str = "",
    bop19: "Bop19Evaluation | None" = None, bop19_title: str = "",
) -> dict[str, Path]:
    """Write ``<stem>_eval.csv``, ``<stem>_eval.md`` and ``<stem>_errors.csv`` beside the results CSV.

    The CSV has a row per metric (recalls in percent), objects as columns, then ``mean`` (over objects) and ``all``
    (every instance together); with ``bop19`` it also has the rows ``ar``, ``ar_vsd``, ``ar_mssd``, ``ar_mspd`` and
    ``targets`` (``all``: every target pooled, the toolkit's dataset score), and the Markdown file its table.
    """
    paths = evaluation_paths(results_csv)
    summary = summarize(results, pooled=True)
    ar = bop19.summary() if bop19 is not None else {}
    cols = list(summary) + [c for c in ar if c not in summary]
    cols = [c for c in cols if c not in ("mean", "all")] + ["mean", "all"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["metric"] + cols)
    for table, rows in ((summary, ROWS), (ar, AR_ROWS if ar else ())):
        for _, key in rows:
            w.writerow([key] + [table.get(c, {}).get(key, math.nan) for c in cols])
    atomic_write_text(paths["table_csv"], buf.getvalue())
    md = format_table(_without_all(summary), markdown=True, title=title)
    if bop19 is not None:
        md += "\n" + format_bop19(bop19, bop19_title, markdown=True)
    atomic_write_text(paths["table_md"], md)
    buf = io.StringIO()
    if results:
        w = csv.DictWriter(buf, fieldnames=list(asdict(results[0])))
        w.writeheader()
        for r in results:
            w.writerow(asdict(r))
    atomic_write_text(paths["errors_csv"], buf.getvalue())
    return paths


def _without_all(summary: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    return {c: v for c, v in summary.items() if c != "all"}
