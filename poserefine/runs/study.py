"""The loss-vs-pose-error study (Self6D, Fig. 3) and the per-term ablation (Table 1, here for per-image refinement).

Data path: ground-truth instances of one or more datasets -> initial poses (perturbed ground truth, seeded, or an
initial results CSV) -> for each loss configuration (the full L_self, and with ``ablate`` each term removed) a
resumable batch run (:func:`poserefine.runs.batch.run_batch`) that keeps every iteration's losses and pose errors ->
per-iteration statistics over the instances (mean, std, median, quartiles of L_self, each term, rotation and
translation error and ADD(-S); ADD(-S) recall) -> CSV, the figure, and the ablation table: ADD(-S) recall of the
refined pose (the iterate with the lowest loss, as the refiner returns it) per object and the mean over objects.

An instance stopped early (out of frame) keeps its last pose for the remaining iterations. Errors are measured with
ADD-S for symmetric objects, ADD otherwise, correct below 0.1 x the diameter; poses are model-to-camera, metres.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .batch import MASK_MODES, BatchItem, BatchSettings, DatasetSpec, plan_batch, run_batch
from .parallel import WorkerSettings
from ..settings import setting
from .records import InstanceRecord, read_records
from ..io.bop import BopDataset
from ..io.bop_files import PoseEstimate, read_results_csv, write_results_csv
from ..errors import InputError
from ..io.files import atomic_write_text
from ..losses import LOSS_TERMS
from ..geometry.pose import perturb_pose
from ..refine import RefineConfig
from ..viz.curves import pyplot, save_figure

__all__ = ["StudyConfig", "loss_configs", "perturbed_estimates", "run_study", "iteration_stats", "ablation_table",
           "plot_study"]

QUANTITIES = ("total",) + LOSS_TERMS + ("rot_err_deg", "trans_err_mm", "add_mm")


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs: instances, perturbation, iterations, and which loss configurations.

    Attributes:
        n: instances, shared among the datasets.
        perturb_rot_deg, perturb_trans_mm, perturb_z_weight, seed: the initial poses (see :func:`perturbed_estimates`).
        ablate: also run each configuration without one of the terms.
        masks: the target masks (a mask mode of :func:`poserefine.runs.batch.plan_batch`).
    """

    n: int = setting(100, min=1, help="Instances (cycling over the ground-truth instances, shared among the datasets).")
    # initial poses: ground truth perturbed by exactly this much, seeded per instance
    perturb_rot_deg: float = setting(15.0, min=0, help="Rotation of the initial poses from the ground truth, degrees "
                                                       "(exactly; about a random axis, seeded per instance).")
    perturb_trans_mm: float = setting(20.0, min=0, help="Their translation from it, mm (exactly; in a random direction "
                                                        "with z weighted {perturb_z_weight:g}x, seeded per instance).")
    perturb_z_weight: float = 2.0
    seed: int = 0
    # what is refined
    ablate: bool = setting(False, help="Also run with each loss term removed and write the ablation table.")
    masks: str = setting("mask_visib", help=f"Target masks: {', '.join(MASK_MODES)} or a folder.")


def loss_configs(base: RefineConfig, ablate: bool) -> dict[str, RefineConfig]:
    """``{"full": base}`` plus, with ``ablate``, ``"no_<term>"`` for every term that ``base`` uses."""
    configs = {"full": base}
    if ablate:
        for term in LOSS_TERMS:
            if getattr(base.weights, term) > 0:
                configs[f"no_{term}"] = dataclasses.replace(base, weights=base.weights.without(term))
    return configs


def perturbed_estimates(ds: BopDataset, n: int, rot_deg: float, trans_mm: float, seed: int, offset: int = 0,
                        obj_ids: Sequence[int] | None = None, z_weight: float = 2.0,
                        require_mask: bool = True) -> list[PoseEstimate]:
    """``n`` initial poses: ground truth perturbed by exactly ``rot_deg`` (random axis) and ``trans_mm`` (random
    direction, z weighted by ``z_weight``), cycling over the dataset's instances; instance ``j`` (counting from
    ``offset`` across datasets) uses the generator seeded with ``(seed, j)``, so any subset is reproducible."""
    gts = [g for g in ds.all_instances(obj_ids=obj_ids) if g.mask_visib_path is not None or not require_mask]
    if not gts:
        raise InputError(ds.split_dir, "no ground-truth instances (with visible masks) to perturb")
    out = []
    for j in range(n):
        g = gts[j % len(gts)]
        rng = np.random.default_rng([seed, offset + j])
        pose = perturb_pose(g.pose, rng, (rot_deg, rot_deg), (trans_mm * 1e-3, trans_mm * 1e-3), z_weight)
        out.append(PoseEstimate(g.scene_id, g.im_id, g.obj_id, pose, 1.0))
    return out


def _split_counts(n: int, num_datasets: int) -> list[int]:
    """``n`` instances shared equally among the datasets (the first ones take the remainder)."""
    return [n // num_datasets + (1 if k < n % num_datasets else 0) for k in range(num_datasets)]


def iteration_stats(records: Sequence[InstanceRecord], diameters: dict[str, float], iters: int) -> dict[str, np.ndarray]:
    """Per-iteration statistics over instances.

    Args:
        records: batch records with ``iterations`` (logged with ground truth).
        diameters: record key -> object diameter (metres).
        iters: number of optimisation steps (``iters + 1`` evaluated poses).

    Returns:
        ``{"<quantity>_<stat>": (iters + 1,)}`` for stat in mean, std, median, p25, p75 and quantity in total, each
        term, rot_err_deg, trans_err_mm, add_mm; ``"add_recall"`` (percent) and ``"count"``.
    """
    recs = [r for r in records if r.iterations]
    out: dict[str, np.ndarray] = {"iter": np.arange(iters + 1)}
    if not recs:
        return out
    for q in QUANTITIES:
        rows = []
        for r in recs:
            vals = [it.get(q, math.nan) for it in r.iterations][: iters + 1]
            if all(math.isnan(v) for v in vals):
                continue
            vals = vals + [vals[-1]] * (iters + 1 - len(vals))  # stopped early: the pose stays where it stopped
            rows.append(vals)
        if not rows:
            continue
        a = np.asarray(rows, dtype=np.float64)
        out[f"{q}_mean"] = a.mean(0)
        out[f"{q}_std"] = a.std(0)
        out[f"{q}_median"] = np.median(a, 0)
        out[f"{q}_p25"] = np.percentile(a, 25, 0)
        out[f"{q}_p75"] = np.percentile(a, 75, 0)
        if q == "add_mm":
            d = np.asarray([diameters[r.key] for r in recs])[:, None] * 1e3
            out["add_recall"] = 100.0 * (a < 0.1 * d).mean(0)
    out["count"] = np.full(iters + 1, len(recs))
    return out


def write_stats_csv(path: Path, stats: dict[str, np.ndarray]) -> Path:
    keys = list(stats)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys)
    for i in range(len(stats["iter"])):
        w.writerow([f"{stats[k][i]:.6g}" for k in keys])
    return atomic_write_text(path, buf.getvalue())


CONFIG_LABELS = {"full": "L_self (all terms)", "init": "initial poses"}


def _label(name: str) -> str:
    return CONFIG_LABELS.get(name, f"w/o L_{name[3:]}" if name.startswith("no_") else name)


def _object_order(label: str) -> tuple[str, int]:
    """``"<dataset> <obj_id>"`` labels sort by dataset, then numerically by object id."""
    dataset, obj_id = label.rsplit(" ", 1)
    return dataset, int(obj_id)


def ablation_table(records: dict[str, list[InstanceRecord]], objects: dict[str, str],
                   diameters: dict[str, float]) -> tuple[str, list[list]]:
    """Table 1 layout: rows = initial poses, each configuration; columns = objects, then the mean over objects.

    Args:
        records: configuration -> its records (the records of ``full`` also give the initial errors).
        objects: record key -> object label (``"<dataset> <obj_id>"``).
        diameters: record key -> diameter, metres.

    Returns:
        The markdown table and its rows (label, per-object recalls, mean).
    """
    labels = sorted(set(objects.values()), key=_object_order)

    def recalls(recs: list[InstanceRecord], stage: str) -> list[float]:
        per_obj = []
        for lab in labels:
            hits = [r.errors[stage]["add_mm"] < 100.0 * diameters[r.key] for r in recs
                    if objects.get(r.key) == lab and r.errors]
            fails = [r for r in recs if objects.get(r.key) == lab and not r.errors]
            per_obj.append(100.0 * sum(hits) / max(len(hits) + len(fails), 1) if hits or fails else math.nan)
        return per_obj

    order = ["init"] + [c for c in records if c != "full"] + (["full"] if "full" in records else [])
    rows = []
    for name in order:
        recs = records["full" if name == "init" else name]
        vals = recalls(recs, "init" if name == "init" else "refined")
        rows.append([_label(name)] + vals + [float(np.nanmean(vals)) if vals else math.nan])
    head = "| | " + " | ".join(labels) + " | Mean |"
    lines = [head, "|" + "---|" * (len(labels) + 2)]
    for row in rows:
        lines.append(f"| {row[0]} | " + " | ".join("-" if math.isnan(v) else f"{v:.1f}" for v in row[1:]) + " |")
    return "\n".join(lines) + "\n", rows


def plot_study(path: Path, stats: dict[str, dict[str, np.ndarray]], title: str = "") -> Path:
    """Fig. 3 style: L_self, each term (relative to its start), rotation / translation error and ADD(-S) recall
    against the iteration; with several configurations, the recall and errors of each."""
    plt = pyplot()
    full = stats["full"]
    it = full["iter"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    ax = axes[0, 0]
    ax.plot(it, full["total_mean"], color="k", label="mean")
    ax.plot(it, full["total_median"], color="k", ls="--", label="median")
    ax.fill_between(it, full["total_p25"], full["total_p75"], color="k", alpha=0.15, label="25-75 %")
    ax.set_title("L_self")
    ax.legend()
    ax = axes[0, 1]
    for term in LOSS_TERMS:
        if f"{term}_mean" in full and abs(full[f"{term}_mean"][0]) > 0:
            ax.plot(it, full[f"{term}_mean"] / full[f"{term}_mean"][0], label=f"L_{term}")
    ax.set_title("loss terms (mean, relative to iteration 0)")
    ax.legend()
    for ax, q, name in ((axes[0, 2], "rot_err_deg", "rotation error [deg]"), (axes[1, 0], "trans_err_mm", "translation error [mm]"),
                        (axes[1, 1], "add_mm", "ADD(-S) [mm]")):
        for cfg, s in stats.items():
            if f"{q}_mean" not in s:
                continue
            line, = ax.plot(it, s[f"{q}_mean"], label=f"{_label(cfg)} mean", lw=2 if cfg == "full" else 1)
            if cfg == "full":
                ax.plot(it, s[f"{q}_median"], color=line.get_color(), ls="--", label="median")
                ax.fill_between(it, s[f"{q}_p25"], s[f"{q}_p75"], color=line.get_color(), alpha=0.15)
        ax.set_title(name)
        ax.legend(fontsize=7)
    ax = axes[1, 2]
    for cfg, s in stats.items():
        if "add_recall" in s:
            ax.plot(it, s["add_recall"], label=_label(cfg), lw=2 if cfg == "full" else 1)
    ax.set_ylim(0, 100)
    ax.set_title("ADD(-S) recall [%] (0.1 d)")
    ax.legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


@dataclass
class _DatasetPlan:
    """One dataset of the study: its name in outputs (``<root folder name>``, made unique), spec, dataset, items."""

    name: str
    spec: DatasetSpec
    ds: BopDataset
    items: list[BatchItem]


def _plan_study(datasets: Sequence[DatasetSpec], study: StudyConfig, out: Path, init_csv: str | Path | None,
                obj_ids: Sequence[int] | None) -> list[_DatasetPlan]:
    """The instances of every dataset (writing their initial poses to ``init_<name>.csv``)."""
    opened = [(spec, spec.open()) for spec in datasets]
    if init_csv is not None and len(opened) != 1:
        raise InputError("init_csv", "an initial results CSV applies to one dataset; use perturbed ground truth with several")
    if init_csv is None:
        for _, ds in opened:
            if not any(g.mask_visib_path is not None for g in ds.all_instances(obj_ids=obj_ids)):
                raise InputError(ds.split_dir, "no ground-truth instances with visible masks")
        counts = _split_counts(study.n, len(opened))
    plans: list[_DatasetPlan] = []
    offset = 0
    for k, (spec, ds) in enumerate(opened):
        name = Path(spec.root).resolve().name
        name = name if name not in [p.name for p in plans] else f"{name}_{k}"
        if init_csv is None:
            ests = perturbed_estimates(ds, counts[k], study.perturb_rot_deg, study.perturb_trans_mm, study.seed, offset,
                                       obj_ids, study.perturb_z_weight, require_mask=study.masks == "mask_visib")
            offset += counts[k]
        else:
            ests = read_results_csv(init_csv, check_times=False)
        write_results_csv(out / f"init_{name}.csv", ests)
        items = [it for it in plan_batch(ds, ests, study.masks, obj_ids=obj_ids) if it.gt_R is not None][: study.n]
        if not items:
            raise InputError(spec.root, "no instance with ground truth to study")
        plans.append(_DatasetPlan(name, spec, ds, items))
    return plans


def _without_missing_perceptual(base: RefineConfig, alexnet_weights: str | None) -> tuple[RefineConfig, list[str]]:
    """``base`` with the perceptual term off when its AlexNet weights are missing, and a note saying so."""
    if base.weights.perceptual > 0:
        from ..losses import PerceptualLoss

        if not PerceptualLoss(alexnet_weights).available:
            return (dataclasses.replace(base, weights=base.weights.without("perceptual")),
                    ["perceptual term off in every configuration: no ImageNet AlexNet weights"])
    return base, []


def _run_configs(configs: dict[str, RefineConfig], plans: Sequence[_DatasetPlan], out: Path, decimate: int | None,
                 alexnet_weights: str | None, **run_args) -> dict[str, list[InstanceRecord]]:
    """One resumable batch run per configuration and dataset (``runs/<config>/<dataset>/``); configuration -> the
    records of its runs, keys prefixed with ``<dataset>/``."""
    records: dict[str, list[InstanceRecord]] = {}
    for cfg_name, cfg in configs.items():
        records[cfg_name] = []
        for plan in plans:
            settings = BatchSettings(plan.spec, cfg, decimate, alexnet_weights, log_iterations=True)
            summary = run_batch(plan.ds, plan.items, settings, out / "runs" / cfg_name / plan.name, evaluate=False,
                                title=f"study {cfg_name}: {plan.name}", **run_args)
            records[cfg_name] += [dataclasses.replace(r, key=f"{plan.name}/{r.key}")
                                  for r in read_records(summary.out_dir / "instances")]
    return records


def _write_figures(out: Path, stats: dict[str, dict[str, np.ndarray]], records: dict[str, list[InstanceRecord]],
                   names: list[str], diameters: dict[str, float], iters: int, title: str) -> dict[str, Path]:
    """``study_<config>.csv`` and ``study.png``; with several datasets also ``study_full_<dataset>.csv`` and
    ``study_<dataset>.png`` (RGB-only and RGB-D datasets can behave differently)."""
    paths = {f"stats_{c}": write_stats_csv(out / f"study_{c}.csv", s) for c, s in stats.items()}
    paths["figure"] = plot_study(out / "study.png", stats, title)
    if len(names) > 1:
        for name in names:
            sub = {c: iteration_stats([r for r in recs if r.key.startswith(name + "/")], diameters, iters)
                   for c, recs in records.items()}
            paths[f"stats_full_{name}"] = write_stats_csv(out / f"study_full_{name}.csv", sub["full"])
            paths[f"figure_{name}"] = plot_study(out / f"study_{name}.png", sub, title.replace(", ".join(names), name))
    return paths


def _write_ablation(out: Path, records: dict[str, list[InstanceRecord]], objects: dict[str, str],
                    diameters: dict[str, float], title: str) -> tuple[str, dict[str, Path]]:
    """``ablation.md`` and ``ablation.csv``; returns the markdown table and the paths."""
    table, rows = ablation_table(records, objects, diameters)
    header = f"ADD(-S) recall [%] at 0.1 d of the refined poses ({title})\n\n"
    paths = {"table_md": atomic_write_text(out / "ablation.md", header + table)}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["config"] + sorted(set(objects.values()), key=_object_order) + ["mean"])
    for row in rows:
        w.writerow([row[0]] + [f"{v:.2f}" for v in row[1:]])
    paths["table_csv"] = atomic_write_text(out / "ablation.csv", buf.getvalue())
    return table, paths


def _final_numbers(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per configuration: the means (and recall) at the last iteration, and with ``_init`` at the first."""
    last = ("total_mean", "rot_err_deg_mean", "trans_err_mm_mean", "add_mm_mean", "add_recall")
    first = ("rot_err_deg_mean", "trans_err_mm_mean", "add_recall")
    return {c: {k: float(s[k][-1]) for k in last if k in s} | {f"{k}_init": float(s[k][0]) for k in first if k in s}
            for c, s in stats.items()}


def run_study(
    datasets: Sequence[DatasetSpec],
    base: RefineConfig,
    study: StudyConfig,
    out_dir: str | Path,
    init_csv: str | Path | None = None,
    obj_ids: Sequence[int] | None = None,
    decimate: int | None = None,
    alexnet_weights: str | None = None,
    workers: int = WorkerSettings.workers,
    threads: int = WorkerSettings.threads,
    progress: bool = True,
) -> dict:
    """Run the study (resumable: rerun with the same arguments to go on) and write its outputs into ``out_dir``.

    Outputs: ``init_<dataset>.csv`` (the initial poses), ``runs/<config>/<dataset>/`` (batch outputs with per-iteration
    records), ``study_<config>.csv`` (per-iteration statistics), ``study.png`` (the figure; with several datasets also
    ``study_<dataset>.png`` and ``study_full_<dataset>.csv``), ``ablation.md`` /
    ``ablation.csv`` (the table), ``study.json`` (settings and final numbers).

    Returns:
        ``{"stats": {config: stats}, "table": markdown, "paths": {...}, "title", "final", "statuses"}``.

    Raises:
        InputError: ``init_csv`` with several datasets, or a dataset without usable ground-truth instances.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plans = _plan_study(datasets, study, out, init_csv, obj_ids)
    names = [p.name for p in plans]
    base, notes = _without_missing_perceptual(base, alexnet_weights)
    if base.schedule is not None and base.schedule.stop:
        # every instance runs all iterations, so the curves average the same number of poses at every iteration
        base = dataclasses.replace(base, schedule=dataclasses.replace(base.schedule, stop=False))
    # one window and one start throughout: the curves follow one refinement's losses and poses (Fig. 3), which a
    # coarse stage would measure differently and a choice among starts would mix
    base = dataclasses.replace(base, coarse_crop_size=None, hypotheses=1)
    records = _run_configs(loss_configs(base, study.ablate), plans, out, decimate, alexnet_weights,
                           workers=workers, threads=threads, progress=progress)
    diameters = {f"{p.name}/{it.key}": p.ds.object_info(it.obj_id).diameter for p in plans for it in p.items}
    objects = {f"{p.name}/{it.key}": f"{p.name} {it.obj_id}" for p in plans for it in p.items}
    stats = {c: iteration_stats(r, diameters, base.iters) for c, r in records.items()}
    n_total = len(records["full"])
    init_text = (f"{study.perturb_rot_deg:g} deg / {study.perturb_trans_mm:g} mm perturbed GT" if init_csv is None
                 else Path(init_csv).name)
    title = (("; ".join(notes) + "\n" if notes else "")
             + f"{n_total} instances of {', '.join(names)}, {base.iters} iterations, init: {init_text}")
    paths = _write_figures(out, stats, records, names, diameters, base.iters, title)
    table, table_paths = _write_ablation(out, records, objects, diameters, title)
    paths |= table_paths
    final = _final_numbers(stats)
    statuses = {c: {st: sum(r.status == st for r in recs) for st in sorted({r.status for r in recs})}
                for c, recs in records.items()}
    doc = {"title": title, "datasets": names, "instances": n_total, "iters": base.iters,
           "study": dataclasses.asdict(study), "notes": notes, "final_iteration": final, "statuses": statuses}
    paths["json"] = atomic_write_text(out / "study.json", json.dumps(doc, indent=2) + "\n")
    return {"stats": stats, "table": table, "paths": paths, "title": title, "final": final, "statuses": statuses}
