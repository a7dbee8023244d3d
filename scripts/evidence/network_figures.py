"""The network figures README.md quotes ("Train and fine-tune the network"), printed from the committed evidence
files of docs/evidence/network/ (nothing is trained or evaluated here), so the README can link the log:

    python scripts/record.py docs/evidence/network/readme_figures.log -- python scripts/evidence/network_figures.py
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from multiple_comparisons import OTHERS, REPORTED, VS_STAGE1, holm  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
NETWORK = REPO / "docs" / "evidence" / "network"


def main() -> int:
    with open(NETWORK / "stage1_narrow_epochs.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    print(f"stage 1 (stage1_narrow_epochs.csv, epoch {last['epoch']} of 4): held-out source renders (val_narrow) "
          f"ADD(-S) {100 * float(last['val_add_recall']):.0f} %, rotation {float(last['val_rot_err_deg']):.1f} deg")
    d = json.loads((NETWORK / "stage2_narrow_2400_heldout500.json").read_text())
    b, a = d["before"], d["after"]
    print(f"stage 2 on 2400 unlabeled frames (stage2_narrow_2400_heldout500.json, {d['frames']} held-out target "
          f"frames): ADD(-S) {100 * b['add_recall']:.1f} % -> {100 * a['add_recall']:.1f} %, median rotation "
          f"{b['rot_err_deg_median']:.2f} -> {a['rot_err_deg_median']:.2f} deg, translation "
          f"{b['trans_err_cm_median']:.2f} -> {a['trans_err_cm_median']:.2f} cm")
    folder = NETWORK / "teacher_600"
    docs = {s: json.loads((folder / f"heldout_{s}.json").read_text()) for s, _ in VS_STAGE1 + OTHERS}
    r = docs[REPORTED]
    b, a = r["before"], r["after"]
    p6 = dict(zip([s for s, _ in VS_STAGE1], holm([docs[s]["sign_test_p"] for s, _ in VS_STAGE1])))
    p11 = dict(zip(docs, holm([d["sign_test_p"] for d in docs.values()])))
    print(f"--teacher refine at reduced scale (teacher_600/heldout_{REPORTED}.json, {r['frames']} held-out frames): "
          f"ADD(-S) {100 * b['add_recall']:.1f} % -> {100 * a['add_recall']:.1f} %, median rotation "
          f"{b['rot_err_deg_median']:.1f} -> {a['rot_err_deg_median']:.1f} deg, translation "
          f"{b['trans_err_cm_median']:.1f} -> {a['trans_err_cm_median']:.1f} cm; sign test p = {r['sign_test_p']:.2g}, "
          f"Holm-corrected {p6[REPORTED]:.2g} for the {len(p6)} comparisons with stage 1, {p11[REPORTED]:.2g} for "
          f"all {len(p11)} made on those frames (multiple_comparisons.md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
