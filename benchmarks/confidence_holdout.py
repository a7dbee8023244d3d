"""The confidence flag scored on results it was not fitted on, and the fitting itself checked on held-out halves.

Usage: python benchmarks/confidence_holdout.py [NEW.json ...] [--fitted large.json] [--rerun RERUN.json]
       [--log confidence_holdout.log]

Reads the per-result JSONs of ``benchmarks/hypotheses.py --out`` and scores the flag of
:mod:`poserefine.refine.confidence` (``iou < MIN_IOU`` or ``geom_mm > MAX_GEOM_DIAMETERS x`` the diameter, at the
thresholds imported from there, so the figures follow the code) against the failures, ADD(-S) >= 0.1 d: precision
(flagged results that are wrong, with a 95 % Wilson interval) and recall (wrong results that are flagged).

What was fitted: commit 05dcf56 wrote ``docs/evidence/hypotheses/large.json`` (180 results: objects 8, 14, 21 x
K = 1, 4, 8 x the 20 starts ``default_rng(1000 + s)`` at the large level) with the flag at IoU < 0.75 or surface
distance > 0.05 d, and in the same commit moved ``MAX_GEOM_DIAMETERS`` 0.05 -> 0.04 after looking at those results
(``MIN_IOU`` stayed 0.75, as set when the confidence was added in 94b8d35). The flags recorded in ``large.json`` are
therefore those of 0.05; this script asserts it, and asserts for every other file that the recorded flags equal the
flags recomputed at the thresholds its ``_meta`` says it was made with.

Reconstructed fitting rule (05dcf56 states none; docs/results.md says the flag then has precision 100 % against
ADD(-S) >= 0.05 d and catches 7 of 8 failures): with ``MIN_IOU`` fixed, take ``MAX_GEOM_DIAMETERS`` on the 0.01 d grid
0.01 ... 0.10 that catches the most failures (ADD(-S) >= 0.1 d) while the distance test flags no result below 0.05 d
beyond those flagged at 0.10; of ties the largest. On the 180 results it gives 0.04, the committed value.

Sections: (a) the 180 fitted results, in sample; (b) each new file, out of sample; (c) the new files pooled; (d) the
rule fitted on one half of the 180 (even / odd starts, first / last 10 starts; a start's K = 1, 4, 8 results stay in
one half) and scored on the other, both ways; (e) ``--rerun``: the fitted starts refined again by the current code
(not out of sample: it tells new starts from a changed refiner). ``--log`` writes the report also to a file, after a header with the
command, commit and date (lines starting ``# ``); the other lines depend on the JSONs and the thresholds only
(tests/test_confidence_holdout.py checks them against the committed log).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

from poserefine.refine import confidence

import provenance  # benchmarks/provenance.py

REPO = Path(__file__).resolve().parents[1]
EVIDENCE = REPO / "docs" / "evidence" / "hypotheses"
FITTED = EVIDENCE / "large.json"
NEW = (EVIDENCE / "large_seed5000.json", EVIDENCE / "xlarge_seed6000.json")
RERUN = EVIDENCE / "large_seed1000_rerun.json"
FITTED_MADE_WITH = (0.75, 0.05)  # (MIN_IOU, MAX_GEOM_DIAMETERS) when 05dcf56 wrote large.json (it has no _meta)
FITTED_SEED = 1000
WRONG = 0.1  # ADD(-S) / diameter at and above which a result is a failure
GOOD = 0.05  # below this the fitting rule allows no flag from the distance test
GRID = tuple(round(0.01 * i, 2) for i in range(1, 11))


@dataclass(frozen=True)
class Result:
    source: str  # file name
    obj: int
    k: int
    start: int  # s of default_rng(seed + s)
    seed: int
    add_d: float
    diameter: float
    iou: float
    geom_mm: float | None
    recorded: bool  # the flag written by the run


def load(path: Path) -> tuple[dict, list[Result]]:
    data = json.loads(path.read_text())
    meta = data.get("_meta", {})
    seed = meta.get("seed", FITTED_SEED)
    out = []
    for key, entry in data.items():
        if key.startswith("_"):
            continue
        obj, k = key.split("/")
        for s, r in enumerate(entry["runs"]):
            out.append(Result(path.name, int(obj[3:]), int(k[1:]), s, seed + s, r["add_d"], r["diameter"], r["iou"],
                              r["geom_mm"], r["flagged"]))
    return meta, out


def flag(r: Result, min_iou: float, max_geom: float) -> bool:
    """The flag of :func:`poserefine.refine.confidence.assess` from the recorded numbers (the same comparisons)."""
    return r.iou < min_iou or (r.geom_mm is not None and r.geom_mm > 1e3 * max_geom * r.diameter)


def wilson(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return math.nan, math.nan
    z, p = 1.959964, k / n
    mid, half = (p + z * z / (2 * n)), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)


def ratio(k: int, n: int) -> str:
    if n == 0:
        return "- (0/0)"
    lo, hi = wilson(k, n)
    return f"{k / n:4.0%} ({k}/{n}; 95 % CI {lo:.0%}-{hi:.0%})"


def score(results: list[Result], min_iou: float, max_geom: float, wrong_at: float = WRONG) -> str:
    flags = [flag(r, min_iou, max_geom) for r in results]
    wrong = [r.add_d >= wrong_at for r in results]
    tp = sum(f and w for f, w in zip(flags, wrong))
    false_good = sum(f and r.add_d < GOOD for f, r in zip(flags, results))
    return (f"n {len(results):3d}: flagged {sum(flags):2d}, wrong {sum(wrong):2d}, caught {tp:2d}: "
            f"precision {ratio(tp, sum(flags))}, recall {ratio(tp, sum(wrong))}; flags below {GOOD} d: {false_good}")


def fit(results: list[Result], min_iou: float) -> float:
    """The reconstructed rule of 05dcf56 (module doc)."""
    def distance_flags_good(t: float) -> int:
        return sum(flag(r, min_iou, t) for r in results if r.add_d < GOOD)
    allowed = distance_flags_good(GRID[-1])
    best = max((sum(flag(r, min_iou, t) for r in results if r.add_d >= WRONG), t) for t in GRID
               if distance_flags_good(t) <= allowed)
    return best[1]


def margins(results: list[Result]) -> str:
    """How close the surface distances come to the threshold: the largest of the results below 0.1 d, the smallest of
    the failures the IoU does not flag."""
    def d(r: Result) -> float:
        return r.geom_mm / (1e3 * r.diameter)
    good = [d(r) for r in results if r.add_d < WRONG and r.geom_mm is not None]
    good5 = [d(r) for r in results if r.add_d < GOOD and r.geom_mm is not None]
    missed = [d(r) for r in results if r.add_d >= WRONG and r.iou >= confidence.MIN_IOU and r.geom_mm is not None]
    def fmt(v: list[float], f) -> str:
        return f"{f(v):.4f} d" if v else "-"
    return (f"surface distance: largest below {GOOD} d {fmt(good5, max)}, below {WRONG} d {fmt(good, max)}; smallest "
            f"of the failures with IoU >= {confidence.MIN_IOU} {fmt(missed, min)} "
            f"({len(missed)} such failures)")


def misses(results: list[Result], min_iou: float, max_geom: float) -> str:
    """The failures left unflagged and the results below 0.05 d flagged, per object: ranges of ADD(-S), IoU, distance."""
    def rng(v: list[float], f: str) -> str:
        return f"{min(v):{f}}-{max(v):{f}}"
    parts = []
    for name, pick in (("unflagged failures", lambda r, f: r.add_d >= WRONG and not f),
                       (f"flagged below {GOOD} d", lambda r, f: r.add_d < GOOD and f)):
        sel = [r for r in results if pick(r, flag(r, min_iou, max_geom))]
        per_obj = []
        for obj in sorted({r.obj for r in sel}):
            o = [r for r in sel if r.obj == obj]
            per_obj.append(f"obj {obj} x{len(o)} (ADD(-S) {rng([r.add_d for r in o], '.3f')} d, IoU "
                           f"{rng([r.iou for r in o], '.2f')}, distance "
                           f"{rng([r.geom_mm / (1e3 * r.diameter) for r in o if r.geom_mm is not None], '.4f')} d)")
        parts.append(f"{name}: {', '.join(per_obj) if per_obj else 'none'}")
    return "; ".join(parts)


def by_k(results: list[Result], min_iou: float, max_geom: float, indent: str = "    ") -> list[str]:
    return [f"{indent}K={k}: {score([r for r in results if r.k == k], min_iou, max_geom)}"
            for k in sorted({r.k for r in results})]


def check_recorded(name: str, results: list[Result], made_with: tuple[float, float]) -> str:
    recomputed = [flag(r, *made_with) for r in results]
    same = sum(f == r.recorded for f, r in zip(recomputed, results))
    assert same == len(results), f"{name}: recorded flags differ from IoU < {made_with[0]} or > {made_with[1]} d"
    return f"{name}: recorded flags = recomputed at IoU < {made_with[0]} / > {made_with[1]} d: {same} of {len(results)}"


def report(fitted_path: Path, new_paths: list[Path], rerun_path: Path | None = None) -> list[str]:
    min_iou, max_geom = confidence.MIN_IOU, confidence.MAX_GEOM_DIAMETERS
    lines = [f"committed flag (poserefine/refine/confidence.py): IoU < {min_iou} or surface distance > {max_geom} d; "
             f"failure: ADD(-S) >= {WRONG} d", ""]
    _, old = load(fitted_path)
    new = []
    metas = []
    for p in new_paths:
        meta, res = load(p)
        metas.append((p, meta, res))
        new += res
    lines.append("recorded flags:")
    lines.append("  " + check_recorded(fitted_path.name, old, FITTED_MADE_WITH))
    differ = sum(flag(r, min_iou, max_geom) != r.recorded for r in old)
    lines.append(f"  {fitted_path.name}: at the committed {max_geom} d {differ} of {len(old)} flags differ from the "
                 "recorded ones")
    for p, meta, res in metas:
        lines.append("  " + check_recorded(p.name, res, (meta["MIN_IOU"], meta["MAX_GEOM_DIAMETERS"])))

    lines += ["", f"(a) IN SAMPLE: the {len(old)} results of {fitted_path.name} the threshold was fitted on "
              f"(seeds {FITTED_SEED}-{FITTED_SEED + max(r.start for r in old)}, large level)",
              f"  at the committed {max_geom} d: {score(old, min_iou, max_geom)}"]
    lines += by_k(old, min_iou, max_geom)
    lines.append(f"  at {FITTED_MADE_WITH[1]} d, as the run was made (large.log): "
                 f"{score(old, FITTED_MADE_WITH[0], FITTED_MADE_WITH[1])}")
    lines.append(f"  against ADD(-S) >= {GOOD} d at {max_geom} d: {score(old, min_iou, max_geom, GOOD)}")
    lines.append(f"  {margins(old)}")
    lines.append(f"  at {max_geom} d: {misses(old, min_iou, max_geom)}")
    lines.append(f"  at {FITTED_MADE_WITH[1]} d: {misses(old, *FITTED_MADE_WITH)}")

    lines += ["", "(b) OUT OF SAMPLE: each new run, starts no threshold was chosen on"]
    for p, meta, res in metas:
        seeds = f"seeds {meta['seed']}-{meta['seed'] + meta['n'] - 1}"
        lines.append(f"  {p.name} ({meta['level']} level {meta['level_range']}, {seeds}, commit {meta['commit']}"
                     f"{' dirty' if meta['dirty'] else ''}):")
        lines.append(f"    all: {score(res, min_iou, max_geom)}")
        lines += by_k(res, min_iou, max_geom)
        lines.append(f"    against ADD(-S) >= {GOOD} d: {score(res, min_iou, max_geom, GOOD)}")
        lines.append(f"    {margins(res)}")
        lines.append(f"    {misses(res, min_iou, max_geom)}")

    if new:
        lines += ["", f"(c) OUT OF SAMPLE, POOLED: {len(metas)} new runs",
                  f"  all: {score(new, min_iou, max_geom)}"]
        lines += by_k(new, min_iou, max_geom, "  ")
        lines.append(f"  against ADD(-S) >= {GOOD} d: {score(new, min_iou, max_geom, GOOD)}")
        lines.append(f"  {margins(new)}")
        lines.append(f"  {misses(new, min_iou, max_geom)}")

    lines += ["", f"(d) HELD-OUT HALVES of {fitted_path.name}: the rule (module doc) fitted on one half, scored on the "
              f"other; MIN_IOU {min_iou}",
              f"  the rule on all {len(old)}: {fit(old, min_iou)} d"]
    splits = {"even starts": lambda r: r.start % 2 == 0, "odd starts": lambda r: r.start % 2 == 1,
              "starts 0-9": lambda r: r.start < 10, "starts 10-19": lambda r: r.start >= 10}
    names = list(splits)
    for a, b in ((names[0], names[1]), (names[1], names[0]), (names[2], names[3]), (names[3], names[2])):
        fit_half = [r for r in old if splits[a](r)]
        test_half = [r for r in old if splits[b](r)]
        t = fit(fit_half, min_iou)
        lines.append(f"  fit on {a} -> {t} d; on {b}: {score(test_half, min_iou, t)}")
        lines.append(f"    ({b} scored at its own fit {fit(test_half, min_iou)} d: "
                     f"{score(test_half, min_iou, fit(test_half, min_iou))})")
    if new:
        lines.append(f"  for information, not applied: the rule on the pooled new runs would give "
                     f"{fit(new, min_iou)} d")

    if rerun_path is not None:
        meta, rerun = load(rerun_path)
        lines += ["", f"(e) NOT OUT OF SAMPLE: the fitted starts (seeds {meta['seed']}-{meta['seed'] + meta['n'] - 1}) "
                  f"refined again at commit {meta['commit']}{' dirty' if meta['dirty'] else ''} ({rerun_path.name})",
                  "  " + check_recorded(rerun_path.name, rerun, (meta["MIN_IOU"], meta["MAX_GEOM_DIAMETERS"])),
                  f"  all: {score(rerun, min_iou, max_geom)}"]
        lines += by_k(rerun, min_iou, max_geom)
        lines.append(f"  {margins(rerun)}")
        lines.append(f"  {misses(rerun, min_iou, max_geom)}")
        before = {(r.obj, r.k, r.seed): r for r in old}
        same = [(before[(r.obj, r.k, r.seed)], r) for r in rerun if (r.obj, r.k, r.seed) in before]
        changed = sum((a.add_d >= WRONG) != (b.add_d >= WRONG) for a, b in same)
        lines.append(f"  of {len(same)} results with the same start and K in {fitted_path.name}: {changed} changed "
                     f"between failure and success")
    return lines


def header() -> list[str]:
    """The provenance lines (``# command:``, ``# commit:``, ``# date:``, as scripts/record.py writes them)."""
    dirty = provenance.changed_files()
    return [f"# command: {provenance.command_line()}",
            f"# commit: {provenance.commit()}{' with uncommitted changes to ' + ', '.join(dirty) if dirty else ''}",
            f"# date: {provenance.now()}"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("new", nargs="*", type=Path, help=f"new result JSONs (default: {', '.join(p.name for p in NEW)})")
    ap.add_argument("--fitted", type=Path, default=FITTED, help="the results the threshold was fitted on")
    ap.add_argument("--rerun", type=Path, default=RERUN, help="the fitted starts refined again (none: leave out)")
    ap.add_argument("--log", type=Path, help="also write the report here, after a header")
    args = ap.parse_args()
    rerun = None if str(args.rerun) == "none" else args.rerun
    text = "\n".join(header() + report(args.fitted, args.new or list(NEW), rerun)) + "\n"
    print(text, end="")
    if args.log:
        args.log.write_text(text)


if __name__ == "__main__":
    main()
