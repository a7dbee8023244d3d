"""Held-out choice of the pseudo-label rule of ``finetune --teacher refine``: k-fold cross-validation over a finished
pass's cache, reading only the cache (no refinement, no network).

    python scripts/evidence/label_rule_holdout.py CACHE [--folds 2] [--repeats 1] [--seed 0] [--min-precision 0.9]
        [--relative-geom 1.5,2,3] [--out OUT.md] [--out-root DIR]

``CACHE`` is a pseudo-label cache (``OUT/pseudo_labels`` of ``finetune --teacher refine``): the instances are those
of its ``pseudo_labels.csv`` (every detection of the last merge), their records ``instances/<key>.json``; ground truth
is the one of the cache's quality table: :func:`poserefine.train.pseudo_labels.quality_table` on the records' errors
and the dataset's diameters (the dataset of ``pseudo_labels_settings.json``, or ``--dataset-root``), so a label is
*correct* when its refined ADD(-S) < 0.1 object diameter.

The frames (``scene_id``, ``im_id``: a frame's detections stay together) are shuffled with ``seed`` and cut into
``folds`` parts; each part in turn is held out. On the other parts every rule of the grid is applied and scored
with :func:`~poserefine.train.pseudo_labels.accept` and ``quality_table``, and the chosen rule is applied to the
held-out part (the loss quantile is then taken over the held-out part's own results, as the pass takes it over its
frames).

**Grid**: the :class:`~poserefine.train.pseudo_labels.PseudoLabelConfig` rule fields, ``keep_flagged`` in {off, on}
x ``loss_quantile`` in {off, 0.3, 0.4, ..., 0.9} x ``score_threshold`` in {the pass's, 0.3, 0.5, 0.7} (those above
the pass's; a detection below it gets no label and does not enter the quantile). ``--relative-geom r,...`` adds a
prototype that is *not* a library option: rule (b) replaced by "surface distance <= r x the median surface distance
of the object's results that pass rule (a)" (a flag relative to how much the teacher's masks spill on this pass,
instead of the absolute 0.04 diameters), with the same quantile and score axes.

**Criterion** (on the training part): the most correct labels among the rules whose precision (correct / kept) is
at least ``--min-precision``; ties: the higher precision, then the earlier rule of the grid. When no rule reaches
it: the highest precision.

Output: a markdown report (printed, and written to ``--out``): per repeat and fold the chosen rule and its training
and held-out figures, the out-of-fold totals (each instance is held out once per repeat) against the fixed rules
(the default, and ``--label-keep-flagged --label-loss-quantile 0.5``) on the same held-out parts. It starts with the
command; paths under ``--out-root`` (run.sh's ``OUT``) are recorded as ``$OUT/...`` (``recorded_paths.py``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from recorded_paths import add_out_root, recorded_command, recorded_path

from poserefine.io.bop import BopDataset
from poserefine.runs.batch import DatasetSpec
from poserefine.runs.records import InstanceRecord
from poserefine.train.pseudo_labels import SETTINGS, PseudoLabelConfig, accept, quality_table

QUANTILES = (None, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
SCORE_THRESHOLDS = (0.3, 0.5, 0.7)
DEFAULT_SCORE = PseudoLabelConfig.__dataclass_fields__["score_threshold"].default


@dataclass(frozen=True)
class Rule:
    """One candidate: ``keep_flagged`` / ``loss_quantile`` / ``score_threshold`` as the PseudoLabelConfig fields;
    ``relative_geom``: the prototype flag of the module doc (None: the library's rule b)."""

    keep_flagged: bool = False
    loss_quantile: float | None = None
    score_threshold: float = DEFAULT_SCORE
    relative_geom: float | None = None

    def label(self, pass_score: float) -> str:
        parts = []
        if self.relative_geom is not None:
            parts.append(f"surface <= {self.relative_geom:g} x median (prototype)")
        elif self.keep_flagged:
            parts.append("keep-flagged")
        else:
            parts.append("not flagged")
        parts.append("q off" if self.loss_quantile is None else f"q {self.loss_quantile:g}")
        if self.score_threshold > pass_score:
            parts.append(f"score >= {self.score_threshold:g}")
        return ", ".join(parts)


@dataclass
class Score:
    kept: int
    correct: int
    instances: int
    correct_total: int
    rot_median: float
    trans_median: float

    @property
    def precision(self) -> float:
        return self.correct / self.kept if self.kept else math.nan


def load_cache(cache: Path, dataset_root: str | None = None) -> tuple[list[InstanceRecord], BopDataset, float]:
    """The records of the cache's last merge (the keys of ``pseudo_labels.csv``), the dataset its quality table used,
    and the pass's score threshold."""
    settings = json.loads((cache / SETTINGS).read_text())["fingerprint"]
    spec = dict(settings["batch"]["dataset"])
    if dataset_root is not None:
        spec["root"] = dataset_root
    spec = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
            for k, v in spec.items()}
    with open(cache / "pseudo_labels.csv", newline="") as f:
        keys = [row["key"] for row in csv.DictReader(f)]
    records = [InstanceRecord.read(cache / "instances" / f"{k}.json") for k in keys]
    return records, DatasetSpec(**spec).open(), float(settings["teacher"]["score_threshold"])


def decide(records: Sequence[InstanceRecord], rule: Rule, pass_score: float) -> dict[str, str]:
    """Key -> "" (a label) or why not, for ``rule`` applied to ``records`` (as the pass would on these frames)."""
    above = [r for r in records if r.score >= max(rule.score_threshold, pass_score)]
    reasons = {r.key: f"score {r.score:.3g} below {rule.score_threshold:g}" for r in records}
    if rule.relative_geom is None:
        reasons.update(accept(above, rule.loss_quantile, rule.keep_flagged))
        return reasons
    # the prototype: rule a as the library, rule b relative to the object's median surface distance, then rule c
    first = accept(above, None, keep_flagged=True)
    reasons.update(first)
    passing = [r for r in above if first[r.key] == ""]
    kept = []
    for obj_id in sorted({r.obj_id for r in passing}):
        mine = [r for r in passing if r.obj_id == obj_id]
        geoms = [r.confidence["geom_mm"] for r in mine if r.confidence.get("geom_mm") is not None]
        cut = rule.relative_geom * float(np.median(geoms)) if geoms else math.inf
        for r in mine:
            g = r.confidence.get("geom_mm")
            if g is not None and g > cut:
                reasons[r.key] = f"surface distance {g:.1f} mm > {rule.relative_geom:g} x the median ({cut:.1f} mm)"
            else:
                kept.append(r)
    if rule.loss_quantile is not None:
        again = accept(kept, rule.loss_quantile, keep_flagged=True)
        reasons.update(again)
    return reasons


def score(records: Sequence[InstanceRecord], reasons: dict[str, str], ds: BopDataset, tmp: Path) -> Score:
    """The quality table's summary of ``reasons`` on ``records`` (written under ``tmp``, not into the cache)."""
    s = quality_table(records, reasons, ds, tmp / "quality.csv", tmp / "quality.md", "holdout")
    acc, every = s["refined_accepted"], s["refined_all"]
    correct = round(acc["n"] * acc["add_recall"]) if acc["n"] else 0
    return Score(acc["n"], correct, every["n"], round(every["n"] * every["add_recall"]), acc["rot_err_deg_median"],
                 acc["trans_err_mm_median"])


def grid(pass_score: float, relative: Sequence[float] = ()) -> list[Rule]:
    scores = [pass_score] + [s for s in SCORE_THRESHOLDS if s > pass_score]
    flags = [dict(keep_flagged=False), dict(keep_flagged=True)] + [dict(relative_geom=r) for r in relative]
    return [Rule(loss_quantile=q, score_threshold=s, **f) for f in flags for s in scores for q in QUANTILES]


def choose(scored: Sequence[tuple[Rule, Score]], min_precision: float) -> tuple[Rule, Score]:
    """The module doc's criterion (``scored`` in grid order)."""
    good = [(i, r, s) for i, (r, s) in enumerate(scored) if s.kept and s.precision >= min_precision]
    if good:
        return min(good, key=lambda x: (-x[2].correct, -x[2].precision, x[0]))[1:]
    return min(((i, r, s) for i, (r, s) in enumerate(scored) if s.kept),
               key=lambda x: (-x[2].precision, x[0]))[1:]


def folds_of(records: Sequence[InstanceRecord], k: int, seed: int) -> list[list[InstanceRecord]]:
    """``k`` parts of the records, whole frames each, from a seeded shuffle of the frames."""
    frames = sorted({(r.scene_id, r.im_id) for r in records})
    order = np.random.default_rng(seed).permutation(len(frames))
    part = {frames[j]: n % k for n, j in enumerate(order)}
    return [[r for r in records if part[(r.scene_id, r.im_id)] == f] for f in range(k)]


def cross_validate(records: Sequence[InstanceRecord], ds: BopDataset, pass_score: float, folds: int = 2,
                   repeats: int = 1, seed: int = 0, min_precision: float = 0.9,
                   relative: Sequence[float] = ()) -> dict:
    """Per repeat and fold: the chosen rule, its training and held-out scores, and the fixed rules' held-out scores."""
    rules = grid(pass_score, relative)
    fixed = {"not flagged, q off (the default rule b)": Rule(score_threshold=pass_score),
             "keep-flagged, q 0.5 (chosen on all frames)": Rule(True, 0.5, pass_score)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        for rep in range(repeats):
            parts = folds_of(records, folds, seed + rep)
            for f, held in enumerate(parts):
                train = [r for g, p in enumerate(parts) if g != f for r in p]
                scored = [(rule, score(train, decide(train, rule, pass_score), ds, tmp)) for rule in rules]
                rule, on_train = choose(scored, min_precision)
                rows.append({"repeat": rep, "seed": seed + rep, "fold": f, "rule": rule, "train": on_train,
                             "held_out": score(held, decide(held, rule, pass_score), ds, tmp),
                             "fixed": {name: score(held, decide(held, r, pass_score), ds, tmp)
                                       for name, r in fixed.items()}})
        every = score(records, {r.key: "" for r in records}, ds, tmp)
    return {"rows": rows, "all": every, "fixed_names": list(fixed), "grid": len(rules)}


def _pct(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _cell(s: Score) -> str:
    return f"{s.kept} ({s.correct} correct, {_pct(s.precision)})"


def report(result: dict, pass_score: float, args: argparse.Namespace, command: str) -> str:
    rows, every = result["rows"], result["all"]
    lines = [f"# Held-out choice of the pseudo-label rule (precision >= {_pct(args.min_precision)}"
             + (", with the relative surface-distance prototype" if args.relative_geom.strip() else "")
             + f"): {recorded_path(args.cache, args.out_root)}", "", "```bash", command, "```", "",
             f"{every.instances} detections, {every.correct_total} of their refined poses correct (ADD(-S) < 0.1 d, "
             f"{_pct(every.correct_total / every.instances)}). {args.folds}-fold cross-validation over frames, "
             f"{args.repeats} seeded split(s) (seed {args.seed}"
             + (f"..{args.seed + args.repeats - 1}" if args.repeats > 1 else "") + f"); {result['grid']} rules; "
             f"criterion on the training part: most correct labels with precision >= {_pct(args.min_precision)}. "
             f"The loss quantile is taken over the part the rule is applied to. Kept: labels (correct, precision).",
             "", "| seed | fold | chosen rule (training part) | training part: kept | held out: kept | "
             "held out: median rot. / trans. error |", "|---|---|---|---|---|---|"]
    for r in rows:
        h = r["held_out"]
        lines.append(f"| {r['seed']} | {r['fold']} | {r['rule'].label(pass_score)} | {_cell(r['train'])} | "
                     f"{_cell(h)} | {h.rot_median:.2f} deg / {h.trans_median:.1f} mm |")
    lines += ["", "Out of fold (each detection held out once per split; mean over splits, range in brackets):", "",
              "| rule on the held-out parts | labels | correct labels | precision | correct poses rejected |",
              "|---|---|---|---|---|"]

    def totals(get) -> str:
        per = []
        for rep in sorted({r["repeat"] for r in rows}):
            mine = [get(r) for r in rows if r["repeat"] == rep]
            kept, corr = sum(s.kept for s in mine), sum(s.correct for s in mine)
            per.append((kept, corr, corr / kept if kept else math.nan, every.correct_total - corr))

        def stat(i, fmt):
            vals = [p[i] for p in per]
            mean = fmt(float(np.mean(vals)))
            return mean if len(vals) == 1 else f"{mean} [{fmt(min(vals))}-{fmt(max(vals))}]"

        num = lambda v: f"{v:.0f}" if float(v).is_integer() else f"{v:.1f}"  # noqa: E731
        return f"{stat(0, num)} | {stat(1, num)} | {stat(2, _pct)} | {stat(3, num)} |"

    lines.append("| chosen on the training part (cross-validated) | " + totals(lambda r: r["held_out"]))
    for name in result["fixed_names"]:
        lines.append(f"| fixed: {name} | " + totals(lambda r, n=name: r["fixed"][n]))
    chosen = sorted({r["rule"].label(pass_score) for r in rows})
    lines += ["", f"Rules chosen: {'; '.join(chosen)}."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cache", help="pseudo-label cache folder (OUT/pseudo_labels)")
    p.add_argument("--folds", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1, help="seeded splits (seeds SEED, SEED+1, ...)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-precision", type=float, default=0.9)
    p.add_argument("--relative-geom", default="",
                   help="comma-separated factors r: add the prototype flag 'surface distance <= r x median'")
    p.add_argument("--dataset-root", help="the dataset's root when it moved since the pass")
    p.add_argument("--out", help="write the markdown report here too")
    add_out_root(p)
    args = p.parse_args(argv)
    if args.folds < 2:
        p.error("--folds must be >= 2")
    relative = [float(x) for x in args.relative_geom.split(",") if x.strip()]
    records, ds, pass_score = load_cache(Path(args.cache), args.dataset_root)
    result = cross_validate(records, ds, pass_score, args.folds, args.repeats, args.seed, args.min_precision,
                            relative)
    command = recorded_command("scripts/evidence/label_rule_holdout.py", sys.argv[1:] if argv is None else argv,
                               args.out_root, {args.cache, args.out, args.dataset_root} - {None})
    text = report(result, pass_score, args, command)
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
