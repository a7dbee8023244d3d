"""One table of the CPU and CUDA figures that ``scripts/gpu_check.sh`` measured: each case of ``benchmarks/render.py``
and ``benchmarks/refine.py`` (their ``--json`` rows) with its CPU and CUDA time and their ratio.

Usage: python benchmarks/gpu_table.py ROWS.json [ROWS.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# per kind of row: the figure compared, its unit, and the reference beside it
FIGURES = {"render": ("fwd_bwd_ms", "ms fwd+bwd", "open3d_ms"), "refine": ("s_per_frame", "s/frame", "icp_s_per_frame")}


def table(rows: list[dict]) -> str:
    cases: dict[str, dict[str, dict]] = {}
    for r in rows:
        cases.setdefault(r["case"], {})[r["device"].split(":")[0]] = r
    lines = [f"{'case':<34}{'unit':>11}{'cpu':>9}{'cuda':>9}{'cpu/cuda':>9}  reference (CPU)"]
    for case, by_device in cases.items():
        figure, unit, ref = FIGURES[case.split()[0]]
        cpu, cuda = (by_device.get(d, {}).get(figure) for d in ("cpu", "cuda"))
        ratio = f"{cpu / cuda:9.1f}" if cpu and cuda else f"{'-':>9}"
        reference = next((r[ref] for r in by_device.values() if ref in r), None)
        extra = "" if reference is None else f"  {ref.split('_')[0]} {reference:.3g}"
        accuracy = {d: r["add_0.02d"] for d, r in by_device.items() if "add_0.02d" in r}
        if accuracy:
            extra += "; ADD(-S) < 0.02 d " + ", ".join(f"{d} {a:.0%}" for d, a in accuracy.items())
        show = lambda v: f"{v:9.3g}" if v is not None else f"{'-':>9}"  # noqa: E731
        lines.append(f"{case:<34}{unit:>11}{show(cpu)}{show(cuda)}{ratio}{extra}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table([row for path in sys.argv[1:] if Path(path).exists() for row in json.loads(Path(path).read_text())]))
