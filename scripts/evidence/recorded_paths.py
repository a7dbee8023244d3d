"""How the network evidence files name the files of a run, and the rewrite of the temporary paths that earlier runs
recorded (issue 27).

The evidence scripts (``compare_checkpoints.py``, ``label_rule_holdout.py``) record every path they were given as
``$OUT/...`` when it lies under ``--out-root`` (the ``OUT`` folder of ``scripts/evidence/run.sh``; the scripts that
call them pass ``--out-root "$OUT"``), as a path relative to the repository root when it lies in the repository, and
as given otherwise. So a committed JSON names the checkpoint the way ``run.sh`` (and ``teacher_600.sh``, which it
calls) writes it, whatever folder ``OUT`` was on the machine that ran it.

The runs of 2026-12 recorded absolute temporary folders (``/tmp/ev2``, ``/tmp/ev3``, ``/tmp/ev18``) that no script
writes. ``MAPPING`` says which file of the ``run.sh`` layout each one is (the same step, identified by the results it
recorded; docs/evidence/network/README.md gives the reasons) and

    python scripts/evidence/recorded_paths.py            # rewrite the committed files (idempotent)
    python scripts/evidence/recorded_paths.py --check    # exit 1 if a committed file still names an old path

rewrites them in the files of ``FILES``, textually (nothing else in a file changes).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path
from typing import Sequence

REPO = Path(__file__).resolve().parents[2]
TOKEN = "$OUT"

# old temporary path (as recorded) -> the path of the same file in run.sh's layout ($OUT = run.sh's OUT)
MAPPING: dict[str, str] = {
    # section 1-2 runs (run.sh): the 4-epoch narrow stage 1, the 300-frame and the 2400-frame (lr 3e-5) stage 2
    "/tmp/ev2/stage1N/model.pt": "$OUT/stage1_narrow/model.pt",
    "/tmp/ev2/stage2N/model.pt": "$OUT/stage2_narrow/model.pt",
    "/tmp/ev3/big_b/model.pt": "$OUT/stage2_narrow_2400/model.pt",
    # issue 18 at reduced scale: /tmp/ev18 was the folder teacher_600.sh now lays out as $OUT/teacher_600
    "/tmp/ev18/": "$OUT/teacher_600/",
}

NETWORK = "docs/evidence/network"
FILES: tuple[str, ...] = (
    f"{NETWORK}/stage2_narrow_2400_heldout500.json",
    f"{NETWORK}/stage2_narrow_2400_trainframes300.json",
    f"{NETWORK}/stage2_narrow_300_trainframes.json",
    *(f"{NETWORK}/teacher_600/heldout_{name}.json" for name in (
        "direct_vs_teacher", "direct_vs_teacher_q50_e6", "direct_vs_teacher_q80_e6", "q50_vs_q80_e6",
        "q80_e6_vs_e12", "stage1_vs_direct", "stage1_vs_teacher", "stage1_vs_teacher_q50",
        "stage1_vs_teacher_q50_e6", "stage1_vs_teacher_q80_e12", "stage1_vs_teacher_q80_e6")),
    f"{NETWORK}/teacher_600/label_rule_holdout.md",
)


def recorded_path(path: str, out_root: str | None = None) -> str:
    """``path`` as an evidence file records it: ``$OUT/...`` under ``out_root``, repository-relative inside the
    repository, else as given."""
    p = os.path.abspath(path)
    if out_root:
        root = os.path.abspath(out_root)
        if p == root:
            return TOKEN
        if p.startswith(root.rstrip(os.sep) + os.sep):
            return f"{TOKEN}/{Path(os.path.relpath(p, root)).as_posix()}"
    repo = str(REPO)
    if p.startswith(repo + os.sep):
        return Path(os.path.relpath(p, repo)).as_posix()
    return path


def recorded_command(script: str, argv: Sequence[str], out_root: str | None, path_args: set[str]) -> str:
    """The command line ``python SCRIPT ARGV...`` as an evidence file records it: the arguments in ``path_args``
    (the values themselves, positionals included) through :func:`recorded_path`, ``$OUT/...`` in double quotes as
    the calling scripts write it; ``--out-root DIR`` is left out (it changes only how paths are written)."""
    words, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--out-root":
            skip = True
            continue
        if a.startswith("--out-root="):
            continue
        words.append(_quoted(recorded_path(a, out_root) if a in path_args else a))
    return " ".join(["python", script, *words])


def _quoted(word: str) -> str:
    """``word`` for a bash command line: ``$OUT/...`` in double quotes (as run.sh writes it), else shell-quoted."""
    rest = word[len(TOKEN):]
    if word.startswith(TOKEN) and shlex.quote(rest) == rest:
        return f'"{word}"'
    return shlex.quote(word)


def add_out_root(parser) -> None:
    parser.add_argument("--out-root", metavar="DIR",
                        help="record paths under DIR as $OUT/... (DIR: the OUT of scripts/evidence/run.sh)")


def _mapped(text: str) -> str:
    for old, new in MAPPING.items():
        text = text.replace(old, new)
    return text


def rewrite(text: str) -> str:
    """``text`` with every old path of ``MAPPING`` replaced; in the recorded command lines (``python
    scripts/evidence/...``) the replaced paths are quoted as :func:`recorded_command` writes them."""
    out = []
    for line in text.splitlines(keepends=True):
        if line.startswith("python scripts/evidence/"):
            end = line[len(line.rstrip("\n")):]
            line = " ".join(_quoted(_mapped(w)) for w in shlex.split(line)) + end
        else:
            line = _mapped(line)
        out.append(line)
    return "".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a file still names an old path")
    args = ap.parse_args(argv)
    stale = []
    for name in FILES:
        path = REPO / name
        text = path.read_text()
        new = rewrite(text)
        if new != text:
            stale.append(name)
            if not args.check:
                path.write_text(new)
    for name in stale:
        print(("still names an old path: " if args.check else "rewritten: ") + name)
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
