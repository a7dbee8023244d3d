"""The p-values of the reduced-scale pseudo-label experiment (docs/evidence/network/teacher_600/) corrected for the
comparisons made on its 200 held-out frames (issue 27): Holm's step-down method and plain Bonferroni.

    python scripts/evidence/multiple_comparisons.py docs/evidence/network/teacher_600 \\
        --out docs/evidence/network/teacher_600/multiple_comparisons.md

Reads only the committed ``heldout_*.json`` of ``compare_checkpoints.py`` (the counts of frames only one network gets
right, and the sign test's p), recomputes each p from its counts (and stops if a file's recorded p differs), and
writes a markdown report that starts with the command and the commit. Two families: the six configurations compared
with stage 1 (the held-out table of docs/results.md; the reported p = 0.0004 is one of them), and every one of the 11
paired comparisons made on those frames (also the choice of the rule and of the epoch count, and the three against
direct L_self). Holm controls the family-wise error rate under any dependence between the tests, as Bonferroni
does, and rejects at least as much.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Sequence

REPO = Path(__file__).resolve().parents[2]

# (file stem, what was compared, role) in the order the comparisons were made (commits of 2026-12-16)
VS_STAGE1 = (
    ("stage1_vs_direct", "stage 1 vs direct L_self, 2 epochs"),
    ("stage1_vs_teacher", "stage 1 vs pseudo-labels, strict rule (10 labels), 2 epochs"),
    ("stage1_vs_teacher_q50", "stage 1 vs pseudo-labels, keep-flagged q 0.5 (300), 2 epochs"),
    ("stage1_vs_teacher_q50_e6", "stage 1 vs pseudo-labels, keep-flagged q 0.5 (300), 6 epochs"),
    ("stage1_vs_teacher_q80_e6", "stage 1 vs pseudo-labels, keep-flagged q 0.8 (480), 6 epochs"),
    ("stage1_vs_teacher_q80_e12", "stage 1 vs pseudo-labels, keep-flagged q 0.8 (480), 12 epochs (reported)"),
)
OTHERS = (
    ("direct_vs_teacher", "direct L_self vs strict rule, both 2 epochs"),
    ("direct_vs_teacher_q50_e6", "direct L_self (2 epochs) vs q 0.5, 6 epochs"),
    ("direct_vs_teacher_q80_e6", "direct L_self (2 epochs) vs q 0.8, 6 epochs"),
    ("q50_vs_q80_e6", "q 0.5 vs q 0.8, both 6 epochs (the choice of the rule)"),
    ("q80_e6_vs_e12", "q 0.8: 6 vs 12 epochs (the choice of the epoch count)"),
)
REPORTED = "stage1_vs_teacher_q80_e12"
ALPHA = 0.05


def sign_test_p(k: int, m: int) -> float:
    """Two-sided exact sign test: ``k`` of ``m`` discordant pairs favour one side (as ``compare_checkpoints.py``)."""
    return min(1.0, 2 * sum(math.comb(m, j) for j in range(min(k, m - k) + 1)) / 2 ** m) if m else 1.0


def holm(p: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order of ``p``."""
    m = len(p)
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda i: p[i])):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def bonferroni(p: Sequence[float]) -> list[float]:
    return [min(1.0, len(p) * x) for x in p]


def load(folder: Path, stem: str) -> dict:
    doc = json.loads((folder / f"heldout_{stem}.json").read_text())
    b, a = doc["correct_only_before"], doc["correct_only_after"]
    p = sign_test_p(a, a + b)
    if not math.isclose(p, doc["sign_test_p"], rel_tol=1e-9, abs_tol=1e-15):
        raise SystemExit(f"heldout_{stem}.json: recorded p {doc['sign_test_p']} != {p} from its counts {b} / {a}")
    return {"stem": stem, "frames": doc["frames"], "before": doc["before"]["add_recall"],
            "after": doc["after"]["add_recall"], "only_before": b, "only_after": a, "p": p}


def fmt(p: float) -> str:
    return f"{p:.1e}" if p < 1e-3 else f"{p:.2g}"


def git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def commit_line(inputs: Sequence[Path]) -> str:
    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    paths = [str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p) for p in inputs]
    dirty = " (dirty: the script or an input differs from it)" if git("status", "--porcelain", "--", *paths) else ""
    return f"- commit: `{head}`{dirty}"


def table(rows: list[dict], names: dict[str, str], family: str) -> list[str]:
    p = [r["p"] for r in rows]
    h, b = holm(p), bonferroni(p)
    out = [f"| # | comparison | file | ADD(-S) | only first / only second | p | Holm ({family}) | "
           f"Bonferroni ({family}) |", "|---|---|---|---|---|---|---|---|"]
    for i, (r, hp, bp) in enumerate(zip(rows, h, b), 1):
        star = " *" if hp < ALPHA else ""
        out.append(f"| {i} | {names[r['stem']]} | `heldout_{r['stem']}.json` | {100 * r['before']:.1f} -> "
                   f"{100 * r['after']:.1f} % | {r['only_before']} / {r['only_after']} | {fmt(r['p'])} | "
                   f"{fmt(hp)}{star} | {fmt(bp)} |")
    return out


def report(folder: Path, command: str, commit: str) -> str:
    names = dict(VS_STAGE1 + OTHERS)
    six = [load(folder, s) for s, _ in VS_STAGE1]
    every = six + [load(folder, s) for s, _ in OTHERS]
    frames = {r["frames"] for r in every}
    if len(frames) != 1:
        raise SystemExit(f"the comparisons are on different numbers of frames: {sorted(frames)}")
    n = frames.pop()
    rep6 = dict(zip([r["stem"] for r in six], zip(holm([r["p"] for r in six]), bonferroni([r["p"] for r in six]))))
    rep11 = dict(zip([r["stem"] for r in every],
                     zip(holm([r["p"] for r in every]), bonferroni([r["p"] for r in every]))))
    r = next(x for x in six if x["stem"] == REPORTED)
    lines = [
        f"- command: `{command}`", commit, "",
        f"# Multiple comparisons on the {n} held-out frames of teacher_600",
        "",
        f"Every paired comparison of this experiment was made on the same {n} held-out frames "
        "(`test_target_narrow_200`; `compare_checkpoints.py`: two-sided exact sign test on the frames only one of the "
        "two networks gets right, p recomputed here from the counts). The candidate rule q 0.8 came from the "
        "cross-validation on the training frames' pass ([label_rule_holdout.md](label_rule_holdout.md)), but keeping "
        "it over q 0.5 and the epoch count (12 over 6) were settled after looking at these frames (comparisons 10 "
        "and 11 of the second table, and the per-epoch curves on 50 of them), and the reported network is the best "
        "of the six configurations compared with stage 1 on them. Its p-value is therefore corrected below for the "
        "comparisons "
        f"made: Holm's step-down method (and plain Bonferroni), family-wise error rate {ALPHA}; `*`: below {ALPHA} "
        "after Holm. Both corrections hold under any dependence between the tests (they share the frames and the "
        "stage-1 network).",
        "",
        "The six configurations against stage 1 (the held-out table of docs/results.md):",
        "",
        *table(six, names, "6"),
        "",
        f"Every comparison made on these {n} frames (the six, then the five between fine-tuned networks):",
        "",
        *table(every, names, str(len(every))),
        "",
        f"The reported result, stage 1 -> q 0.8, 12 epochs ({100 * r['before']:.1f} -> {100 * r['after']:.1f} %, "
        f"{r['only_before']} / {r['only_after']} frames): p = {fmt(r['p'])} uncorrected; corrected for the six "
        f"comparisons with stage 1: {fmt(rep6[REPORTED][0])} (Holm; Bonferroni {fmt(rep6[REPORTED][1])}); for all "
        f"{len(every)}: {fmt(rep11[REPORTED][0])} (Holm; Bonferroni {fmt(rep11[REPORTED][1])}).",
        "",
        "What the correction does not fix: the effect size. "
        f"{100 * r['after']:.1f} % is the best of six configurations on the frames that chose it, so it is an "
        "optimistic estimate of what that configuration gives on new frames. A choice on one half of the frames "
        "and a test on the other would fix both, but the committed files hold only the counts (no per-frame "
        "outcomes: `compare_checkpoints.py` records them, as `per_frame_correct`, only since issue 27) and the "
        "checkpoints are gone; a rerun of `scripts/evidence/teacher_600.sh` would allow it.",
    ]
    return "\n".join(line if line.startswith(("|", "- ")) else
                     textwrap.fill(line, 120, break_long_words=False, break_on_hyphens=False)
                     for line in lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="the folder of the heldout_*.json files (docs/evidence/network/teacher_600)")
    ap.add_argument("--out", help="write the report here too")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    folder = Path(args.folder)
    command = " ".join(["python", "scripts/evidence/multiple_comparisons.py",
                        *(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))])
    inputs = [Path(__file__).resolve(), *((folder / f"heldout_{s}.json").resolve() for s, _ in VS_STAGE1 + OTHERS)]
    text = report(folder, command, commit_line(inputs))
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
